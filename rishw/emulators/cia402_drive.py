"""A CiA 402 servo drive on CANopen, emulated on canopen's LocalNode.

LocalNode gives the SDO server and the object dictionary; what a slave needs beyond that is
written here (canopen leaves it to the application, see docs/turntable.md): the 402 state
machine driven by the controlword (by SDO or RPDO), profile position and profile velocity on
the World's axis, TPDOs sent on SYNC (transmission types 1-240) with their values refreshed
from the axis, NMT start/stop/reset with boot-up, the heartbeat producer (0x1017) and a
heartbeat consumer (0x1016) that quick-stops and faults the drive when the host goes silent,
and the option codes 0x605A (quick stop) and 0x605D (halt). Only CiA 301/402 standard objects,
as a real drive has them; a manufacturer sample-time object (0x2100, the drive's microsecond
clock at the SYNC, with an offset and a drift of its own) only when asked for. A fault reaches
the statusword the instant it happens (it is checked at every read, not by a poll), and at
standstill the encoder jitters by a count, as a servo's does. Every SYNC's true sampling
instant is kept for the backdoor. Positions are in encoder counts, velocities in counts/s.
"""

from __future__ import annotations

import random
import threading
import time
from collections import deque

import canopen
from canopen.sdo.exceptions import SdoAbortedError

from rishw import cia402 as p
from rishw.emulators.motion import Axis

ABORT_RANGE = 0x06090030  # value range of parameter exceeded
ABORT_STATE = 0x08000022  # data cannot be transferred because of the present device state


