"""The emulated chamber: one World and a front-end per instrument, with its backdoor.

Built from the same configuration as the real rig; `endpoints()` names where each emulated
instrument listens, in the shape `rishw emulate` prints.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass

import firmware_protocol as fp
from rishw.config import Config, build
from rishw.emulators.backdoor import BackdoorServer
from rishw.emulators.clock import DeviceClock
from rishw.emulators.ports import PtyPort, TcpPort
from rishw.emulators.cia402_drive import Cia402Drive
from rishw.emulators.motion import MotionLimits
from rishw.emulators.positioner import PositionerFrontend
from rishw.emulators.powermeter import PowerMeter
from rishw.emulators.powermeter_server import PowerMeterServer
from rishw.emulators.slcan_adapter import SlcanAdapter
from rishw.emulators.ris_device import ALL_CAPABILITIES, RisDevice
from rishw.emulators.ris_frontend import RisFrontend
from rishw.emulators.world import World
from rishw.errors import ConfigError


MOTION_STEP_S = 0.002
CAN_BITRATE = 500_000
DRIVE_NODE_ID = 1  # the command line's default node id


@dataclass(frozen=True)
class RisEmulatorSettings:
    baud: int = 115200
    processing_delay_s: float = 100e-6
    clock_offset_us: float = 0.0
    clock_drift_ppm: float = 0.0
    queue_depth: int = 32
    timed_latch_queue: bool = True  # false: a smaller controller's, without SCHEDULE (PROTOCOL.md 3)
    seed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.baud, int) and 300 <= self.baud <= 12_000_000):
            raise ConfigError(f"baud={self.baud!r}: must be a whole number of baud from 300 to 12000000")
        if not (isinstance(self.processing_delay_s, (int, float)) and 0 <= self.processing_delay_s <= 1):
            raise ConfigError(f"processing_delay_s={self.processing_delay_s!r}: must be from 0 to 1 s")
        if not (isinstance(self.clock_drift_ppm, (int, float)) and abs(self.clock_drift_ppm) <= 1000):
            raise ConfigError(f"clock_drift_ppm={self.clock_drift_ppm!r}: must be from -1000 to 1000")
        if not (isinstance(self.clock_offset_us, (int, float)) and 0 <= self.clock_offset_us < 2**62):
            raise ConfigError(f"clock_offset_us={self.clock_offset_us!r}: must be >= 0")
        if not (isinstance(self.queue_depth, int) and 1 <= self.queue_depth <= 255):
            raise ConfigError(f"queue_depth={self.queue_depth!r}: must be from 1 to 255")
        if not isinstance(self.timed_latch_queue, bool):
            raise ConfigError(f"timed_latch_queue={self.timed_latch_queue!r}: must be true or false")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed={self.seed!r}: must be a whole number >= 0")


class Chamber:
    def __init__(self, cfg: Config, ris: RisEmulatorSettings | None = None, runtime_dir: str | None = None) -> None:
        self.cfg = cfg
        self.settings = ris or RisEmulatorSettings()
        values = cfg.section("turntable_emulator")
        limits = build(MotionLimits, values, {k: cfg.sources[("turntable_emulator", k)] for k in values})
        drive = cfg.section("drive_emulator")  # checked before any bus or port exists
        for key, value in drive.items():
            if key == "sample_time_object" and not isinstance(value, bool) or \
                    key != "sample_time_object" and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise ConfigError(f"{cfg.sources[('drive_emulator', key)]}: {value!r} has the wrong type")
        self.world = World(cfg.surface, cfg.link, cfg.transient, limits)
        self._own_dir = runtime_dir is None
        self.runtime_dir = runtime_dir or tempfile.mkdtemp(prefix="rishw-emu-")
        s = self.settings
        self.clock = DeviceClock(s.clock_offset_us, s.clock_drift_ppm)
        caps = ALL_CAPABILITIES if s.timed_latch_queue else ALL_CAPABILITIES & ~fp.CAP_SCHEDULE
        self.ris_device = RisDevice(self.world, self.clock, s.queue_depth, capabilities=caps)
        self.ris_pty = PtyPort(os.path.join(self.runtime_dir, "ris"))
        self.ris_tcp = TcpPort()
        self.ris = RisFrontend(self.ris_device, [self.ris_pty, self.ris_tcp], s.baud, s.processing_delay_s, s.seed)
        self.positioner = PositionerFrontend(self.world.axis, PtyPort(os.path.join(self.runtime_dir, "positioner")))
        # the same controller's set-up behind a serial-to-Ethernet bridge (its faults: the pty's)
        self.positioner_tcp = PositionerFrontend(self.world.axis, TcpPort())
        channel = f"rishw-emu-{os.getpid()}-{id(self)}"
        self.can_adapters = [SlcanAdapter(PtyPort(os.path.join(self.runtime_dir, "can")), channel, CAN_BITRATE),
                             SlcanAdapter(TcpPort(), channel, CAN_BITRATE)]
        self.drive = Cia402Drive(self.world.axis, channel, DRIVE_NODE_ID, **drive)
        self.powermeter = PowerMeterServer(PowerMeter(self.world, seed=self.settings.seed))
        self.backdoor = BackdoorServer(self._handlers())
        self._timers: list[threading.Timer] = []
        self._running = threading.Event()
        self._motion = threading.Thread(target=self._move, name="motion", daemon=True)

    def _move(self) -> None:
        """The axis moves whether anyone asks or not: 1 kHz physics."""
        while self._running.is_set():
            self.world.step_axis()
            time.sleep(MOTION_STEP_S)

    def start(self) -> "Chamber":
        self.world.link.offset_db(self.world.surface)  # the reference pattern, computed before any reading
        self.powermeter.meter.readings_dbm(time.monotonic_ns() - 10_000_000, 4, 1e-3)  # and the first reading's
        # set-up, in the past: the World never places a switch before what was measured
        self._running.set()
        self._motion.start()
        self.ris.start()
        self.positioner.start()
        self.positioner_tcp.start()
        for adapter in self.can_adapters:
            adapter.start()
        self.powermeter.start()
        self.backdoor.start()
        return self

    def stop(self) -> None:
        for timer in self._timers:
            timer.cancel()
        self.backdoor.stop()
        self.positioner.stop()
        self.positioner_tcp.stop()
        self.powermeter.stop()
        for adapter in self.can_adapters:
            adapter.stop()
        self.drive.stop()
        self.ris.stop()
        self._running.clear()
        self._motion.join(timeout=2)
        if self._own_dir:
            shutil.rmtree(self.runtime_dir, ignore_errors=True)

    def endpoints(self) -> dict:
        return {"ris": self.ris_pty.address, "ris_tcp": self.ris_tcp.address, "ris_baud": self.settings.baud,
                "ris_processing_delay_s": self.settings.processing_delay_s,
                "turntable_can": {"interface": "slcan", "channel": self.can_adapters[0].port.address,
                                  "channel_tcp": self.can_adapters[1].port.address, "bitrate": CAN_BITRATE,
                                  "node_id": DRIVE_NODE_ID, "counts_per_deg": self.world.axis.limits.counts_per_deg},
                "turntable_serial": self.positioner.port.address,
                "turntable_serial_tcp": self.positioner_tcp.port.address, "powermeter": self.powermeter.resource,
                "backdoor": self.backdoor.address,
                "pid": os.getpid()}

    # ------------------------------------------------------------------ backdoor
    def _handlers(self) -> dict:
        dev, ris = self.ris_device, self.ris

        def state() -> dict:
            def read():
                return {"table": dev.active.tolist(), "staged": dev.staged.tolist(), "dirty": sorted(dev.dirty),
                        "queue_len": len(dev.queue) + (dev.armed is not None), "counters": dict(dev.counters),
                        "reset_cause": dev.reset_cause, "device_us": dev.clock.device_us()}
            out = ris.call(read)
            out["true_table"] = self.world.table().tolist()
            return out

        def latches(since: int = 0) -> dict:
            with self.world.lock:
                latches, count = self.world.latches_since(since)
                return {"latches": latches, "count": count}

        def clock() -> dict:
            return ris.call(lambda: {"offset_us": self.clock.offset_us, "drift_ppm": self.clock.drift_ppm,
                                     "epoch_ns": self.clock.epoch_ns, "host_ns": time.monotonic_ns()})

        def corrupt(n: int = 1) -> dict:
            ris.call(setattr, ris, "corrupt_bytes", int(n))
            return {}

        def busy(n: int = 1) -> dict:
            ris.call(setattr, dev, "busy", int(n))
            return {}

        def garble_latched(at: list) -> dict:
            """The LATCHED reports at these places from now on (0: the next) reach the host with a CRC
            error (LATCHED is never repeated); [] for none."""
            def arm():
                ris.garble_latched, ris.latched_sent = {int(i) for i in at}, 0
            ris.call(arm)
            return {}

        def queue_full(n: int = 1) -> dict:
            """The next n SCHEDULEs refused QUEUE_FULL, as by a device whose latches ran late."""
            ris.call(setattr, dev, "queue_full", int(n))
            return {}

        def drop_replies(n: int = 1) -> dict:
            ris.call(setattr, ris, "drop_replies", int(n))
            return {}

        def delay(seconds: float, count: int = 1) -> dict:
            def set_delay():
                ris.extra_delay_ns, ris.extra_delay_count = int(float(seconds) * 1e9), int(count)
            ris.call(set_delay)
            return {}

        def unplug(for_s: float | None = None) -> dict:
            ris.call(ris.unplug)
            if for_s is not None:
                timer = threading.Timer(float(for_s), lambda: ris.call(ris.plug))
                timer.daemon = True
                self._timers.append(timer)
                timer.start()
            return {}

        def plug() -> dict:
            ris.call(ris.plug)
            return {}

        def reset() -> dict:
            ris.call(ris.brown_out)
            return {}

        def turntable() -> dict:
            axis = self.world.axis
            with axis.lock:
                return {"position_deg": axis.position, "reading_deg": axis.encoder_deg(), "velocity_deg_s": axis.velocity,
                        "moving": axis.moving(), "mode": axis.mode, "fault": axis.fault, "last_stop": axis.last_stop,
                        "terminal_az_deg": self.world.terminal_az_deg, "host_ns": time.monotonic_ns()}

        def angles(times_ns: list) -> dict:
            """The true turntable angle at each host instant of the recent past (its 1 kHz history)."""
            return {"angles_deg": self.world.angles_at(times_ns)}

        def can_faults(drop_to_bus: int = 0, drop_to_host: int = 0, corrupt_from_host: int = 0,
                       silence_s: float = 0.0) -> dict:
            for adapter in self.can_adapters:
                adapter.drop_to_bus += int(drop_to_bus)
                adapter.drop_to_host += int(drop_to_host)
                adapter.corrupt_from_host += int(corrupt_from_host)
                if silence_s:
                    adapter.silent_until_ns = time.monotonic_ns() + int(float(silence_s) * 1e9)
            return {}

        def can_unplug() -> dict:
            """Both adapters pulled out: their ports close under the host."""
            for adapter in self.can_adapters:
                adapter.port.unplug()
                adapter.wake()
            return {}

        def can_plug() -> dict:
            """Both adapters plugged back in, at the same addresses."""
            for adapter in self.can_adapters:
                adapter.port.plug()
                adapter.wake()
            return {}

        def positioner_fault(unplug: bool = False, reply_delay_s: float = 0.0, count: int = 1) -> dict:
            """The positioner's cable pulled (unplug), or its next `count` replies late by reply_delay_s."""
            pos = self.positioner
            if unplug:
                pos.port.unplug()
                pos.wake()
            if reply_delay_s:
                pos.reply_delay_ns, pos.reply_delay_count = int(float(reply_delay_s) * 1e9), int(count)
            return {}

        def drive() -> dict:
            d = self.drive
            return {"state": d.state, "mode": d.mode, "error_code": d.error_code, "nmt": d.node.nmt.state,
                    "consumer": d._consumer, "syncs": d.sync_count, "heartbeat_max_gap_ms": d.heartbeat_max_gap_ns / 1e6}

        def drive_cycle(seconds: float = 0.0) -> dict:
            """The drive takes its controlword once every `seconds` (0: each write as it comes)."""
            self.drive.set_controlword_cycle(float(seconds))
            return {"ok": True}

        def drive_objects() -> dict:
            """Every object the drive holds, its 402 state, NMT state and SYNCs: what a read-only
            command must leave as it found it."""
            d = self.drive
            with d.lock:
                store = {f"0x{i:04X}.{sub}": bytes(v).hex() for i, subs in d.node.data_store.items()
                         for sub, v in subs.items()}
                return {"objects": store, "state": d.state, "nmt": d.node.nmt.state, "consumer": d._consumer,
                        "mode": d.mode, "syncs": d.sync_count}

        def drive_samples(since: int = 0) -> dict:
            """The true instant of every SYNC sampling: [SYNC count, host ns, position counts]."""
            return {"samples": [list(x) for x in list(self.drive.sampled) if x[0] > since]}

        def powermeter() -> dict:
            meter = self.powermeter.meter
            return {"settings": dict(meter.settings.__dict__), "errors": [list(e) for e in meter.status.errors],
                    "level_dbm": self.world.level_db() + self.world.link.offset_db(self.world.surface),
                    "commands": list(meter.commands)[-50:], "triggers": list(meter.triggers)}

        def powermeter_disconnect() -> dict:
            self.powermeter.disconnect()
            return {}

        def powermeter_trigger() -> dict:
            self.powermeter.meter.external_trigger()
            return {}

        def turntable_drag(speed_factor: float = 1.0, from_deg: float = -math.inf, to_deg: float = math.inf) -> dict:
            """The table turns at speed_factor of its profile between two true angles (1: no drag)."""
            if not 0 < float(speed_factor) <= 1:
                raise ValueError("speed_factor: a drag slows the table, 0 < speed_factor <= 1")
            axis = self.world.axis
            with axis.lock:
                axis.drag = None if float(speed_factor) == 1 else (float(speed_factor), float(from_deg), float(to_deg))
            return {}

        def turntable_fault(reason: str = "injected drive fault", jam: bool = False) -> dict:
            if jam:
                self.world.axis.jammed = True  # the following error will trip the fault
            else:
                self.world.axis.set_fault(reason)
            return {}

        return {"state": state, "latches": latches, "clock": clock, "corrupt": corrupt, "drop_replies": drop_replies,
                "drop_acks": drop_replies, "busy": busy, "queue_full": queue_full, "garble_latched": garble_latched,
                "delay": delay, "unplug": unplug, "plug": plug, "reset": reset,
                "turntable": turntable, "turntable_fault": turntable_fault, "turntable_drag": turntable_drag,
                "can_faults": can_faults, "drive": drive, "drive_cycle": drive_cycle,
                "can_unplug": can_unplug, "can_plug": can_plug, "positioner_fault": positioner_fault, "drive_objects": drive_objects,
                "drive_samples": drive_samples, "angles": angles,
                "powermeter": powermeter, "powermeter_disconnect": powermeter_disconnect,
                "powermeter_trigger": powermeter_trigger,
                "ping": lambda: {}}
