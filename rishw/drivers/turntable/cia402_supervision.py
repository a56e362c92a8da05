"""The cyclic side of a CiA 402 drive, while it is open: SYNC and the host heartbeat, the watch
of the drive's heartbeat and of its position stream, a lost link, and the stream itself, each
synchronous TPDO stamped with the SYNC it answers (a drive samples at SYNC).

Either a thread of this process sends SYNC and the heartbeat and another watches the drive, or
(can_link=True) the CAN link process does both (rishw.realtime.can_link) and tells this one what
it saw; this process then only sends it a keepalive. A mixin of Cia402Turntable: the state it
works on is the driver's.
"""

from __future__ import annotations

import threading
import time

import can

from rishw import cia402 as p
from rishw.drivers.turntable.base import PositionSample, TurntableError
from rishw.priority import raise_thread_priority

HOST_NODE_ID = 0x7F
NMT_OPERATIONAL = 0x05


class RxErrors(can.Listener):
    """Handles errors of the receive thread (an unplugged adapter) so it neither dies with a
    traceback nor spins: the driver marks the link lost and every caller sees one error."""

    def __init__(self, on_error) -> None:
        self._on_error = on_error

    def on_message_received(self, msg) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        self._on_error(f"CAN adapter failed ({type(exc).__name__}: {exc})")
        time.sleep(0.1)


