"""A turntable on a CiA 402 servo drive: python-can for the bus, canopen for SDO, PDO and NMT.

Only CiA 301/402 standard objects are used (a drive-side sample-time object is an option).
Set-up and close are in cia402_setup. Controlword and set-points go by SDO, all of them through
one lock: canopen's SDO client is not thread-safe, and the watchdog issues SDOs too.

SYNC and the host heartbeat come from one thread of ours, which records the instant of every
SYNC: a drive samples at SYNC, so each synchronous TPDO is stamped with the SYNC it answers
(cia402_supervision: the cyclic side, the watch and the stream). With can_link=True the
adapter, SYNC, the heartbeat and the watch of the drive live in the CAN link process instead
(rishw.realtime.can_link), so that nothing this process does (a GIL held, a busy host) delays
them; canopen runs here on its LinkBus, and this process sends the link a keepalive (frozen for
host_timeout_ms, it is taken for dead). Not yet the default: see docs/turntable.md.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque

import can
import canopen

from rishw import cia402 as p
from rishw.drivers.turntable.base import PositionSample, Turntable, TurntableError, TurntableFault, TurntableStatus
from rishw.drivers.turntable.cia402_setup import SdoRefused, SetUp
from rishw.drivers.turntable.cia402_supervision import NMT_OPERATIONAL, Supervision
from rishw.realtime.can_link import LinkBus

STANDSTILL_SAMPLES = 3  # consecutive statuses that stand still: stopped
AT_LIMIT_DEG = 0.01  # this close to a soft limit, a jog outward is refused (a braked stop lands about there)
SET_POINT_ACK_S = 1.0  # the drive acknowledges a set-point within this (a cycle, and SDO round trips on a busy host)
# canopen logs every SDO retry and abort; the driver reports what they mean, once
for _name in ("canopen", "canopen.sdo.client", "canopen.profiles.p402"):
    logging.getLogger(_name).setLevel(logging.CRITICAL)


class Cia402Turntable(SetUp, Supervision, Turntable):
    protection = "the drive's heartbeat consumer (0x1016) quick-stops the drive within consumer_ms of the host's death"

    def __init__(self, channel: str, interface: str = "slcan", bitrate: int = 500_000, node_id: int = 1,
                 counts_per_deg: float = 10_000.0, gear_ratio: float = 1.0, sync_period_s: float = 0.01,
                 heartbeat_ms: int = 100, consumer_ms: int = 400, drive_heartbeat_ms: int = 100,
                 drive_timeout_ms: int = 800, host_timeout_ms: int = 1000, can_link: bool = False,
                 sample_time_index: int | None = None, bus_kwargs: dict | None = None, sdo_timeout_s: float = 0.5,
                 enable: bool = True, reset_fault: bool = False, **limits) -> None:
        super().__init__(**limits)
        _check_int("node_id", node_id, 1, 127)
        _check_int("bitrate", bitrate, 10_000, 1_000_000)
        for name, value in (("counts_per_deg", counts_per_deg), ("gear_ratio", gear_ratio),
                            ("sdo_timeout_s", sdo_timeout_s)):
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value < math.inf):
                raise TurntableError(f"{name}={value!r}: must be a number > 0")
        if not (isinstance(sync_period_s, (int, float)) and 0.001 <= sync_period_s <= 1):
            raise TurntableError(f"sync_period_s={sync_period_s!r}: must be from 0.001 to 1 s")
        for name, value in (("heartbeat_ms", heartbeat_ms), ("consumer_ms", consumer_ms),
                            ("drive_heartbeat_ms", drive_heartbeat_ms), ("drive_timeout_ms", drive_timeout_ms),
                            ("host_timeout_ms", host_timeout_ms)):
            _check_int(name, value, 10, 65535)
        if consumer_ms < 2 * heartbeat_ms:
            raise TurntableError(f"consumer_ms={consumer_ms} must be at least twice heartbeat_ms={heartbeat_ms}: "
                                 f"one late heartbeat must not stop the drive")
        if drive_timeout_ms < 2 * drive_heartbeat_ms:
            raise TurntableError(f"drive_timeout_ms={drive_timeout_ms} must be at least twice "
                                 f"drive_heartbeat_ms={drive_heartbeat_ms}")
        if host_timeout_ms < 2 * heartbeat_ms:
            raise TurntableError(f"host_timeout_ms={host_timeout_ms} must be at least twice heartbeat_ms={heartbeat_ms}")
        if not isinstance(can_link, bool):
            raise TurntableError(f"can_link={can_link!r}: must be true or false")
        if not isinstance(channel, str) or not channel:
            raise TurntableError(f"channel={channel!r}: give the CAN adapter's channel as a string "
                                 f"(a port such as /dev/ttyACM0, socket://HOST:PORT, or can0)")
        self.channel, self.interface, self.bitrate, self.node_id = channel, interface, bitrate, node_id
        # counts_per_deg at the motor's encoder, gear_ratio motor turns per table turn: counts per table degree
        self.counts_per_deg = float(counts_per_deg) * float(gear_ratio)
        self.sync_period_s = float(sync_period_s)
        self.heartbeat_ms, self.consumer_ms = heartbeat_ms, consumer_ms
        self.drive_heartbeat_ms, self.drive_timeout_ms = drive_heartbeat_ms, drive_timeout_ms
        self.host_timeout_ms, self.can_link = host_timeout_ms, can_link
        self._link: LinkBus | None = None
        self.sample_time_index = sample_time_index
        self.bus_kwargs = dict(bus_kwargs or {})
        if interface == "slcan":
            self.bus_kwargs.setdefault("sleep_after_open", 0)
        self.sdo_timeout_s = sdo_timeout_s
        self.enable = enable  # False: read only, by SDO; nothing on the drive is written
        self.reset_fault_at_open = reset_fault
        self.name = f"CiA 402 drive {node_id} on {interface} {channel}"
        self.identity: dict = {}  # CiA 301's, read at open
        self.network: canopen.Network | None = None
        self.node: canopen.RemoteNode | None = None
        self._sdo_lock = threading.RLock()
        self._drive_heartbeat_ns: int | None = None
        self._drive_nmt: int | None = None
        self._statusword = 0
        self._velocity = 0.0
        self._statuses: deque = deque(maxlen=16)  # (ns processed, ns measured or 0, stands still) per TPDO2
        self._position_measured = 0  # the instant of the position just taken, for the status after it
        # (index, CLOCK_MONOTONIC ns just before the SYNC was sent): as many as a stream read late
        # but not yet stale may answer, so that none is matched to a later SYNC than its own
        self._syncs: deque = deque(maxlen=math.ceil(1.5 * self.stale_after_s / sync_period_s) + 16)
        self._sync_index = 0
        self._last_sample_sync = -1
        self._offsets: deque = deque(maxlen=200)  # with a drive-side sample time: host_rx_ns - drive time
        self._drive_offset: int | None = None  # the offset the stamps use (None: no sample yet)
        self._drive_sample_ns = self._drive_unwrapped_ns = 0  # the sample before: as read, and unwrapped
        self._threads: list[threading.Thread] = []
        self._running = False
        self._heartbeat_on = False
        self._sync_on = False
        self._stream_ns = 0  # the newest position's arrival, or the start of SYNC
        self._status_ns = 0  # the same for the statusword and velocity (TPDO2): faults are seen there
        self.lost: str | None = None
        self.lost_ns = 0
        self.dropped_samples = 0  # TPDOs that answer no SYNC we know of
        self.heartbeat_max_late_ns = 0  # the latest our heartbeat went out after its deadline
        self.cyclic_priority = ""  # the scheduling the SYNC/heartbeat thread got
        self._rx_priority = ""

    # ------------------------------------------------------------------ SDO, serialised
    def _var(self, index: int, sub: int):
        var = self.node.sdo[index]
        return var[sub] if sub else var

    def _get(self, index: int, sub: int = 0) -> int:
        return self._sdo(lambda: self._var(index, sub).raw)

    def _set(self, index: int, value: int, sub: int = 0) -> None:
        self._sdo(lambda: setattr(self._var(index, sub), "raw", value))

    def _sdo(self, fn):
        """One SDO transfer, under the lock. A transfer that timed out may still be answered: the
        answer would then be taken for the next request's ("Unexpected response"), so before the
        one retry the late answer is waited for and flushed."""
        try:
            with self._sdo_lock:
                try:
                    return fn()
                except canopen.SdoCommunicationError:
                    if self.lost or self.network is None:
                        raise
                    time.sleep(self.sdo_timeout_s)
                    self.node.sdo.responses = queue.Queue()
                    return fn()
        except canopen.SdoAbortedError as exc:
            raise SdoRefused(f"{self.name}: the drive refused ({exc})") from None
        except (canopen.SdoCommunicationError, can.CanError, OSError) as exc:
            why = f"; the link was lost: {self.lost}" if self.lost else "; check the CAN link"
            raise TurntableError(f"{self.name}: no answer from the drive ({exc}){why}") from None

    # ------------------------------------------------------------------ commands
    def _ready(self) -> None:
        if not self.enable:
            raise TurntableError(f"{self.name}: opened read only (enable=False); nothing can be commanded")
        self.latest()  # the link, and a fresh sample
        fault = self.fault()
        if fault:
            raise TurntableFault(f"{self.name}: drive fault: {fault}; clear it with reset_fault()")
        if p.state_of(self._statusword) != "OPERATION ENABLED":  # after a quick stop, for one
            self._enable()

    def _set_mode(self, mode: int) -> None:
        """The mode of operation, written and waited for in its display (0x6061): a drive changes
        mode at its cycle, and a set-point's edge in the old mode would be that mode's (in homing
        mode, a homing)."""
        if self._get(p.MODES_DISPLAY) == mode:
            return
        self._write_verified({p.MODES_OF_OPERATION: mode})
        deadline = time.monotonic() + 1.0
        while (shown := self._get(p.MODES_DISPLAY)) != mode:
            if time.monotonic() > deadline:
                raise TurntableError(f"{self.name}: the drive shows mode {shown}, not {mode}, 1 s after it was "
                                     f"written (0x6061); check the drive")
            time.sleep(self.sync_period_s / 4)

    def _write_verified(self, values: dict[int, int]) -> None:
        """Write set-points and read them back: slcan's serial link has no CRC of its own, so a
        garbled byte can turn into another valid number; one rewrite, then a clear error."""
        for attempt in range(2):
            for index, value in values.items():
                self._set(index, value)
            wrong = {hex(i): got for i, v in values.items() if (got := self._get(i)) != v}
            if not wrong:
                return
            self.log.warning("turntable set-point read back wrong, rewriting", drive=self.name, wrong=wrong)
        raise TurntableError(f"{self.name}: set-points do not read back as written ({wrong}); check the CAN link")

    def _trigger(self, started) -> None:
        """A new set-point by the handshake of CiA 402: bit 4 cleared and the set-point acknowledge
        (statusword bit 12) seen low, bit 4 raised and the acknowledge seen high, bit 4 cleared.
        A drive takes its controlword once a cycle, so a bit raised and cleared before it looked
        is no edge; and bit 12 is read by SDO, after the write: the stream's statusword may be
        from before it (after a homing its bit 12 is homing attained's). Confirmed by the drive
        starting (or being at the target)."""
        for attempt in range(2):
            self._set(p.CONTROLWORD, 0x0F)
            self._await_set_point_ack(False)  # ready for a new set-point
            self._set(p.CONTROLWORD, 0x0F | p.CW_NEW_SET_POINT | p.CW_CHANGE_IMMEDIATELY)
            self._await_set_point_ack(True)  # the drive took it
            self._set(p.CONTROLWORD, 0x0F)
            deadline = time.monotonic() + max(0.3, 5 * self.sync_period_s)
            while time.monotonic() < deadline:
                if started():
                    return
                time.sleep(self.sync_period_s / 2)
            state = p.state_of(self._get(p.STATUSWORD))
            if state != "OPERATION ENABLED":
                raise TurntableError(f"{self.name}: the drive left Operation Enabled ({state}) instead of moving")
            self.log.warning("turntable did not start, triggering again", drive=self.name)
        raise TurntableError(f"{self.name}: the drive did not start the move; check the CAN link")

    def _await_set_point_ack(self, high: bool) -> None:
        """Until the drive's set-point acknowledge reads `high` by SDO, or SET_POINT_ACK_S (the
        move's start decides then)."""
        deadline = time.monotonic() + SET_POINT_ACK_S
        while bool(self._get(p.STATUSWORD) & p.SW_SET_POINT_ACK) != high and time.monotonic() < deadline:
            time.sleep(self.sync_period_s / 4)

    def move_to(self, angle_deg: float, speed_deg_s: float | None = None) -> None:
        angle = self.check_angle(angle_deg)
        speed = self.check_speed(self.max_speed_deg_s if speed_deg_s is None else speed_deg_s)
        self._ready()
        target = round(angle * self.counts_per_deg)
        before = self.latest().angle_deg

        def started() -> bool:
            now = self.latest().angle_deg
            return abs(now - before) > 2 / self.counts_per_deg or abs(now - angle) <= 2 / self.counts_per_deg

        def go():
            self._set_mode(p.MODE_PROFILE_POSITION)
            self._write_verified({p.PROFILE_VELOCITY: max(1, round(speed * self.counts_per_deg)),
                                  p.TARGET_POSITION: target})
            self._trigger(started)
        self._or_halt(go)

    def run(self, velocity_deg_s: float) -> None:
        velocity = self.check_velocity(velocity_deg_s)
        self._ready()
        room = self.max_deg - self.latest().angle_deg if velocity > 0 else self.latest().angle_deg - self.min_deg
        if room <= AT_LIMIT_DEG:
            raise TurntableError(f"{self.name}: at the soft limit ({self.latest().angle_deg:.3f} deg); cannot turn "
                                 f"{'up' if velocity > 0 else 'down'}; nothing was sent")

        def go():
            self._set_mode(p.MODE_PROFILE_VELOCITY)
            # the new velocity first, then the halt bit cleared: never a moment at the old set-point
            self._write_verified({p.TARGET_VELOCITY: round(velocity * self.counts_per_deg)})
            self._set(p.CONTROLWORD, 0x0F)
            deadline = time.monotonic() + max(0.3, 5 * self.sync_period_s)
            while self._velocity * velocity <= 0 or abs(self._velocity) < self.standstill_deg_s:
                if time.monotonic() > deadline:
                    raise TurntableError(f"{self.name}: the drive did not start turning (held, or at a limit); "
                                         f"check the drive")
                self.latest()
                time.sleep(self.sync_period_s / 2)
        self._or_halt(go)

    def _or_halt(self, fn) -> None:
        """A command that fails half-way may have set the axis moving: halt it before reporting."""
        try:
            fn()
        except TurntableError:
            try:
                self._set(p.CONTROLWORD, 0x0F | p.CW_HALT)
                self.log.warning("turntable halted after a failed command", drive=self.name)
            except TurntableError:
                self.log.error("turntable halt after a failed command failed", drive=self.name)
            raise

    def stop(self, confirm_s: float = 3.0) -> None:
        """Decelerate to a stop (halt bit), confirmed by STANDSTILL_SAMPLES statuses after it that
        stand still (`_stands_still`; a servo jitters at standstill); the drive stays enabled."""
        if self.node is None or not self.enable:
            return
        if self.lost:
            self._set(p.CONTROLWORD, 0x0B)  # quick stop: a halt cannot be confirmed without the stream
            raise TurntableError(f"{self.name}: quick stop sent, not confirmed: link lost ({self.lost})")
        self._set(p.CONTROLWORD, 0x0F | p.CW_HALT)
        self.log.info("turntable stop sent", drive=self.name)
        began, deadline = time.monotonic_ns(), time.monotonic() + confirm_s
        while not self._stood_still_since(began):
            if time.monotonic() > deadline:
                self.log.critical("turntable did not stop", drive=self.name)
                raise TurntableError(f"{self.name}: still turning {confirm_s:g} s after halt; quick stop or "
                                     f"switch the drive off")
            self.latest()
            time.sleep(self.sync_period_s)
        self.log.info("turntable stopped", drive=self.name, angle_deg=round(self.latest().angle_deg, 4))

    def wait_until_stopped(self, timeout: float = 60.0) -> TurntableStatus:
        """Until STANDSTILL_SAMPLES statuses measured after this call stand still. Not the latest
        status beside the latest position: the status of a SYNC comes in the TPDO after its
        position, so a move just seen starting by its position was judged by the status before
        it (target reached, no velocity) and said stopped, turning (a loaded suite run)."""
        if not self.enable:  # read only: no stream of its own to judge by
            return super().wait_until_stopped(timeout)
        began, deadline = time.monotonic_ns(), time.monotonic() + timeout
        while not self._stood_still_since(began):
            if time.monotonic() > deadline:
                raise TurntableError(f"{self.name}: still moving after {timeout:g} s")
            status = self.status()  # the link, a fresh sample, a fault
            if status.fault:
                raise TurntableFault(f"{self.name}: drive fault: {status.fault}")
            time.sleep(self.sync_period_s)
        return self.status()

    def seen_standing_still(self, timeout_s: float) -> bool:
        """STANDSTILL_SAMPLES statuses in a row that stand still (`_stands_still`: no velocity, and
        no motion pending), measured after this call began, within timeout_s, from the stream or by SDO
        (a drive whose error behaviour, 0x1029, is pre-operational stops its PDOs after a heartbeat
        loss; SDO still answers); also with the link lost: the drive's consumer, missing our
        heartbeat, stopped it, and a link that comes back says so. What it says, not a guess.
        Bounded by timeout_s: a pair of SDO reads only while their two timeouts fit, each tried once."""
        if self.node is None:
            return False
        began = time.monotonic_ns()
        deadline = time.monotonic() + timeout_s
        read: list[bool] = []
        while True:
            if self._stood_still_since(began) or _all_still(read):
                return True
            if time.monotonic() + 2 * self.sdo_timeout_s > deadline:
                if time.monotonic() > deadline:
                    return False
                time.sleep(self.sync_period_s)
                continue
            status = self._read_once(p.STATUSWORD)
            velocity = self._read_once(p.VELOCITY_ACTUAL) if status is not None else None
            read.append(velocity is not None and self._stands_still(status, velocity / self.counts_per_deg))
            time.sleep(self.sync_period_s)

    def _read_once(self, index: int) -> int | None:
        """One SDO read, no retry, None if there is none or another transfer is under way: for a
        check that must stay within its time (`_sdo` retries)."""
        if not self._sdo_lock.acquire(blocking=False):
            return None
        try:
            return self._var(index, 0).raw
        except Exception:  # noqa: BLE001 - no answer, a garbled one, a lost link: not a reading
            return None
        finally:
            self._sdo_lock.release()

    def _stood_still_since(self, began_ns: int) -> bool:
        """STANDSTILL_SAMPLES statuses in a row from the stream, measured after began_ns, that stand
        still; one read since then that does not, or whose instant is not known, starts the row again."""
        row = 0
        for processed, measured, still in list(self._statuses):
            if processed <= began_ns:
                continue
            if not still or not measured:
                row = 0
            elif measured > began_ns:
                row += 1
        return row >= STANDSTILL_SAMPLES

    def _stands_still(self, statusword: int, velocity_deg_s: float) -> bool:
        """No velocity, and nothing pending: enabled with its target not reached is a motion that
        has not started yet (a set-point just taken) or one slower than the threshold."""
        return abs(velocity_deg_s) < self.standstill_deg_s and not (
            p.state_of(statusword) == "OPERATION ENABLED" and not statusword & p.SW_TARGET_REACHED)

    def quick_stop(self) -> None:
        if self.node is None or not self.enable:
            return
        self._set(p.CONTROLWORD, 0x0B)  # quick stop: bit 2 cleared (0x605A = 2: then Switch On Disabled)
        self.log.warning("turntable quick stop sent", drive=self.name)

    def set_position(self, angle_deg: float = 0.0) -> None:
        """Relabel the current position by homing method 35 (home on the current position)."""
        self._ready()
        if self.status().moving:
            raise TurntableError(f"{self.name}: zeroing needs the table standing still; stop it first")

        def go():
            home = round(angle_deg * self.counts_per_deg)
            # bit 4 low first: a drive in homing mode shows no sign of having taken it, but it
            # shows a change of mode, taken at the same cycle; so into homing mode from another
            self._set(p.CONTROLWORD, 0x0F)
            if self._get(p.MODES_DISPLAY) == p.MODE_HOMING:
                self._set_mode(p.MODE_PROFILE_POSITION)
            self._set_mode(p.MODE_HOMING)
            self._write_verified({p.HOMING_METHOD: p.HOMING_ON_CURRENT_POSITION, p.HOME_OFFSET: home})
            self._set(p.CONTROLWORD, 0x0F | p.CW_NEW_SET_POINT)  # homing operation start
            # held until done: homing attained may be high from a homing before, and a drive
            # takes its controlword once a cycle (an edge cleared before it looked is none)
            deadline = time.monotonic() + 1.0
            while not (self._get(p.STATUSWORD) & p.SW_HOMING_ATTAINED
                       and abs(self._get(p.POSITION_ACTUAL) - home) <= 2):
                if time.monotonic() > deadline:
                    raise TurntableError(f"{self.name}: homing (method 35) not attained within 1 s")
                time.sleep(self.sync_period_s / 4)
            self._set(p.CONTROLWORD, 0x0F)
        self._or_halt(go)
        self.wait_for(lambda s: abs(s.angle_deg - angle_deg) < 2 / self.counts_per_deg, timeout=1.0)

    def reset_fault(self, timeout: float = 2.0) -> None:
        """The explicit act that clears a drive fault (logged with its code) or a lost link: the
        supervision is re-armed and confirmed (a drive that rebooted is set up again)."""
        if self.lost:
            if not self._heartbeat_on:
                raise TurntableError(f"{self.name}: the drive is still not heard ({self.lost}); check the link")
            self.log.warning("turntable link loss cleared by reset_fault", drive=self.name, was=self.lost)
            self._stream_ns = self._status_ns = time.monotonic_ns()  # the stream is judged afresh from here
            self._tell("rearm")
            self.lost = None
            if self._drive_nmt != NMT_OPERATIONAL:
                self.log.warning("turntable drive restarted meanwhile; setting it up again", drive=self.name)
            self._configure()
        statusword = self._get(p.STATUSWORD)
        if p.state_of(statusword) in ("FAULT", "FAULT REACTION ACTIVE"):
            code = self._get(p.ERROR_CODE)
            self.log.warning("turntable drive fault cleared on request", drive=self.name, code=f"0x{code:04X}",
                             meaning=p.ERROR_TEXT.get(code, "drive fault"))
            self._set(p.CONTROLWORD, 0x00)
            self._set(p.CONTROLWORD, p.CW_FAULT_RESET)
            deadline = time.monotonic() + timeout
            while p.state_of(self._get(p.STATUSWORD)) in ("FAULT", "FAULT REACTION ACTIVE"):
                if time.monotonic() > deadline:
                    raise TurntableFault(f"{self.name}: the fault did not clear: {self.fault()}")
                time.sleep(0.01)
        self._supervise()
        self._enable()

    def fault(self) -> str | None:
        if p.state_of(self._statusword) not in ("FAULT", "FAULT REACTION ACTIVE"):
            return None
        try:
            code = self._get(p.ERROR_CODE)
        except TurntableError:
            code = 0xFF00
        return p.fault_text(code)

    def status(self) -> TurntableStatus:
        if not self.enable:  # read only: everything by SDO
            self._statusword = self._get(p.STATUSWORD)
            self._velocity = self._get(p.VELOCITY_ACTUAL) / self.counts_per_deg
            now = time.monotonic_ns()
            self._publish(PositionSample(now, self._get(p.POSITION_ACTUAL) / self.counts_per_deg, self._velocity, now))
            sample = self.samples[-1]
        else:
            sample = self.latest()
        statusword, velocity = self._statusword, self._velocity  # once: the receive thread updates them
        return TurntableStatus(sample.angle_deg, velocity, not self._stands_still(statusword, velocity), self.fault(),
                               p.state_of(statusword))


def _all_still(statuses: list[bool]) -> bool:
    return len(statuses) >= STANDSTILL_SAMPLES and all(statuses[-STANDSTILL_SAMPLES:])


def _check_int(name: str, value, lo: int, hi: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
        raise TurntableError(f"{name}={value!r}: must be a whole number from {lo} to {hi}")
