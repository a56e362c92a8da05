"""A turntable on a CiA 402 servo drive: python-can for the bus, canopen for SDO, PDO and NMT.

Set-up, in order: NMT pre-operational and the drive's heartbeat awaited (canopen's
BaseNode402.setup_pdos asserts a known NMT state, issue #309); the drive's heartbeat producer
and its consumer of ours (0x1016: it stops itself if the host goes silent) configured; TPDO1
(position actual + sample time) and TPDO2 (statusword + velocity actual) mapped on SYNC; the
402 state machine set up from those maps (read_pdos=False: no second upload); NMT operational,
SYNC started, the first TPDO awaited (tpdo values start at 0); then Operation Enabled, with
state timeouts raised for slow links. Controlword and set-points go by SDO, so no RPDO can be
"periodic" and silently not sent (pitfall of BaseNode402.controlword). Fault reset is done by
hand and confirmed (BaseNode402.reset_from_fault does not confirm).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import can
import canopen
from canopen.profiles.p402 import BaseNode402

from rishw import cia402 as p
from rishw.drivers.turntable.base import PositionSample, Turntable, TurntableError, TurntableFault, TurntableStatus

HOST_NODE_ID = 0x7F
# We send controlword and modes by SDO on purpose (see above); p402 would warn on every use.
logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)


class Cia402Turntable(Turntable):
    def __init__(self, channel: str, interface: str = "slcan", bitrate: int = 500_000, node_id: int = 1,
                 counts_per_deg: float = 10_000.0, gear_ratio: float = 1.0, sync_period_s: float = 0.01,
                 heartbeat_ms: int = 100,
                 drive_heartbeat_ms: int = 100, bus_kwargs: dict | None = None, sdo_timeout_s: float = 1.0,
                 enable: bool = True, **limits) -> None:
        super().__init__(**limits)
        self.channel, self.interface, self.bitrate, self.node_id = channel, interface, bitrate, node_id
        # counts_per_deg at the motor's encoder, gear_ratio motor turns per table turn: counts per table degree
        if not (counts_per_deg > 0 and gear_ratio > 0):
            raise TurntableError(f"counts_per_deg={counts_per_deg!r}, gear_ratio={gear_ratio!r}: both must be > 0")
        self.counts_per_deg = float(counts_per_deg) * float(gear_ratio)
        self.sync_period_s, self.heartbeat_ms, self.drive_heartbeat_ms = sync_period_s, heartbeat_ms, drive_heartbeat_ms
        self.bus_kwargs = dict(bus_kwargs or {})
        if interface == "slcan":
            self.bus_kwargs.setdefault("sleep_after_open", 0)
        self.sdo_timeout_s = sdo_timeout_s
        self.enable = enable  # False: watch only (no Operation Enabled, no heartbeat consumer, nothing on close)
        self.name = f"CiA 402 drive {node_id} on {interface} {channel}"
        self.network: canopen.Network | None = None
        self.node: BaseNode402 | None = None
        self._heartbeat_task = None
        self._drive_heartbeat_ns: int | None = None
        self._offsets: deque = deque(maxlen=200)  # host_rx_ns - drive_ns, for the drive clock
        self._statusword = 0
        self._velocity = 0.0
        self._watchdog: threading.Thread | None = None
        self._running = False
        self.lost: str | None = None

    # ------------------------------------------------------------------ set-up
    def open(self) -> None:
        self.network = canopen.Network()
        try:
            self.network.connect(interface=self.interface, channel=self.channel, bitrate=self.bitrate,
                                 **self.bus_kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            self.network = None
            raise TurntableError(f"{self.name}: cannot open the CAN adapter ({exc}); check the adapter, "
                                 f"its port and the interface name") from None
        node = BaseNode402(self.node_id, p.object_dictionary(self.node_id))
        self.network.add_node(node)
        self.node = node
        node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s  # generous: a late reply must not pair with the next request
        node.sdo.MAX_RETRIES = 2
        node.TIMEOUT_SWITCH_STATE_SINGLE = 1.0
        node.TIMEOUT_SWITCH_STATE_FINAL = 3.0
        node.TIMEOUT_CHECK_TPDO = 0.5
        try:
            self._bring_up(node)
        except Exception as exc:  # noqa: BLE001 - whatever failed, SYNC and our heartbeat must not go on
            self.close()
            raise TurntableError(f"{self.name}: set-up failed ({type(exc).__name__}: {exc}); check power, "
                                 f"wiring, termination, the bit rate ({self.bitrate}) and the node id") from None
        self._running = True
        self._watchdog = threading.Thread(target=self._watch, name="cia402-heartbeat-watch", daemon=True)
        self._watchdog.start()
        self.log.info("turntable drive enabled", drive=self.name, state=node.state)

    def _bring_up(self, node: BaseNode402) -> None:
        node.nmt.add_heartbeat_callback(self._on_heartbeat)
        node.nmt.state = "PRE-OPERATIONAL"
        node.nmt.wait_for_heartbeat(timeout=max(2.0, 3 * self.drive_heartbeat_ms / 1000))
        node.sdo[p.PRODUCER_HEARTBEAT].raw = self.drive_heartbeat_ms
        if self.enable:
            self._heartbeat_task = self.network.send_periodic(0x700 + HOST_NODE_ID, [0x05], self.heartbeat_ms / 1000)
            node.sdo[p.CONSUMER_HEARTBEAT][1].raw = (HOST_NODE_ID << 16) | int(self.heartbeat_ms * 1.5)
        node.sdo[p.SOFTWARE_LIMITS][1].raw = round(self.min_deg * self.counts_per_deg)
        node.sdo[p.SOFTWARE_LIMITS][2].raw = round(self.max_deg * self.counts_per_deg)
        node.tpdo.read()
        node.rpdo.read()
        for n in (3, 4):
            node.tpdo[n].enabled = False
        for n, variables in ((1, (p.POSITION_ACTUAL, p.SAMPLE_TIME_US)), (2, (p.STATUSWORD, p.VELOCITY_ACTUAL))):
            tpdo = node.tpdo[n]
            tpdo.clear()
            for index in variables:
                tpdo.add_variable(index)
            tpdo.trans_type = 1
            tpdo.enabled = True
        for rpdo in node.rpdo.map.values():
            rpdo.enabled = False
        node.pdo.save()
        node.emcy.add_callback(self._on_emcy)
        node.tpdo[1].add_callback(self._on_position)
        node.tpdo[2].add_callback(self._on_status)
        node.setup_402_state_machine(read_pdos=False)
        node.nmt.state = "OPERATIONAL"
        self.network.sync.start(self.sync_period_s)
        if node.tpdo[2].wait_for_reception(1.0) is None:
            raise RuntimeError("no TPDO after NMT start and SYNC")
        if not self.enable:
            return
        if node.state == "FAULT":
            self.reset_fault()
        node.state = "OPERATION ENABLED"

    def close(self) -> None:
        self._running = False
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(timeout=2)
        if self.network is not None:
            try:
                if self.node is not None and self.lost is None and self.enable:
                    self.node.sdo[p.CONTROLWORD].raw = 0x07  # disable operation: the axis holds, powered
                    self.node.sdo[p.CONSUMER_HEARTBEAT][1].raw = 0  # a clean exit is not a dead host
            except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError):
                pass
            try:
                self.network.sync.stop()
            except Exception:
                pass
            if self._heartbeat_task is not None:
                self._heartbeat_task.stop()
            self.network.disconnect()
            self.network = None

    # ------------------------------------------------------------------ stream and supervision
    def _on_heartbeat(self, state: int) -> None:
        self._drive_heartbeat_ns = time.monotonic_ns()

    def _watch(self) -> None:
        """The drive's heartbeat: missing for 3 periods means the drive or the bus is gone."""
        while self._running:
            time.sleep(self.drive_heartbeat_ms / 1000)
            seen = self._drive_heartbeat_ns
            if seen is not None and time.monotonic_ns() - seen > 3 * self.drive_heartbeat_ms * 1_000_000:
                if self.lost is None:
                    self.lost = f"no heartbeat from the drive for {3 * self.drive_heartbeat_ms} ms"
                    self._on_loss()
            elif seen is not None and self.lost and "heartbeat" in self.lost:
                self.lost = None
            try:
                self.network.check()
            except Exception as exc:  # the receive thread died (a malformed frame from the adapter)
                if self.lost is None:
                    self.lost = f"CAN receive thread failed: {exc}"
                    self._on_loss()

    def _on_loss(self) -> None:
        """The drive or the bus went quiet: ask for a quick stop, and silence our heartbeat so the
        drive's consumer trips and it stops itself even if the request never arrives."""
        self.log.error("turntable drive lost; quick stop and host heartbeat off", drive=self.name, why=self.lost)
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
        try:
            self.node.sdo[p.CONTROLWORD].raw = 0x0B
        except Exception:  # noqa: BLE001 - the bus may be gone: the heartbeat timeout still stops the drive
            pass

    def _on_position(self, pdo_map) -> None:
        received = time.monotonic_ns()
        counts = pdo_map[p.POSITION_ACTUAL].raw
        drive_ns = pdo_map[p.SAMPLE_TIME_US].raw * 1000
        # the drive's 32-bit microsecond clock, unwrapped against ours by the smallest delay seen
        self._offsets.append(received - drive_ns)
        base = min(self._offsets)
        t = drive_ns + base
        while received - t > 2**31 * 1000:
            t += 2**32 * 1000
        self._publish(PositionSample(int(t), counts / self.counts_per_deg, self._velocity, received))

    def _on_emcy(self, emcy) -> None:
        self.log.error("turntable drive emergency", drive=self.name, code=f"0x{emcy.code:04X}",
                       meaning=p.ERROR_TEXT.get(emcy.code, "drive fault"))

    def _on_status(self, pdo_map) -> None:
        self._statusword = pdo_map[p.STATUSWORD].raw
        self._velocity = pdo_map[p.VELOCITY_ACTUAL].raw / self.counts_per_deg

    # ------------------------------------------------------------------ commands
    def _ready(self) -> BaseNode402:
        if self.node is None:
            raise TurntableError(f"{self.name}: not open")
        if self.lost:
            raise TurntableError(f"{self.name}: {self.lost}; check the drive's power and the CAN cable")
        fault = self.fault()
        if fault:
            raise TurntableFault(f"{self.name}: drive fault: {fault}; clear it with reset_fault()")
        age = time.monotonic_ns() - self.latest().received_ns
        if age > 5 * self.sync_period_s * 1e9:
            raise TurntableError(f"{self.name}: no position from the drive for {age / 1e6:.0f} ms (SYNC or TPDOs "
                                 f"stopped); check the CAN link")
        if p.state_of(self._statusword) != "OPERATION ENABLED":  # after a quick stop, for one
            self.node.state = "OPERATION ENABLED"
        return self.node

    def _sdo(self, fn):
        try:
            return fn()
        except canopen.SdoAbortedError as exc:
            raise TurntableError(f"{self.name}: the drive refused ({exc})") from None
        except (canopen.SdoCommunicationError, can.CanError) as exc:
            raise TurntableError(f"{self.name}: no answer from the drive ({exc}); check the CAN link") from None

    def _set_mode(self, node: BaseNode402, mode: int) -> None:
        if node.sdo[p.MODES_OF_OPERATION].raw != mode:  # by SDO: op_mode's setter swallows failures
            self._write_verified(node, {p.MODES_OF_OPERATION: mode})

    def _write_verified(self, node: BaseNode402, values: dict[int, int]) -> None:
        """Write set-points and read them back: slcan's serial link has no CRC of its own, so a
        garbled byte can turn into another valid number; one rewrite, then a clear error."""
        for attempt in range(2):
            for index, value in values.items():
                node.sdo[index].raw = value
            wrong = {hex(i): node.sdo[i].raw for i, v in values.items() if node.sdo[i].raw != v}
            if not wrong:
                return
            self.log.warning("turntable set-point read back wrong, rewriting", drive=self.name, wrong=wrong)
        raise TurntableError(f"{self.name}: set-points do not read back as written ({wrong}); check the CAN link")

    def _trigger(self, node: BaseNode402, started) -> None:
        """Controlword new set-point; confirmed by the drive starting (or being at the target)."""
        for attempt in range(2):
            node.sdo[p.CONTROLWORD].raw = 0x0F
            node.sdo[p.CONTROLWORD].raw = 0x0F | p.CW_NEW_SET_POINT | p.CW_CHANGE_IMMEDIATELY
            deadline = time.monotonic() + max(0.3, 5 * self.sync_period_s)
            while not self._statusword & p.SW_SET_POINT_ACK and time.monotonic() < deadline:
                time.sleep(self.sync_period_s / 2)  # the drive saw the edge (set-point acknowledge)
            node.sdo[p.CONTROLWORD].raw = 0x0F
            while time.monotonic() < deadline:
                if started():
                    return
                time.sleep(self.sync_period_s / 2)
            state = p.state_of(node.sdo[p.STATUSWORD].raw)
            if state != "OPERATION ENABLED":
                raise TurntableError(f"{self.name}: the drive left Operation Enabled ({state}) instead of moving")
            self.log.warning("turntable did not start, triggering again", drive=self.name)
        raise TurntableError(f"{self.name}: the drive did not start the move; check the CAN link")

    def move_to(self, angle_deg: float, speed_deg_s: float | None = None) -> None:
        angle = self.check_angle(angle_deg)
        speed = self.check_speed(speed_deg_s if speed_deg_s is not None else self.max_speed_deg_s)
        node = self._ready()
        target = round(angle * self.counts_per_deg)
        before = self.latest().angle_deg

        def started() -> bool:
            now = self.latest().angle_deg
            return abs(now - before) > 2 / self.counts_per_deg or abs(now - angle) <= 1 / self.counts_per_deg

        def go():
            self._set_mode(node, p.MODE_PROFILE_POSITION)
            self._write_verified(node, {p.PROFILE_VELOCITY: round(abs(speed) * self.counts_per_deg),
                                        p.TARGET_POSITION: target})
            self._trigger(node, started)
        self._sdo_or_halt(go)

    def run(self, velocity_deg_s: float) -> None:
        velocity = self.check_speed(velocity_deg_s)
        node = self._ready()

        def go():
            self._set_mode(node, p.MODE_PROFILE_VELOCITY)
            # the new velocity first, then the halt bit cleared: never a moment at the old set-point
            self._write_verified(node, {p.TARGET_VELOCITY: round(velocity * self.counts_per_deg)})
            node.sdo[p.CONTROLWORD].raw = 0x0F
            deadline = time.monotonic() + max(0.3, 5 * self.sync_period_s)
            while velocity and self._velocity * velocity <= 0:  # confirmed by the drive turning
                if time.monotonic() > deadline:
                    raise TurntableError(f"{self.name}: the drive did not start turning; check the CAN link")
                time.sleep(self.sync_period_s / 2)
        self._sdo_or_halt(go)

    def _sdo_or_halt(self, fn) -> None:
        """A command that fails half-way may have set the axis moving: halt it before reporting."""
        try:
            self._sdo(fn)
        except TurntableError:
            try:
                self.node.sdo[p.CONTROLWORD].raw = 0x0F | p.CW_HALT
                self.log.warning("turntable halted after a failed command", drive=self.name)
            except Exception:  # noqa: BLE001 - the original error says what went wrong
                self.log.error("turntable halt after a failed command failed", drive=self.name)
            raise

    def stop(self, confirm_s: float = 3.0) -> None:
        """Decelerate to a stop (halt bit), confirmed by the velocity the drive reports; it stays enabled."""
        if self.node is None:
            return
        self._sdo(lambda: setattr(self.node.sdo[p.CONTROLWORD], "raw", 0x0F | p.CW_HALT))
        self.log.info("turntable stop sent", drive=self.name)
        deadline = time.monotonic() + confirm_s
        while abs(self._sdo(lambda: self.node.sdo[p.VELOCITY_ACTUAL].raw)) > 0:
            if time.monotonic() > deadline:
                self.log.critical("turntable did not stop", drive=self.name)
                raise TurntableError(f"{self.name}: still turning {confirm_s:g} s after halt; quick stop or "
                                     f"switch the drive off")
            time.sleep(self.sync_period_s)
        self.log.info("turntable stopped", drive=self.name)

    def quick_stop(self) -> None:
        if self.node is None:
            return
        self._sdo(lambda: setattr(self.node.sdo[p.CONTROLWORD], "raw", 0x0B))  # quick stop: bit 2 cleared
        self.log.warning("turntable quick stop sent", drive=self.name)

    def set_position(self, angle_deg: float = 0.0) -> None:
        """Relabel the current position by homing method 35 (home on the current position)."""
        node = self._ready()
        if self.status().moving:
            raise TurntableError(f"{self.name}: zeroing needs the table standing still; stop it first")

        def go():
            self._write_verified(node, {p.MODES_OF_OPERATION: p.MODE_HOMING,
                                        p.HOMING_METHOD: p.HOMING_ON_CURRENT_POSITION,
                                        p.HOME_OFFSET: round(angle_deg * self.counts_per_deg)})
            node.sdo[p.CONTROLWORD].raw = 0x0F
            node.sdo[p.CONTROLWORD].raw = 0x0F | p.CW_NEW_SET_POINT  # homing operation start
            deadline = time.monotonic() + 1.0
            while not node.sdo[p.STATUSWORD].raw & p.SW_HOMING_ATTAINED:
                if time.monotonic() > deadline:
                    raise TurntableError(f"{self.name}: homing (method 35) not attained within 1 s")
                time.sleep(self.sync_period_s)
            node.sdo[p.CONTROLWORD].raw = 0x0F
        self._sdo_or_halt(go)
        self.wait_for(lambda s: abs(s.angle_deg - angle_deg) < 2 / self.counts_per_deg, timeout=1.0)

    def reset_fault(self, timeout: float = 2.0) -> None:
        node = self.node
        self._sdo(lambda: setattr(node.sdo[p.CONTROLWORD], "raw", 0x00))
        self._sdo(lambda: setattr(node.sdo[p.CONTROLWORD], "raw", p.CW_FAULT_RESET))
        deadline = time.monotonic() + timeout
        while p.state_of(self._sdo(lambda: node.sdo[p.STATUSWORD].raw)) == "FAULT":
            if time.monotonic() > deadline:
                raise TurntableFault(f"{self.name}: the fault did not clear: {self.fault()}")
            time.sleep(0.01)
        node.state = "OPERATION ENABLED"

    def fault(self) -> str | None:
        if p.state_of(self._statusword) not in ("FAULT", "FAULT REACTION ACTIVE"):
            return None
        try:
            code = self.node.sdo[p.ERROR_CODE].raw
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError, can.CanError):
            code = 0xFF00
        return f"0x{code:04X} {p.ERROR_TEXT.get(code, 'drive fault')}"

    def status(self) -> TurntableStatus:
        sample = self.latest()
        state = p.state_of(self._statusword)
        moving = abs(self._velocity) > 1e-6 or (state == "OPERATION ENABLED" and not self._statusword & p.SW_TARGET_REACHED)
        return TurntableStatus(sample.angle_deg, self._velocity, moving, self.fault(), state)
