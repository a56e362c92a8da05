"""Set-up and close of a CiA 402 drive, a mixin of Cia402Turntable (the state is the driver's).

Set-up, in order: the drive's state read by SDO (a latched FAULT is an error, cleared only when
asked); NMT pre-operational and the drive's heartbeat awaited; our heartbeat started, then the
drive's consumer of it armed and read back (it stops itself if the host goes silent); software
limits and the option codes the driver relies on; TPDO1 (position actual) and TPDO2 (statusword
+ velocity actual) on SYNC; NMT operational and SYNC started; Operation Enabled by the
controlword sequence, each step confirmed by SDO. Close disables operation and disarms the
consumer (a clean exit is not a dead host), and reports a fault left behind.
"""

from __future__ import annotations

import contextlib
import threading
import time

import can
import canopen

from rishw import cia402 as p
from rishw.drivers.slcan import open_bus
from rishw.drivers.turntable.base import TurntableError, TurntableFault
from rishw.drivers.turntable.cia402_supervision import HOST_NODE_ID, RxErrors
from rishw.realtime.can_link import LinkBus


class SdoRefused(TurntableError):
    """The drive answered an SDO with an abort (an object it does not have, a value it refuses)."""


class SetUp:
    """open() and close() of a Cia402Turntable."""

    def open(self) -> None:
        self._offsets.clear()  # a reopened drive's clock may have begun again
        self._drive_offset = None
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
            else:  # (the link process opens its own)
                self.network.bus = open_bus(self.interface, self.channel, self.bitrate, **self.bus_kwargs)
            self.network.connect()  # canopen's notifier, on the bus given
        except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
            bus, self.network = self.network.bus, None
            if bus is not None:  # opened, then the notifier failed: the adapter's port is not left open
                with contextlib.suppress(Exception):
                    bus.shutdown()
            raise TurntableError(f"{self.name}: cannot open the CAN adapter ({exc}); check the adapter, "
                                 f"its port and the interface name") from None
        self.network.notifier.add_listener(RxErrors(self._link_lost))
        self.node = canopen.RemoteNode(self.node_id, p.object_dictionary(self.node_id, self.sample_time_index))
        self.network.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
        self.node.sdo.MAX_RETRIES = 1  # retried by _sdo, after the late answer is flushed
        try:
            self.identity = self._identify()
            statusword = self._get(p.STATUSWORD)
            self._statusword = statusword
            if self.enable and p.state_of(statusword) in ("FAULT", "FAULT REACTION ACTIVE"):
                code = self._get(p.ERROR_CODE)
                if not self.reset_fault_at_open:  # read only, a fault is simply reported by status()
                    raise TurntableFault(f"{self.name}: the drive is in FAULT, {p.fault_text(code)}; nothing was "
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

    def _identify(self) -> dict:
        """What the drive says it is, by CiA 301's objects: device type and vendor-ID (mandatory),
        product code, revision, serial number (0x1018) and device name (0x1008), where it has them."""
        identity, missing = {}, []
        for key, index, sub in (("device_type", p.DEVICE_TYPE, 0), ("vendor_id", p.IDENTITY, 1),
                                ("product_code", p.IDENTITY, 2), ("revision", p.IDENTITY, 3),
                                ("serial", p.IDENTITY, 4), ("name", p.DEVICE_NAME, 0)):
            try:
                value = self._get(index, sub)
            except SdoRefused:  # an optional object it does not have
                continue
            except TurntableError:  # no answer (a gateway that drops it): informational, not a reason to fail
                missing.append(key)
                continue
            identity[key] = value if isinstance(value, str) else f"0x{value:08X}"
        if missing:
            self.log.warning("turntable drive identity incomplete: no answer", drive=self.name, objects=missing)
        return identity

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
            self._stream_ns = self._status_ns = time.monotonic_ns()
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
            if self.lost is not None and p.state_of(self._statusword) in ("FAULT", "FAULT REACTION ACTIVE"):
                self.log.error("turntable drive left in FAULT at close, as its last statusword says; clear it "
                               "with reset_fault()", drive=self.name, lost=self.lost)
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