class Supervision:
    """SYNC, heartbeats, the watch and the stream of a Cia402Turntable."""

    # ------------------------------------------------------------------ SYNC, heartbeat, supervision
    def _cyclic(self) -> None:
        """SYNC every sync period and our heartbeat every heartbeat_ms, on absolute deadlines, at a
        raised priority where permitted (rishw.priority: a late heartbeat stops the drive)."""
        network = self.network
        self.cyclic_priority = raise_thread_priority(fifo=20, why="CiA 402 SYNC and host heartbeat")
        sync_ns, beat_ns = int(self.sync_period_s * 1e9), self.heartbeat_ms * 1_000_000
        # straight to the bus, not through canopen's send lock: an SDO caller of normal priority
        # preempted while holding it kept this thread waiting up to 381 ms on a busy host. A
        # python-can bus writes a frame in one system call, so frames of two threads never mix.
        bus = network.bus
        heartbeat = can.Message(arbitration_id=0x700 + HOST_NODE_ID, data=bytes([NMT_OPERATIONAL]),
                                is_extended_id=False)
        sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
        next_sync = next_beat = time.monotonic_ns()
        while self._running:
            now = time.monotonic_ns()
            try:
                if now >= next_beat:
                    self.heartbeat_max_late_ns = max(self.heartbeat_max_late_ns, now - next_beat)
                    if self._heartbeat_on:
                        bus.send(heartbeat)
                    next_beat = max(next_beat + beat_ns, now)  # late: no burst of beats
                if now >= next_sync:
                    if self._sync_on:
                        self._sync_index += 1
                        self._syncs.append((self._sync_index, time.monotonic_ns()))
                        bus.send(sync)
                    next_sync = max(next_sync + sync_ns, now)
            except Exception as exc:  # noqa: BLE001 - the adapter is gone: say so once, keep the schedule
                self._link_lost(f"CAN send failed ({type(exc).__name__}: {exc})")
                time.sleep(0.1)
            time.sleep(max(0.0, (min(next_sync, next_beat) - time.monotonic_ns()) / 1e9))

    def _watch(self) -> None:
        """The drive's heartbeat: missing for drive_timeout_ms means the drive or the bus is gone;
        when it comes back, our heartbeat resumes at once (supervision never stays off)."""
        raise_thread_priority(why="CiA 402 watch")
        while self._running:
            time.sleep(0.02)
            seen = self._drive_heartbeat_ns
            if seen is None:
                continue
            now = time.monotonic_ns()
            age_ms = (now - seen) / 1e6
            if age_ms > self.drive_timeout_ms:
                self._link_lost(f"no heartbeat from the drive for {age_ms:.0f} ms")
            elif not self._stream_stopped(now) and self.lost and not self._heartbeat_on and seen > self.lost_ns:
                self._heard_again()

    def _stream_stopped(self, now: int) -> bool:
        """No position, or no statusword and velocity (where a fault shows), processed for
        stale_after_s while SYNC is on: the drive, the bus or our receive thread is gone, and
        the link is lost."""
        if not self._sync_on:
            return False
        position_s, status_s = (now - self._stream_ns) / 1e9, (now - self._status_ns) / 1e9
        if position_s > self.stale_after_s:
            self._link_lost(f"no position from the drive for {position_s * 1000:.0f} ms")
            return True
        if status_s > self.stale_after_s and position_s < self.stale_after_s / 2:  # not both going quiet
            self._link_lost(f"no statusword and velocity (TPDO2) from the drive for {status_s * 1000:.0f} ms")
            return True
        return False

    def _heard_again(self) -> None:
        self._heartbeat_on = True
        self.log.warning("turntable drive heard again; host heartbeat on. Commands stay refused "
                         "until reset_fault()", drive=self.name, was=self.lost)

    # ------------------------------------------------------------------ with the CAN link process
    def _tell(self, *msg) -> None:
        if self._link is not None:
            self._link.tell(*msg)

    def _keepalive(self) -> None:
        """Tells the link this process runs, and watches what this process has taken from the
        link: the link sees the drive, not whether our receive thread still hands its frames on
        (one blocked in a listener, or writing a log line to a stderr nobody reads, leaves this
        process deaf while its keepalive goes on). Raised priority where permitted."""
        raise_thread_priority(fifo=20, why="CiA 402 host keepalive")
        period_s = min(self.heartbeat_ms, self.host_timeout_ms / 5) / 1000
        last_ns = watch_from_ns = time.monotonic_ns()
        while self._running:
            now = time.monotonic_ns()
            if now - last_ns > 2 * period_s * 1e9:
                # this whole process was frozen or starved (the link judges that by its keepalive):
                # the receive thread gets stale_after_s to catch up on what came meanwhile
                watch_from_ns = now + round(self.stale_after_s * 1e9)
            last_ns = now
            if self.lost is None and now > watch_from_ns:
                self._stream_stopped(now)
            try:
                self._link.tell("alive")
            except can.CanError:
                pass  # the link process is gone: the receive side reports it
            time.sleep(period_s)

    def _on_link_event(self, kind: str, *args) -> None:
        """What the link process tells besides frames; canopen's receive thread, in frame order."""
        if kind == "sync":
            self._sync_index += 1
            self._syncs.append((self._sync_index, args[0]))
        elif kind == "lost":
            self._link_lost(args[0])
        elif kind == "heard":
            self._heard_again()
        elif kind == "stats":
            self.heartbeat_max_late_ns, self.cyclic_priority = args

    def _link_lost(self, why: str) -> None:
        """Once per loss: a quick stop, and our heartbeat silenced so the drive's consumer stops it
        even if the quick stop never arrives (it resumes when the drive is heard again)."""
        if self.lost is not None or not self._running:
            return
        self.lost, self.lost_ns = why, time.monotonic_ns()
        self._heartbeat_on = False
        try:
            self._tell("lost")  # the link silences our heartbeat, if it did not find the loss itself
        except can.CanError:
            pass
        threading.Thread(target=self._quick_stop_request, name="cia402-loss-stop", daemon=True).start()
        # last: a log line can block (a stderr nobody reads), the stop must not wait for it
        self.log.error("turntable drive lost: quick stop sent, host heartbeat off", drive=self.name, why=why)

    def _quick_stop_request(self) -> None:
        try:
            self._set(p.CONTROLWORD, 0x0B)
        except TurntableError:
            pass  # the reply may be lost while the request arrived; the heartbeat consumer stops it anyway

    def check_link(self) -> None:
        if self.node is None or self.network is None:
            raise TurntableError(f"{self.name}: not open")
        if self.lost:
            raise TurntableError(f"{self.name}: link lost ({self.lost}); the drive was told to stop. Check the "
                                 f"drive's power and the CAN cable, then reset_fault() or reopen")

    # ------------------------------------------------------------------ the stream
    def _on_heartbeat(self, state: int) -> None:
        self._drive_heartbeat_ns = time.monotonic_ns()
        self._drive_nmt = state

    def _sync_of(self, received: int, angle: float) -> tuple[int, int] | None:
        """The SYNC a TPDO received at `received` answers. TPDOs come in order, one per SYNC, so
        it is the one after the previous sample's, unless frames were lost; it cannot be later
        than the latest SYNC sent before it arrived. When a slow link leaves several candidates
        and the table turns, the angle turned since the previous sample says which."""
        syncs = list(self._syncs)  # appended by the SYNC thread meanwhile
        if not syncs:
            return None
        # the indices run on by one, so the SYNCs after the previous sample's start here: a scan
        # of the few after it, not of the whole record (1.5 x stale_after_s of SYNCs)
        first = syncs[0][0]
        candidates = [sync for sync in syncs[max(0, self._last_sample_sync + 1 - first):] if sync[1] <= received]
        if not candidates:
            return None
        chosen = candidates[0]
        if len(candidates) > 1 and self._last_sample_sync >= first and self.samples \
                and abs(self._velocity * self.sync_period_s) * self.counts_per_deg >= 5:
            turned_s = (angle - self.samples[-1].angle_deg) / self._velocity
            previous = syncs[self._last_sample_sync - first][1]
            chosen = min(candidates, key=lambda sync: abs((sync[1] - previous) / 1e9 - turned_s))
        return chosen

    def _on_position(self, pdo_map) -> None:
        try:
            # its arrival: stamped by the link process, or now (canopen's receive thread)
            received = round(pdo_map.timestamp * 1e9) if self._link else time.monotonic_ns()
            counts = pdo_map[p.POSITION_ACTUAL].raw
            if self.sample_time_index:
                t = self._drive_time(pdo_map[self.sample_time_index].raw * 1000, received)
            else:
                sync = self._sync_of(received, counts / self.counts_per_deg)
                if sync is None:
                    self.dropped_samples += 1  # no SYNC it could answer: not trusted
                    self._position_measured = 0
                    return
                self._last_sample_sync, t = sync
            self._position_measured = int(t)
            self._stream_ns = received
            self._publish(PositionSample(int(t), counts / self.counts_per_deg, self._velocity, received))
        except Exception as exc:  # noqa: BLE001 - an exception here would stop canopen's receive thread
            self.log.error("turntable position not decoded", drive=self.name, error=str(exc))

    def _drive_time(self, drive_ns: int, received: int) -> int:
        """The drive's 32-bit microsecond clock, unwrapped (a count of the time it turned since
        the first sample) and mapped onto ours by the smallest delay seen. A smaller one learnt
        (the frames before it all read late, a busy host) is slewed in, by at most half the
        drive time since the previous sample, not stepped: a step back of more than that made a
        stamp earlier than the one before it (a late SYNC thread sends the next SYNC soon after,
        so samples can be far closer than a SYNC period)."""
        if self._drive_offset is None:
            since_ns, unwrapped = 0, drive_ns
        else:
            since_ns = (drive_ns - self._drive_sample_ns) % (2**32 * 1000)
            unwrapped = self._drive_unwrapped_ns + since_ns
        self._offsets.append(received - unwrapped)
        offset = min(self._offsets)
        if self._drive_offset is not None:
            offset = max(offset, self._drive_offset - since_ns // 2)
        self._drive_offset, self._drive_sample_ns, self._drive_unwrapped_ns = offset, drive_ns, unwrapped
        return unwrapped + offset

    def _on_emcy(self, emcy) -> None:
        self.log.error("turntable drive emergency", drive=self.name, code=f"0x{emcy.code:04X}",
                       meaning=p.ERROR_TEXT.get(emcy.code, "drive fault"))

    def _on_status(self, pdo_map) -> None:
        if not self._rx_priority:  # python-can's receive thread: the drive's heartbeat and the stream
            self._rx_priority = raise_thread_priority(why="CAN receive")
        self._status_ns = round(pdo_map.timestamp * 1e9) if self._link else time.monotonic_ns()
        self._statusword = pdo_map[p.STATUSWORD].raw
        self._velocity = pdo_map[p.VELOCITY_ACTUAL].raw / self.counts_per_deg
        # measured with the position just before it (TPDO1 goes before TPDO2, both at one SYNC),
        # not when read: a backlog read late is old news. 0 (not known) if that position was lost
        measured, self._position_measured = self._position_measured, 0
        self._statuses.append((time.monotonic_ns(), measured, self._stands_still(self._statusword, self._velocity)))