class Cia402Drive:
    def __init__(self, axis: Axis, channel: str, node_id: int = 1, sample_time_object: bool = False,
                 clock_offset_us: int = 0, clock_drift_ppm: float = 0.0, seed: int = 0) -> None:
        self.axis = axis
        self.node_id = node_id
        self.counts_per_deg = axis.limits.counts_per_deg
        self.sample_time_object = sample_time_object
        self.clock_offset_us, self.clock_drift_ppm = clock_offset_us, clock_drift_ppm
        self._epoch_ns = time.monotonic_ns()
        self._rng = random.Random(seed)
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = canopen.LocalNode(node_id, p.object_dictionary(node_id, p.SAMPLE_TIME_US if sample_time_object
                                                                    else None))
        self.network.add_node(self.node)
        self.lock = threading.RLock()
        self.state = "SWITCH ON DISABLED"
        self.mode = 0
        self.controlword = 0  # as the 402 state machine last took it
        self.controlword_cycle_s = 0.0  # > 0: taken once a cycle, the latest written (a real drive's way)
        self._controlword_written: int | None = None  # written since the last cycle
        self._mode_written: int | None = None  # the same for the mode of operation (0x6060)
        self.error_code = 0
        self.homed = False
        self.sync_count = 0
        self.heartbeat_seen_ns: int | None = None
        self.heartbeat_max_gap_ns = 0  # the longest the host's heartbeat was unheard (for the soak)
        self.sample_us = 0
        self.sampled: deque = deque(maxlen=5000)  # (SYNC count, true host ns of the sampling, counts)
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.network.subscribe(0x80, self._on_sync)
        self.network.subscribe(0, self._on_nmt)
        self._consumer: tuple[int, int] | None = None  # (node id, timeout ms)
        self._running = True
        self._watch = threading.Thread(target=self._watchdog, name="cia402-watchdog", daemon=True)
        self._boot()
        self._watch.start()

    def stop(self) -> None:
        self._running = False
        self._watch.join(timeout=2)
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()

    # ------------------------------------------------------------------ NMT
    def _boot(self) -> None:
        self.node.tpdo.read(from_od=True)
        self.node.rpdo.read(from_od=True)
        for rpdo in self.node.rpdo.map.values():
            rpdo.add_callback(self._on_rpdo)
        self.node.nmt.state = "INITIALISING"  # boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"  # starts the heartbeat from 0x1017

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        command = data[0]
        if command == 1:  # start: the master may have remapped the PDOs meanwhile
            self.node.tpdo.read()
            self.node.rpdo.read()
            for rpdo in self.node.rpdo.map.values():
                rpdo.add_callback(self._on_rpdo)
        elif command in (2, 0x81, 0x82):  # stop, reset node, reset communication
            with self.lock:
                if self.state == "OPERATION ENABLED":
                    self.axis.stop(quick=True)
                    self.state = "SWITCH ON DISABLED"
            if command in (0x81, 0x82):
                self._consumer, self.heartbeat_seen_ns = None, None
                self.node.nmt.state = "INITIALISING"
                self.node.nmt.state = "PRE-OPERATIONAL"

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # heard when it arrived (the adapter's CLOCK_MONOTONIC stamp), as a drive's CAN controller
        # hears it, not when this emulator's thread got round to it
        now = min(int(timestamp * 1e9), time.monotonic_ns())
        if self.heartbeat_seen_ns is not None:
            self.heartbeat_max_gap_ns = max(self.heartbeat_max_gap_ns, now - self.heartbeat_seen_ns)
        self.heartbeat_seen_ns = now

    def _watchdog(self) -> None:
        """Heartbeat consumer, every 5 ms (a drive's supervision cycle), and, with
        controlword_cycle_s, the controlword and the mode taken at each cycle: only the latest
        written counts, so a bit raised and cleared between two cycles is no edge, as on a real
        drive."""
        next_cycle = 0.0
        while self._running:
            time.sleep(0.005)
            with self.lock:
                now = time.monotonic()
                if now >= next_cycle:
                    next_cycle = now + self.controlword_cycle_s
                    self._take_written()
                consumer, seen = self._consumer, self.heartbeat_seen_ns
                if consumer and seen is not None and time.monotonic_ns() - seen > consumer[1] * 1_000_000:
                    self.heartbeat_max_gap_ns = max(self.heartbeat_max_gap_ns, time.monotonic_ns() - seen)
                    self._fault(0x8130)
                    self.heartbeat_seen_ns = None  # reported once; a new heartbeat re-arms it
                self._update_state()

    def _update_state(self) -> None:
        """The state as of now: an axis fault is a drive fault the instant it happened (called at
        every read of the statusword, so no SYNC reports a state the drive has already left)."""
        with self.lock:
            if self.axis.fault and self.state not in ("FAULT", "FAULT REACTION ACTIVE"):
                self._fault(0x8611 if "following" in self.axis.fault else
                            0x7320 if "limit" in self.axis.fault else 0xFF00)
            if self.state == "FAULT REACTION ACTIVE" and not self.axis.moving():
                self.state = "FAULT"
            if self.state == "QUICK STOP ACTIVE" and not self.axis.moving() \
                    and self._get(p.QUICK_STOP_OPTION) in (1, 2, 3, 4):  # 5..8 stay in Quick Stop Active
                self.state = "SWITCH ON DISABLED"

    def _fault(self, code: int) -> None:
        if self.state in ("FAULT", "FAULT REACTION ACTIVE"):
            return
        self.error_code = code
        self.axis.set_fault(p.ERROR_TEXT.get(code, "drive fault"))
        self.state = "FAULT REACTION ACTIVE"
        try:
            self.node.emcy.send(code, register=0x01)
        except Exception:  # an EMCY that cannot be sent must not hide the fault itself
            pass

    def set_controlword_cycle(self, seconds: float) -> None:
        with self.lock:
            self.controlword_cycle_s = seconds
            if not seconds:
                self._take_written()  # what was written is taken now

    def _take_written(self) -> None:
        """The cycle's look at what was written since the last: the mode, then the controlword."""
        if self._mode_written is not None:
            mode, self._mode_written = self._mode_written, None
            self._take_mode(mode)
        if self._controlword_written is not None:
            written, self._controlword_written = self._controlword_written, None
            self._controlword(written)

    # ------------------------------------------------------------------ 402 state machine
    def _controlword(self, cw: int) -> None:
        with self.lock:
            previous, self.controlword = self.controlword, cw
            s = self.state
            if s == "FAULT":
                if cw & p.CW_FAULT_RESET and not previous & p.CW_FAULT_RESET:
                    self.axis.clear_fault()
                    self.error_code = 0
                    self.state = "SWITCH ON DISABLED"
                return
            if s == "FAULT REACTION ACTIVE":
                return
            command = cw & 0x8F
            if not cw & p.CW_ENABLE_VOLTAGE:  # disable voltage
                new = "SWITCH ON DISABLED"
            elif not cw & p.CW_QUICK_STOP:  # quick stop
                new = "QUICK STOP ACTIVE" if s == "OPERATION ENABLED" else "SWITCH ON DISABLED"
            elif command & 0x07 == 0x06:  # shutdown
                new = "READY TO SWITCH ON" if s != "QUICK STOP ACTIVE" else s
            elif command & 0x0F == 0x07:  # switch on / disable operation
                new = "SWITCHED ON" if s in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED") else s
            elif command & 0x0F == 0x0F:  # enable operation
                new = "OPERATION ENABLED" if s in ("SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE") else s
                if s == "READY TO SWITCH ON":
                    new = s
            else:
                new = s
            if s == "OPERATION ENABLED" and new != s:
                self.axis.stop(quick=new == "QUICK STOP ACTIVE")
            self.state = new
            if new != "OPERATION ENABLED":
                return
            if cw & p.CW_HALT:
                self.axis.stop(quick=self._get(p.HALT_OPTION) == 2)  # 1: profile ramp, 2: quick-stop ramp
                return
            if self.mode == p.MODE_PROFILE_POSITION and cw & p.CW_NEW_SET_POINT and not previous & p.CW_NEW_SET_POINT:
                self._start_position_move()
            elif self.mode == p.MODE_HOMING and cw & p.CW_NEW_SET_POINT and not previous & p.CW_NEW_SET_POINT:
                self._home()
            elif self.mode == p.MODE_PROFILE_VELOCITY:  # PV follows 0x60FF whenever enabled and not halted
                self._start_velocity()

    def _take_mode(self, mode: int) -> None:
        """A mode of operation taken (0x6061 shows it from now)."""
        if self.mode != mode and self.state == "OPERATION ENABLED":
            self.axis.stop()
        self.mode = mode
        if mode == p.MODE_PROFILE_VELOCITY and self.state == "OPERATION ENABLED" and not self.controlword & p.CW_HALT:
            self._start_velocity()

    def _start_position_move(self) -> None:
        target = self._get(p.TARGET_POSITION) / self.counts_per_deg
        speed = self._get(p.PROFILE_VELOCITY) / self.counts_per_deg  # 0: the profile does not advance
        try:
            self.axis.seek(target, speed)
        except ValueError:
            self._fault(0xFF00)

    def _home(self) -> None:
        """Homing method 35 only: the axis stands where it is and that position becomes the home offset."""
        self.homed = False
        if self._get(p.HOMING_METHOD) != p.HOMING_ON_CURRENT_POSITION or self.axis.moving():
            self._fault(0xFF00)
            return
        self.axis.relabel(self._get(p.HOME_OFFSET) / self.counts_per_deg)
        self.homed = True

    def _start_velocity(self) -> None:
        self.axis.run(self._get(p.TARGET_VELOCITY) / self.counts_per_deg)

    def _get(self, index: int, sub: int = 0) -> int:
        return self.node.sdo[index].raw if sub == 0 else self.node.sdo[index][sub].raw

    def statusword(self) -> int:
        with self.lock:
            self._update_state()
            sw = p.STATE_BITS[self.state] | p.SW_REMOTE
            if self.state not in ("SWITCH ON DISABLED",):
                sw |= p.VOLTAGE_ENABLED
            if self.state in ("FAULT", "FAULT REACTION ACTIVE"):
                sw |= 0x20  # quick stop bit: not active
            if not self.axis.moving():
                sw |= p.SW_TARGET_REACHED
            if self.mode == p.MODE_PROFILE_POSITION and self.controlword & p.CW_NEW_SET_POINT:
                sw |= p.SW_SET_POINT_ACK
            if self.mode == p.MODE_HOMING and self.homed:
                sw |= p.SW_HOMING_ATTAINED
            if self.error_code == 0x8611:
                sw |= p.SW_FOLLOWING_ERROR
            return sw

    # ------------------------------------------------------------------ dictionary hooks
    def _measure(self, step: bool = False, at_ns: int | None = None) -> tuple[int, int, int]:
        """(true host ns, position counts, velocity counts/s) of one sampling of the encoder, now
        or at at_ns (a SYNC's arrival: a drive latches its encoder in hardware when SYNC comes)."""
        with self.axis.lock:
            if step:
                self.axis.step()
            now = time.monotonic_ns() if at_ns is None else min(at_ns, time.monotonic_ns())
            reading = self.axis.encoder_deg() if at_ns is None else self.axis.encoder_deg_at(now)
            position = round(reading * self.counts_per_deg)
            velocity = round(self.axis.velocity * self.counts_per_deg)
            if not self.axis.moving():  # a servo holding position jitters by a count
                jitter = self._rng.choice((-1, 0, 1))
                position, velocity = position + jitter, jitter * 100
        return now, position, velocity

    def _values(self, measured: tuple[int, int, int] | None = None) -> dict[int, int]:
        _, position, velocity = measured or self._measure()
        return {p.STATUSWORD: self.statusword(), p.POSITION_ACTUAL: position, p.VELOCITY_ACTUAL: velocity,
                p.MODES_DISPLAY: self.mode, p.ERROR_CODE: self.error_code}

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        if index == p.SAMPLE_TIME_US and self.sample_time_object:
            return self._now_us()
        if index in (p.STATUSWORD, p.POSITION_ACTUAL, p.VELOCITY_ACTUAL, p.MODES_DISPLAY, p.ERROR_CODE):
            return self._values()[index]
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        value = od.decode_raw(data)
        if index == p.CONTROLWORD:
            with self.lock:
                if self.controlword_cycle_s:
                    self._controlword_written = value
                else:
                    self._controlword(value)
        elif index == p.MODES_OF_OPERATION:
            if value not in (p.MODE_PROFILE_POSITION, p.MODE_PROFILE_VELOCITY, p.MODE_HOMING):
                raise SdoAbortedError(ABORT_RANGE)
            with self.lock:
                if self.controlword_cycle_s:
                    self._mode_written = value
                else:
                    self._take_mode(value)
        elif index == p.TARGET_POSITION:
            lo, hi = self._get(p.SOFTWARE_LIMITS, 1), self._get(p.SOFTWARE_LIMITS, 2)
            if not lo <= value <= hi:
                raise SdoAbortedError(ABORT_RANGE)
        elif index == p.TARGET_VELOCITY:
            with self.lock:
                if self.state == "OPERATION ENABLED" and self.mode == p.MODE_PROFILE_VELOCITY \
                        and not self.controlword & p.CW_HALT:
                    self.axis.run(value / self.counts_per_deg)
        elif index == p.SOFTWARE_LIMITS and subindex in (1, 2):
            limit = value / self.counts_per_deg
            with self.axis.lock:
                if subindex == 1:
                    self.axis.soft_min_deg = max(limit, self.axis.limits.soft_min_deg)
                else:
                    self.axis.soft_max_deg = min(limit, self.axis.limits.soft_max_deg)
        elif index == p.CONSUMER_HEARTBEAT and subindex == 1:
            node, ms = (value >> 16) & 0x7F, value & 0xFFFF
            with self.lock:
                if self._consumer:
                    self.network.unsubscribe(0x700 + self._consumer[0], self._on_heartbeat)
                self._consumer = (node, ms) if node and ms else None
                self.heartbeat_seen_ns = None
                if self._consumer:
                    self.network.subscribe(0x700 + node, self._on_heartbeat)

    def _on_rpdo(self, pdo_map) -> None:
        """An RPDO arrived: its values are written as if by SDO (LocalNode leaves that to us)."""
        for var in pdo_map.map:
            data = bytes(var.get_data())
            self._on_write(var.index, var.subindex, var.od, data)
            self.node.data_store.setdefault(var.index, {})[var.subindex] = data

    # ------------------------------------------------------------------ SYNC and TPDOs
    def _now_us(self, host_ns: int | None = None) -> int:
        """The drive's own 32-bit microsecond clock: its offset and its drift against the host's."""
        elapsed = (time.monotonic_ns() if host_ns is None else host_ns) - self._epoch_ns
        return int(self.clock_offset_us + elapsed * (1 + self.clock_drift_ppm * 1e-6) / 1000) & 0xFFFFFFFF

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        measured = self._measure(step=True, at_ns=int(timestamp * 1e9))  # the adapter's CLOCK_MONOTONIC stamp
        now = measured[0]
        values = self._values(measured)
        self.sample_us = self._now_us(now)
        values[p.SAMPLE_TIME_US] = self.sample_us
        self.sync_count += 1
        self.sampled.append((self.sync_count, now, values[p.POSITION_ACTUAL]))
        for tpdo in self.node.tpdo.map.values():
            if not tpdo.enabled or not tpdo.trans_type or not 1 <= tpdo.trans_type <= 240:
                continue
            if self.sync_count % tpdo.trans_type:
                continue
            for var in tpdo.map:
                if var.index in values:
                    var.raw = values[var.index]
            tpdo.transmit()
