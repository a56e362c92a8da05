"""One measured run, end to end: prepare, kick off, complete, and stop on every exit path.

prepare: the plan against the chamber (soft limits, table shape, the controller's timed latch
queue), the clock fit long enough, the start table written and verified, the turntable at the
pre-roll angle. kickoff: the power meter acquiring, the turntable turning. complete: every
step switched at its instant (device timing: rishw.session.device_timing), the rotation past
the end, the turntable stopped, the final table verified. Whatever ends the run (done, a fault,
an abort, a signal, an exception), `finally` stops the turntable and, beside the stop, ends
the steps (the step processes, the pending timed latches cancelled), writes what was recorded
and the summary, and the event log says why it ended. A signal then does not cut it short; an
emergency stop then makes the stop a quick stop.
"""

from __future__ import annotations

import platform
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, replace
from importlib.metadata import version
from pathlib import Path

import numpy as np
import structlog

import firmware_protocol as fp
from rishw import interrupts, logs
from rishw.drivers.powermeter import PowerMeterError
from rishw.drivers.turntable.base import STOPPED, UNCONFIRMED, TurntableError, TurntableFault
from rishw.errors import ConfigError, RishwError
from rishw.interrupts import Interrupted
from rishw.session import analysis
from rishw.session.angle_fit import AngleFit
from rishw.session.device_timing import DeviceTimedSteps
from rishw.session.host_timing import HostTimedSteps, step_cpus
from rishw.session.instruments import Instruments
from rishw.session.spec import SessionSpec
from rishw.session.steps import StepRecord, SwitchLog, step_records
from rishw.session.finalize import TIMEOUT_S as FINALIZE_TIMEOUT_S, Finalizer
from rishw.store import RunWriter, read_stream

log = structlog.get_logger("rishw.session")

MOVE_TIMEOUT_S = 120.0
STALL_S = 1.0  # below half the run's speed this long after the start: the table stopped turning
OFF_SPEED_S = 0.5  # past from_deg, off the run's speed by more than the angle fit takes this long: a fault
RUNUP_S = 2.0  # ... or, if it never was at speed yet (a slow run-up), this long
OVERRUN_S = 0.5  # steps still to switch this long past to_deg + postroll_deg: the run went wrong
END_STEPS_S = 10.0  # the step processes killed, CANCEL_SCHEDULE through the RIS link's retries
BURST_S = 0.05  # a FETC? about this often: the live display, the run files as they come
MAX_BURST = 100  # readings per FETC? (50 ms at the default 0.5 ms aperture)


@dataclass
class RunResult:
    path: Path
    summary: dict


