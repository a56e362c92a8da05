"""A turntable on a CiA 402 servo drive: python-can for the bus, canopen for SDO, PDO and NMT.

Only CiA 301/402 standard objects are used (a drive-side sample-time object is an option).
Set-up, in order: the drive's state read by SDO (a latched FAULT is an error, cleared only when
asked); NMT pre-operational and the drive's heartbeat awaited; our heartbeat started, then the
drive's consumer of it armed and read back (it stops itself if the host goes silent); software
limits and the option codes the driver relies on; TPDO1 (position actual) and TPDO2 (statusword
+ velocity actual) on SYNC; NMT operational and SYNC started; Operation Enabled by the
controlword sequence, each step confirmed by SDO. Controlword and set-points go by SDO, all of
them through one lock: canopen's SDO client is not thread-safe, and the watchdog issues SDOs too.

SYNC and the host heartbeat come from one thread of ours, which records the instant of every
SYNC: a drive samples at SYNC, so each synchronous TPDO is stamped with the SYNC it answers
(cia402_supervision: the cyclic side, the watch and the stream). With can_link=True the adapter, SYNC, the heartbeat and the watch of the drive live in the CAN
link process instead (rishw.realtime.can_link), so that nothing this process does (a GIL held,
a busy host) delays them; canopen runs here on its LinkBus, and this process sends the link a
keepalive (frozen for host_timeout_ms, it is taken for dead). Not yet the default: see
docs/turntable.md.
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
from rishw.drivers.turntable.cia402_supervision import HOST_NODE_ID, NMT_OPERATIONAL, RxErrors, Supervision
from rishw.realtime.can_link import LinkBus

STANDSTILL_SAMPLES = 3  # consecutive samples below the standstill threshold: stopped
AT_LIMIT_DEG = 0.01  # this close to a soft limit, a jog outward is refused (a braked stop lands about there)
# canopen logs every SDO retry and abort; the driver reports what they mean, once
for _name in ("canopen", "canopen.sdo.client", "canopen.profiles.p402"):
    logging.getLogger(_name).setLevel(logging.CRITICAL)


class Cia402Turntable(Supervision, Turntable):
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
        self.network: canopen.Network | None = None
        self.node: canopen.RemoteNode | None = None
        self._sdo_lock = threading.RLock()
        self._drive_heartbeat_ns: int | None = None
        self._drive_nmt: int | None = None
        self._statusword = 0
        self._velocity = 0.0
        self._still = 0  # consecutive samples below the standstill threshold
        self._syncs: deque = deque(maxlen=64)  # (index, CLOCK_MONOTONIC ns just before the SYNC was sent)
        self._sync_index = 0
        self._last_sample_sync = -1
        self._offsets: deque = deque(maxlen=200)  # with a drive-side sample time: host_rx_ns - drive_ns
        self._threads: list[threading.Thread] = []
        self._running = False
        self._heartbeat_on = False
        self._sync_on = False
        self._stream_ns = 0  # the newest position's arrival, or the start of SYNC
        self.lost: str | None = None
        self.lost_ns = 0
        self.dropped_samples = 0  # TPDOs that answer no SYNC we know of
        self.heartbeat_max_late_ns = 0  # the latest our heartbeat went out after its deadline
        self.cyclic_priority = ""  # the scheduling the SYNC/heartbeat thread got
        self._rx_priority = ""

    # ------------------------------------------------------------------ set-up
    def open(self) -> None:
        self.network = canopen.Network()
        try:
            if self.can_link:
                self.network.bus = self._link = LinkBus(
                    self.channel, on_event=self._on_link_event, interface=self.interface, bitrate=self.bitrate,
                    bus_kwargs=self.bus_kwargs, node_id=self.node_id, host_node_id=HOST_NODE_ID,
                    sync_period_ns=round(self.sync_period_s * 1e9), heartbeat_ms=self.heartbeat_ms,
                    drive_timeout_ms=self.drive_timeout_ms, stale_after_s=self.stale_after_s,
                    host_timeout_ms=self.host_timeout_ms)
                self.cyclic_priority = self._link.priority
            self.network.connect(interface=self.interface, channel=self.channel, bitrate=self.bitrate,
                                 **self.bus_kwargs)
        except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
            self.network = None
            raise TurntableError(f"{self.name}: cannot open the CAN adapter ({exc}); check the adapter, "
                                 f"its port and the interface name") from None
        self.network.notifier.add_listener(RxErrors(self._link_lost))
        self.node = canopen.RemoteNode(self.node_id, p.object_dictionary(self.node_id, self.sample_time_index))
        self.network.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
        self.node.sdo.MAX_RETRIES = 1  # retried by _sdo, after the late answer is flushed
        try:
            statusword = self._get(p.STATUSWORD)
            self._statusword = statusword
            if self.enable and p.state_of(statusword) in ("FAULT", "FAULT REACTION ACTIVE"):
                code = self._get(p.ERROR_CODE)
                if not self.reset_fault_at_open:  # read only, a fault is simply reported by status()
                    raise TurntableFault(f"{self.name}: the drive is in FAULT, {_fault_text(code)}; nothing was "
                                         f"changed. Find the cause, then clear it with --reset-fault "
                                         f"(reset_fault=True, or reset_fault() once open)")
            if self.enable:
                self._bring_up()
            else:
                self.log.info("turntable drive connected, read only", drive=self.name, state=p.state_of(statusword))
        except BaseException as exc:  # whatever failed (a signal too), SYNC and our heartbeat must not go on
            self.close()
            if isinstance(exc, (TurntableError, KeyboardInterrupt)):
                raise
            raise TurntableError(f"{self.name}: set-up failed ({type(exc).__name__}: {exc}); check power, "
                                 f"wiring, termination, the bit rate ({self.bitrate}) and the node id") from None

    def _bring_up(self) -> None:
        node = self.node
        node.nmt.add_heartbeat_callback(self._on_heartbeat)
        node.emcy.add_callback(self._on_emcy)
        node.tpdo[1].add_callback(self._on_position)
        node.tpdo[2].add_callback(self._on_status)
        self._running = True
        threads = ((self._keepalive, "cia402-keepalive"),) if self._link else \
            ((self._cyclic, "cia402-sync-heartbeat"), (self._watch, "cia402-watch"))
        for target, name in threads:
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        self._configure()
        if p.state_of(self._statusword) in ("FAULT", "FAULT REACTION ACTIVE"):
            self.reset_fault()  # asked for explicitly (reset_fault=True); logged with its code
        self._enable()
        self.log.info("turntable drive enabled", drive=self.name, state=p.state_of(self._get(p.STATUSWORD)),
                      supervision=f"host heartbeat {self.heartbeat_ms} ms, drive consumer {self.consumer_ms} ms")

    def _configure(self) -> None:
        """NMT, heartbeats with supervision confirmed, limits, option codes, PDOs, SYNC."""
        node = self.node
        with self._sdo_lock:
            self._sync_on = False
            self._tell("sync", False, -1)
            node.nmt.state = "PRE-OPERATIONAL"
            node.nmt.wait_for_heartbeat(timeout=max(2.0, 3 * self.drive_heartbeat_ms / 1000))
            self._set(p.PRODUCER_HEARTBEAT, self.drive_heartbeat_ms)
            self._drive_heartbeat_ns = time.monotonic_ns()
            self._heartbeat_on = True
            self._tell("beat", True)  # the link watches the drive's heartbeat from now
            self._supervise()
            self._set(p.SOFTWARE_LIMITS, round(self.min_deg * self.counts_per_deg), 1)
            self._set(p.SOFTWARE_LIMITS, round(self.max_deg * self.counts_per_deg), 2)
            for index, code in ((p.QUICK_STOP_OPTION, p.QUICK_STOP_RAMP_THEN_DISABLED),
                                (p.DISABLE_OPERATION_OPTION, p.DISABLE_AFTER_RAMP),
                                (p.HALT_OPTION, p.HALT_ON_PROFILE_RAMP)):
                try:
                    self._set(index, code)
                except TurntableError as exc:  # optional objects: say what is then assumed
                    self.log.warning("drive refused an option code; its default applies", drive=self.name,
                                     object=f"0x{index:04X}", error=str(exc))
            node.tpdo.read()
            node.rpdo.read()
            for n in (3, 4):
                node.tpdo[n].enabled = False
            position = (p.POSITION_ACTUAL,) + ((self.sample_time_index,) if self.sample_time_index else ())
            for n, variables in ((1, position), (2, (p.STATUSWORD, p.VELOCITY_ACTUAL))):
                tpdo = node.tpdo[n]
                tpdo.clear()
                for index in variables:
                    tpdo.add_variable(index)
                tpdo.trans_type = 1
                tpdo.enabled = True
            for rpdo in node.rpdo.map.values():
                rpdo.enabled = False
            node.pdo.save()
            node.nmt.state = "OPERATIONAL"
            self._stream_ns = time.monotonic_ns()
            self._sync_on = True
            self._tell("sync", True, node.tpdo[1].cob_id)
        if node.tpdo[2].wait_for_reception(1.0) is None:
            raise TurntableError(f"{self.name}: no TPDO after NMT start and SYNC; check the drive's PDO support")

    def _supervise(self) -> None:
        """Arm the drive's consumer of our heartbeat and read it back: no enable without it."""
        expected = (HOST_NODE_ID << 16) | self.consumer_ms
        self._set(p.CONSUMER_HEARTBEAT, expected, 1)
        if self._get(p.CONSUMER_HEARTBEAT, 1) != expected:
            raise TurntableError(f"{self.name}: the drive does not keep the heartbeat consumer 0x1016 we wrote; "
                                 f"refusing to enable a drive that would not stop if this host died")

    def _enable(self, timeout_s: float = 1.0) -> None:
        """Shutdown, switch on, enable operation: each step confirmed by the statusword (SDO)."""
        if not (self._heartbeat_on and self._get(p.CONSUMER_HEARTBEAT, 1) >> 16 == HOST_NODE_ID):
            raise TurntableError(f"{self.name}: the drive is not supervised by our heartbeat; not enabling")
        steps = {"SWITCH ON DISABLED": (0x06, "READY TO SWITCH ON"), "READY TO SWITCH ON": (0x07, "SWITCHED ON"),
                 # halted: the drive keeps its last target velocity, and enabling without the halt
                 # bit would resume it (a run's 5 deg/s, reopened after a stop, turned again)
                 "SWITCHED ON": (0x0F | p.CW_HALT, "OPERATION ENABLED"),
                 "QUICK STOP ACTIVE": (0x00, "SWITCH ON DISABLED"),
                 "NOT READY TO SWITCH ON": (0x00, "SWITCH ON DISABLED")}
        for _ in range(6):
            state = p.state_of(self._get(p.STATUSWORD))
            if state == "OPERATION ENABLED":
                self._fresh_stream()
                return
            if state not in steps:
                raise TurntableFault(f"{self.name}: cannot enable from {state}: {self.fault() or 'no fault code'}")
            controlword, wanted = steps[state]
            self._set(p.CONTROLWORD, controlword)
            deadline = time.monotonic() + timeout_s
            while p.state_of(self._get(p.STATUSWORD)) == state:
                if time.monotonic() > deadline:
                    raise TurntableError(f"{self.name}: the drive stayed in {state} after controlword "
                                         f"0x{controlword:02X} (wanted {wanted})")
                time.sleep(0.005)
        raise TurntableError(f"{self.name}: the drive did not reach Operation Enabled")

    def _fresh_stream(self) -> None:
        """Wait for the TPDOs of a SYNC sent after now: the stream then shows what SDO just did."""
        for _ in range(2):
            if self.node.tpdo[2].wait_for_reception(max(0.5, 5 * self.sync_period_s)) is None:
                self.check_link()
                raise TurntableError(f"{self.name}: no TPDO from the drive; check the CAN link")

    def close(self) -> None:
        network = self.network
        if network is None:
            return
        try:
            if self.node is not None and self.lost is None and self.enable and self._running:
                fault = self.fault()
                if fault:  # reported, never left behind silently
                    self.log.error("turntable drive left in FAULT at close; clear it with reset_fault()",
                                   drive=self.name, fault=fault)
                # disable operation (0x605C = 1: after the ramp), then disarm the consumer: a clean exit is not a dead host
                self._set(p.CONTROLWORD, 0x07)
                self._set(p.CONSUMER_HEARTBEAT, 0, 1)
        except TurntableError as exc:
            self.log.warning("turntable drive not disarmed on close; its heartbeat consumer will trip",
                             drive=self.name, error=str(exc))
        finally:
            self._running = False
            for thread in self._threads:
                if thread is not threading.current_thread():
                    thread.join(timeout=2)
            self._threads.clear()
            self.network = None
            try:
                network.disconnect()
            except (can.CanError, OSError) as exc:  # an unplugged adapter cannot be closed politely
                self.log.debug("CAN adapter not closed cleanly", drive=self.name, error=str(exc))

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
            raise TurntableError(f"{self.name}: the drive refused ({exc})") from None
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
        if self._get(p.MODES_OF_OPERATION) != mode:
            self._write_verified({p.MODES_OF_OPERATION: mode})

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
        """Controlword new set-point; confirmed by the drive starting (or being at the target)."""
        for attempt in range(2):
            self._set(p.CONTROLWORD, 0x0F)
            self._set(p.CONTROLWORD, 0x0F | p.CW_NEW_SET_POINT | p.CW_CHANGE_IMMEDIATELY)
            deadline = time.monotonic() + max(0.3, 5 * self.sync_period_s)
            while not self._statusword & p.SW_SET_POINT_ACK and time.monotonic() < deadline:
                time.sleep(self.sync_period_s / 2)  # the drive saw the edge (set-point acknowledge)
            self._set(p.CONTROLWORD, 0x0F)
            while time.monotonic() < deadline:
                if started():
                    return
                time.sleep(self.sync_period_s / 2)
            state = p.state_of(self._get(p.STATUSWORD))
            if state != "OPERATION ENABLED":
                raise TurntableError(f"{self.name}: the drive left Operation Enabled ({state}) instead of moving")
            self.log.warning("turntable did not start, triggering again", drive=self.name)
        raise TurntableError(f"{self.name}: the drive did not start the move; check the CAN link")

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
        """Decelerate to a stop (halt bit), confirmed by STANDSTILL_SAMPLES fresh samples below the
        standstill threshold (a servo jitters at standstill); the drive stays enabled."""
        if self.node is None or not self.enable:
            return
        if self.lost:
            self._set(p.CONTROLWORD, 0x0B)  # quick stop: a halt cannot be confirmed without the stream
            raise TurntableError(f"{self.name}: quick stop sent, not confirmed: link lost ({self.lost})")
        self._set(p.CONTROLWORD, 0x0F | p.CW_HALT)
        self.log.info("turntable stop sent", drive=self.name)
        self._still = 0
        deadline = time.monotonic() + confirm_s
        while self._still < STANDSTILL_SAMPLES:
            if time.monotonic() > deadline:
                self.log.critical("turntable did not stop", drive=self.name)
                raise TurntableError(f"{self.name}: still turning {confirm_s:g} s after halt; quick stop or "
                                     f"switch the drive off")
            self.latest()
            time.sleep(self.sync_period_s)
        self.log.info("turntable stopped", drive=self.name, angle_deg=round(self.latest().angle_deg, 4))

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
            self._write_verified({p.MODES_OF_OPERATION: p.MODE_HOMING, p.HOMING_METHOD: p.HOMING_ON_CURRENT_POSITION,
                                  p.HOME_OFFSET: round(angle_deg * self.counts_per_deg)})
            self._set(p.CONTROLWORD, 0x0F)
            self._set(p.CONTROLWORD, 0x0F | p.CW_NEW_SET_POINT)  # homing operation start
            deadline = time.monotonic() + 1.0
            while not self._get(p.STATUSWORD) & p.SW_HOMING_ATTAINED:
                if time.monotonic() > deadline:
                    raise TurntableError(f"{self.name}: homing (method 35) not attained within 1 s")
                time.sleep(self.sync_period_s)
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
            self._stream_ns = time.monotonic_ns()  # the stream is judged afresh from here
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
        return _fault_text(code)

    def status(self) -> TurntableStatus:
        if not self.enable:  # read only: everything by SDO
            self._statusword = self._get(p.STATUSWORD)
            self._velocity = self._get(p.VELOCITY_ACTUAL) / self.counts_per_deg
            now = time.monotonic_ns()
            self._publish(PositionSample(now, self._get(p.POSITION_ACTUAL) / self.counts_per_deg, self._velocity, now))
            sample = self.samples[-1]
        else:
            sample = self.latest()
        state = p.state_of(self._statusword)
        moving = abs(self._velocity) >= self.standstill_deg_s or (
            state == "OPERATION ENABLED" and not self._statusword & p.SW_TARGET_REACHED)
        return TurntableStatus(sample.angle_deg, self._velocity, moving, self.fault(), state)


def _fault_text(code: int) -> str:
    return f"0x{code:04X} {p.ERROR_TEXT.get(code, 'drive fault')}"


def _check_int(name: str, value, lo: int, hi: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi):
        raise TurntableError(f"{name}={value!r}: must be a whole number from {lo} to {hi}")