class Run:
    def __init__(self, spec: SessionSpec, cfg, inst: Instruments, runs_root: Path, chamber: dict | None = None,
                 progress=None, plan=None) -> None:
        self.spec, self.cfg, self.inst = spec, cfg, inst
        self.given_plan = plan  # a plan made elsewhere (a benchmark's), instead of the spec's
        self.turntable = inst.turntable
        self.runs_root = Path(runs_root)
        self.chamber = chamber or {}
        self.progress = progress or (lambda **_: None)
        self.steps: list[StepRecord] = []
        self._acq_stop = threading.Event()
        self._acq = None
        self._acq_error: Exception | None = None
        self._slow_since: float | None = None
        self._off_speed_since: float | None = None
        self._was_at_speed = False
        self._host_steps: HostTimedSteps | None = None
        self._device_steps: DeviceTimedSteps | None = None
        self._failure_at_signal: Exception | None = None
        self._finishing = False  # the ending has begun: a signal no longer raises
        self._ris_restarts = 0  # the RIS clock's restarts seen before the run was prepared

    # ------------------------------------------------------------------ the whole run
    def execute(self) -> RunResult:
        with ExitStack() as self._while_moving:  # what holds from the start table's check to the run's end (_prepare)
            return self._execute()

    def _execute(self) -> RunResult:
        self.plan = self._check()
        fit = self._fit = AngleFit(self.spec.speed_deg_s, velocity_noise_deg_s=self.turntable.velocity_noise_deg_s)
        listener = self._position_listener(fit)
        self._finalizer = Finalizer()  # importing its libraries while the run prepares
        self._while_moving.callback(self._finalizer.close)  # if the run ends before its files
        writer = self.writer = RunWriter(self.runs_root, self.spec.name)
        self._switches = SwitchLog(writer.append)
        ended, moved, sink = "done", False, None
        try:  # from the moment the run directory exists: a signal now still ends it with a summary
            sink = lambda event: writer.append("events", event)  # noqa: E731
            logs.ensure_sinks_fed()
            logs.add_sink(sink)
            self.progress(title=self.spec.name, phase="preparing", step=-1, angle_deg=None, level_dbm=None)
            self._write_metadata()
            log.info("run started", run=str(writer.path), plan=self.spec.plan, sync=self.spec.sync,
                     timing=self.spec.timing, steps=len(self.steps))
            moved = True  # the pre-roll move is a move: stopped on every path from here
            self._prepare()
            self.turntable.add_listener(listener)
            self._kickoff()
            self._complete(fit)
        except Interrupted as exc:
            ended, self._failure_at_signal = exc.ended, exc.failure
            raise
        except KeyboardInterrupt:
            ended = "aborted"
            raise
        except RishwError as exc:
            ended = f"fault: {exc}"
            raise
        except Exception as exc:  # an exception anywhere still ends the run cleanly
            ended = f"fault: {type(exc).__name__}: {exc}"
            raise
        finally:
            try:
                self.result = self._finish(ended, moved, listener, sink)
            except Interrupted as late:  # a first signal before the ending held them: it ends for the signal
                if self._finishing:
                    raise
                self._failure_at_signal = late.failure
                self.result = self._finish(late.ended, moved, listener, sink)
                raise
        return self.result

    def _check(self):
        spec, tt, info = self.spec, self.turntable, self.inst.ris.info
        spec.check_motion(tt.min_deg, tt.max_deg, tt.max_speed_deg_s)
        if tt.speed_presets and not any(abs(spec.speed_deg_s - p) < 1e-9 for p in tt.speed_presets):
            raise ConfigError(f"session speed_deg_s = {spec.speed_deg_s:g}: {tt.name} turns only at its speed presets "
                              f"({', '.join(f'{p:g}' for p in tt.speed_presets)} deg/s); give one of them; "
                              f"nothing moved")
        geometry = self.cfg.surface.geometry
        shape, bits = (self.given_plan.shape, self.given_plan.bits) if self.given_plan else (geometry.shape, geometry.bits)
        if shape != (info.rows, info.cols) or bits != info.bits:  # before the plan: its errors would mislead
            raise ConfigError(f"session plan {spec.plan!r} is for a {shape[0]} x {shape[1]}, {bits}-bit surface; "
                              f"the controller drives {info.rows} x {info.cols}, {info.bits} bit(s): give the "
                              f"chamber's [surface] in --config; nothing moved")
        plan = self.given_plan or spec.build_plan(self.cfg.surface)
        if spec.timing is None:  # the default: what the controller can do (device: its clock checked)
            self.spec = spec = replace(spec, timing="device" if self._can_book() else "host")
        if spec.timing == "device" and not self._can_book():
            raise ConfigError("session timing = \"device\": this RIS controller has no timed latch queue "
                              "(INFO capabilities); use timing = \"host\"; nothing moved")
        self._step_cpus = step_cpus(self.chamber.get("ris", {}))
        self._burst = max(1, min(MAX_BURST, round(BURST_S / spec.aperture_s)))  # FAST: a reading an aperture
        timeout_ms = self.inst.powermeter.timeout_ms
        if self._burst * spec.aperture_s > timeout_ms / 2000:  # each FETC? waits for its burst
            raise ConfigError(f"session aperture_s = {spec.aperture_s:g}: over half the power meter's timeout "
                              f"({timeout_ms} ms); raise [powermeter] timeout_ms or shorten the aperture; "
                              f"nothing moved")
        self.steps = step_records(plan, self.inst.ris.crc_of)
        return plan

    def _can_book(self) -> bool:
        """Whether the controller has the queue of timed latches (INFO capabilities)."""
        return bool(self.inst.ris.info.capabilities & fp.CAP_SCHEDULE)

    # ------------------------------------------------------------------ phases
    def _prepare(self) -> None:
        spec, inst = self.spec, self.inst
        # device timing books in the device's clock; host timing only reads latch instants in it
        history_s = spec.clock_history_s if spec.timing == "device" else min(spec.clock_history_s, 1.0)
        self._ris_restarts = inst.ris.clock_history.restarts  # one from here on ends the run
        if inst.keeper.history_s < history_s:
            log.info("waiting for the RIS clock fit", history_s=round(inst.keeper.history_s, 1), needed_s=history_s)
        inst.keeper.wait_ready(history_s, history_s + 30.0,
                               on_wait=lambda s: self.progress(phase=f"clock fit: {s:.0f} of {history_s:g} s"))
        with inst.keeper.port_lock:
            inst.ris.write_table(self.plan.start_table)
        if inst.ris.clock_history.restarts != self._ris_restarts:  # its fit, its table may be from before
            inst.ris.table = None
            raise inst.ris.restarted("its clock began again as the run was prepared; nothing moved")
        log.info("start table written and verified", crc=f"0x{inst.ris.crc_of(self.plan.start_table):04x}")
        # from here to the run's end a lost RIS port is a fault at once, never reopened as the table
        # turns (nor under the step processes, which hold the port's descriptor)
        self._while_moving.enter_context(inst.ris.failing_fast())
        if spec.timing == "host":  # its step process starts while the table moves to the pre-roll angle
            delay = float(self.chamber.get("ris", {}).get("processing_delay_s", 0.0))
            self._host_steps = HostTimedSteps(self, self._fit, delay, self._step_cpus)
            self._host_steps.start()
        self.progress(phase="to the pre-roll angle")
        self.turntable.move_to(spec.from_deg - spec.preroll_deg, self.turntable.max_speed_deg_s)
        self.turntable.wait_until_stopped(MOVE_TIMEOUT_S)
        pm = inst.powermeter
        pm.configure(self.cfg.surface.geometry.freq_hz, "FAST", aperture_s=spec.aperture_s)

    def _kickoff(self) -> None:
        self._acq = threading.Thread(target=self._acquire, name="run-acquire", daemon=True)
        self._acq.start()
        time.sleep(0.05)  # the meter armed before the table turns: the run's first level is at rest
        self.turntable.run(self.spec.speed_deg_s)
        log.info("rotation started", speed_deg_s=self.spec.speed_deg_s)
        self.progress(phase="measuring")

    def _complete(self, fit: AngleFit) -> None:
        spec = self.spec
        span_s = (spec.preroll_deg + spec.to_deg - spec.from_deg) / spec.speed_deg_s
        if spec.timing == "device":
            self._device_steps = DeviceTimedSteps(self, fit)
            self._device_steps.execute(time.monotonic() + span_s + 5.0)
        else:
            self._host_steps.execute(time.monotonic() + span_s + 5.0)
        end = spec.to_deg + spec.postroll_deg
        self.turntable.wait_for(lambda s: s.angle_deg >= end, spec.postroll_deg / spec.speed_deg_s + 5.0)
        self._switches.write_ready()  # the last steps: on disk before the stop, not only at the end
        self.turntable.stop()
        self.turntable.wait_until_stopped(MOVE_TIMEOUT_S)
        log.info("rotation stopped", angle_deg=round(self.turntable.latest().angle_deg, 4))
        self._stop_acquisition()
        if self._acq_error is not None:
            raise self._acq_error
        with self.inst.keeper.port_lock:
            crc = self.inst.ris.table_crc()
        wanted = self.inst.ris.crc_of(self.plan.final_table())
        if crc != wanted:
            raise RishwError(f"the surface does not hold the plan's final table (CRC 0x{crc:04x}, wanted "
                             f"0x{wanted:04x}); check the RIS controller")
        log.info("final table verified", crc=f"0x{crc:04x}")

    def check(self) -> None:
        """Called by the step loops while steps remain: a dead link, a drive fault, a RIS controller
        that restarted (its clock began again), a failed acquisition, a table that stopped turning,
        turns at another speed than the run's or went past the run's end ends the run at once, not
        when the steps time out. (And the steps latched a moment ago go to disk.)"""
        self._switches.write_ready()
        if self.inst.ris.clock_history.restarts != self._ris_restarts:
            self.inst.ris.table = None
            raise self.inst.ris.restarted("its clock began again from 0")
        sample, name = self.turntable.latest(), self.turntable.name
        fault = self.turntable.fault()
        if fault:
            raise TurntableFault(f"{name}: drive fault during the run: {fault}")
        if self._acq_error is not None:
            raise self._acq_error
        self._check_motion(sample, name)

    def _check_motion(self, sample, name: str) -> None:
        """Stopped turning (below half the speed for STALL_S), off the speed the angle fit takes
        past from_deg (OFF_SPEED_S; RUNUP_S if it never was at speed), or past the run's end."""
        spec, now, v = self.spec, time.monotonic(), sample.velocity_deg_s
        self._slow_since = (self._slow_since or now) if v is not None and v < 0.5 * spec.speed_deg_s else None
        if self._slow_since is not None and now - self._slow_since > STALL_S:
            raise TurntableError(f"{name}: the table stopped turning at {sample.angle_deg:.3f} deg during the run "
                                 f"(soft limits {self.turntable.min_deg:g} .. {self.turntable.max_deg:g} deg)")
        band = self._fit.band_deg_s
        at_speed = v is not None and abs(v - spec.speed_deg_s) <= band
        self._was_at_speed = self._was_at_speed or at_speed
        off = v is not None and not at_speed and self._slow_since is None  # a stall is said above
        self._off_speed_since = (self._off_speed_since or now) if off and sample.angle_deg >= spec.from_deg else None
        if (self._off_speed_since is not None
                and now - self._off_speed_since > (OFF_SPEED_S if self._was_at_speed else RUNUP_S)):
            raise TurntableError(f"{name}: the table turns at {v:.4g} deg/s, not at the run's {spec.speed_deg_s:g} "
                                 f"deg/s (more than {band:.3g} deg/s off: no step can be timed by its angle); "
                                 f"check the drive's speed")
        # time-synchronised steps follow the clock: a table faster within the band is ahead of them
        ahead = band / spec.speed_deg_s * (spec.to_deg - spec.from_deg + spec.preroll_deg) if spec.sync == "time" else 0
        if sample.angle_deg > spec.to_deg + spec.postroll_deg + OVERRUN_S * spec.speed_deg_s + ahead:
            raise RishwError(f"the table passed the run's end ({spec.to_deg + spec.postroll_deg:g} deg) at "
                             f"{sample.angle_deg:.3f} deg with steps still to switch; check the RIS link")

    # ------------------------------------------------------------------ streams
    def _position_listener(self, fit: AngleFit):
        def on_position(sample) -> None:
            fit.add(sample)
            record = {"t_ns": sample.t_ns, "angle_deg": sample.angle_deg, "velocity_deg_s": sample.velocity_deg_s}
            self.writer.append("position", record)
            self._switches.on_position(record)
            self.progress(angle_deg=sample.angle_deg)
        return on_position

    def on_latched(self, step: StepRecord) -> None:
        self._switches.on_latched(step)  # on disk once its angle at the switch can be fitted
        self.progress(step=step.index)

    def _acquire(self) -> None:
        spec = self.spec
        longest = (spec.preroll_deg + spec.to_deg - spec.from_deg + spec.postroll_deg) / spec.speed_deg_s + 10.0

        def on_burst(values, armed_ns: int, answered_ns: int, period_s: float) -> None:
            # every burst on disk as it comes: a killed run's samples are rebuilt from these
            self.writer.append("readings", {"armed_ns": armed_ns, "answered_ns": answered_ns, "period_s": period_s,
                                            "burst": self._burst, "dbm": values})
            if len(values):
                self.progress(level_dbm=float(values[-1]))
        try:
            self._acq_result = self.inst.powermeter.acquire(longest, self._burst, on_burst, self._acq_stop)
        except Exception as exc:  # noqa: BLE001 - reported by the run's thread
            self._acq_error = exc if isinstance(exc, RishwError) else PowerMeterError(f"acquisition failed: {exc}")
            log.error("acquisition failed", error=str(exc))

    def _stop_acquisition(self) -> None:
        if self._acq is None:
            return
        self._acq_stop.set()
        self._acq.join(timeout=5.0)
        if self._acq.is_alive():
            self._acq_error = self._acq_error or PowerMeterError("the power meter did not end its acquisition "
                                                                 "within 5 s; check it")

    # ------------------------------------------------------------------ the end, on every path
    def _finish(self, ended: str, moved: bool, listener, sink) -> RunResult:
        with interrupts.stopping():  # a signal now must not cut short the stop it asks for
            self._finishing = True
            # the steps end beside the stop, not after it (a stop takes up to 3 s to confirm)
            ender = threading.Thread(target=self._end_steps, name="end of the steps", daemon=True)
            ender.start()
            if moved:
                quick = ended == "emergency stop"
                stopped = self._emergency_stop() if quick else self.turntable.stop_safely()
                if not quick and interrupts.estop_asked():  # it came while the run was already ending
                    quick, stopped = True, self._emergency_stop()
                (log.info if stopped else log.error)(STOPPED if stopped else UNCONFIRMED, why=ended,
                                                     quick_stop=quick)
            if self._failure_at_signal is not None:  # the run ends for the signal; this failed too
                failure = self._failure_at_signal
                log.error("failed as the signal came", why=ended, error=f"{type(failure).__name__}: {failure}")
            self.turntable.remove_listener(listener)
            ender.join(END_STEPS_S)
            if ender.is_alive():
                log.error(f"the steps not ended within {END_STEPS_S:g} s (step processes, pending timed latches); "
                          "check the RIS controller")
            return self._record(ended, sink)

    def _end_steps(self) -> None:
        """The step processes ended, the timed latches still booked cancelled, and what was booked
        and not reported settled by STATUS (a LATCHED report lost just before the end)."""
        try:
            if self._host_steps is not None:
                with self.inst.keeper.port_lock:  # it reads the last ACKs
                    self._host_steps.close()
            if self._can_book():  # a controller without the queue has nothing pending
                with self.inst.keeper.port_lock:
                    self.inst.ris.cancel_schedule()
                    if self._device_steps is not None:  # a latch just before the end is still recorded
                        self._device_steps.collect_locked()
        except Exception as exc:  # noqa: BLE001 - said in the run's log, whatever it is
            log.error("pending timed latches not cancelled", error=str(exc))
            return
        if self._device_steps is not None:  # a report lost just before the end: STATUS says if it ran
            try:
                self._device_steps.settle_unreported(ending=True)
            except Exception as exc:  # noqa: BLE001
                log.error("steps booked and not reported not settled by STATUS", error=str(exc))

    def _record(self, ended: str, sink) -> RunResult:
        had_error = self._acq_error
        self._stop_acquisition()
        if self._acq_error is not None and self._acq_error is not had_error:
            log.error("acquisition not ended", error=str(self._acq_error))
        try:
            summary = self._write_results(ended)
        finally:
            log.info("run ended", ended=ended, run=str(self.writer.path))
            if sink is not None:
                logs.remove_sink(sink)
            self.writer.close()
        title = f"{self.spec.name}: {self.spec.plan}, {self.spec.sync}-synchronised, {self.spec.timing} timing ({ended})"
        with interrupts.stopping(f"writing level.png and run.h5 (at most {FINALIZE_TIMEOUT_S:g} s; the run's "
                                 f"files are complete)"):
            failed = self._finalizer.finish(self.writer.path, self.cfg.link.offset_db(self.cfg.surface), title)
        if failed:  # the JSON files hold everything already
            log.error("level.png and run.h5 not written", error=failed)
        return RunResult(self.writer.path, summary)

    def _emergency_stop(self) -> bool:
        """A quick stop (the drive's own fastest ramp; it then stays disabled), confirmed by the
        stream; if that fails, the ordinary stop, which tries a quick stop too."""
        try:
            self.turntable.quick_stop()
            log.warning("turntable quick stop sent: emergency stop")
            self.turntable.wait_until_stopped(5.0)
            return True
        except Exception as exc:  # noqa: BLE001 - a failed quick stop must not end the stopping
            log.error("quick stop not confirmed, stopping again", error=str(exc))
            return self.turntable.stop_safely()

    def _write_results(self, ended: str) -> dict:
        writer, surface = self.writer, self.cfg.surface
        position = read_stream_now(writer, "position")
        self._switches.write_rest(self.steps, position)  # not latched: still recorded, with what was planned
        acq = getattr(self, "_acq_result", None)
        t_ns = acq.t_ns if acq is not None else np.zeros(0, dtype=np.int64)
        dbm = acq.dbm if acq is not None else np.zeros(0)
        steps = [s.to_json() for s in self.steps]
        angle = analysis.angles_at(t_ns, position)
        active = analysis.active_steps(t_ns, steps)
        offset_db = self.cfg.link.offset_db(surface)
        level_db = dbm - offset_db
        sim = analysis.simulated_db(surface, self.plan.tables(), [s.plan_index for s in self.steps], active, angle)
        writer.append_many("samples", ({"t_ns": int(t_ns[i]), "dbm": float(dbm[i]), "angle_deg": _num(angle[i]),
                                        "step": int(active[i]), "sim_dbm": _num(sim[i] + offset_db)}
                                       for i in range(len(t_ns))))
        samples = {"t_ns": t_ns, "dbm": dbm, "level_db": level_db, "sim_db": sim, "angle_deg": angle}
        summary = analysis.summarize(self.spec, steps, samples, acq.lost if acq is not None else 0, ended,
                                     {"sample_rate_hz": acq.rate_per_s if acq is not None else None})
        summary["dead_time_ms"] = _dead_time_ms(t_ns, acq.period_s) if acq is not None else None
        summary["step_processes"] = self._host_steps.obtained if self._host_steps is not None else None
        summary["steps_detail"] = steps
        writer.write_json("summary.json", summary)
        return summary

    def _write_metadata(self) -> None:
        w = self.writer
        w.write_text("session.toml", self.spec.to_toml())
        w.write_json("chamber.json", self.chamber)
        try:
            import os
            policy = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_OTHER: "SCHED_OTHER"}.get(os.sched_getscheduler(0), "other")
            nice = os.getpriority(os.PRIO_PROCESS, 0)
        except (AttributeError, OSError):
            policy, nice = "unknown", None
        w.write_json("metadata.json", {
            "versions": {p: _version(p) for p in ("rishw", "numpy", "pyserial", "python-can", "canopen", "pyvisa",
                                                  "pyvisa-py", "h5py", "structlog")},
            "python": platform.python_version(), "host": platform.node(), "kernel": platform.release(),
            "scheduling": {"policy": policy, "nice": nice}, "instruments": self.inst.identities,
            "started": {"utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "monotonic_ns": time.monotonic_ns()},
            "plan": {"name": self.plan.name, "steps": len(self.steps), "flips": [s.flips for s in self.steps]},
        })


def read_stream_now(writer: RunWriter, stream: str) -> list[dict]:
    writer.flush()
    return read_stream(writer.path, stream)


def _dead_time_ms(t_ns: np.ndarray, period_s: float) -> float:
    """Time the meter did not measure: the gaps between readings beyond one period (re-arming)."""
    if len(t_ns) < 2:
        return 0.0
    return float(np.sum(np.maximum(np.diff(t_ns) - period_s * 1e9, 0)) / 1e6)


def _num(x) -> float | None:
    return float(x) if np.isfinite(x) else None


def _version(package: str) -> str | None:
    try:
        return version(package)
    except Exception:  # noqa: BLE001
        return None
