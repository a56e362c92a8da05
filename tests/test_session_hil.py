"""The measured run against the emulated chamber, judged by the emulator's truth (its backdoor):
the true latch instants and the true turntable angle at them."""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import signal
import threading
import time

import firmware_protocol as fp
import numpy as np
import pytest

from emulator_process import emulator
from rishw import config, logs
from rishw.emulators.backdoor import BackdoorClient
from rishw.errors import ConfigError
from rishw.interrupts import ESTOP, SIGNALS, Interrupted, signals_raise
from rishw.session import SessionSpec, connect, emulated_sections, run, sections_from_endpoints
from rishw.session.analysis import samples_from_readings
from rishw.session.device_timing import HORIZON_S, WINDOW
from rishw.store import read_run
from toggling_plan import toggling_plan

LATCH_P99_US = 50.0  # issue 11's targets for device timing, against the emulator's true latch and angle
ANGLE_P99_DEG = 0.01
ANGLE_MEDIAN_DEG = 0.02  # 2 ms at the run's 10 deg/s: host timing, and time-synchronised steps (a speed off)
HISTORY_S = 20.0  # the default: waited for once, the clock keeper runs on for the module's runs


@pytest.fixture(scope="module")
def chamber():
    with emulator("--drift-ppm", "40") as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        with connect(sections_from_endpoints(ep)) as inst:
            yield inst, backdoor


def _run(chamber, tmp_path, **spec):
    inst, backdoor = chamber
    before = backdoor.call("latches")["count"]
    # a longer run-up than the default: the angle fit is a second old at the first step
    result = run(SessionSpec(**{"name": "t", "clock_history_s": HISTORY_S, "preroll_deg": 10.0, **spec}),
                 config.load(None), inst, tmp_path)
    latches = [e for e in backdoor.call("latches", since=before)["latches"] if e["source"] == "schedule"]
    return result, latches


def test_row_by_row_device_timed_against_the_truth(chamber, tmp_path):
    inst, backdoor = chamber
    result, latches = _run(chamber, tmp_path, plan="row-by-row")
    s = result.summary
    assert s["ended"] == "done" and s["steps_latched"] == s["steps"] == 16
    assert s["timing"] == "device" and s["lateness_us"] is None, "no host write to be late"
    steps = s["steps_detail"]
    assert len(latches) == 16, "each step latched once on the device"
    true_ns = np.array([e["host_ns"] for e in latches])
    # latch error: the true latch against the instant the session booked
    booked_ns = np.array([st["scheduled_ns"] for st in steps])
    latch_error_us = np.abs(true_ns - booked_ns) / 1e3
    # the clock fit's error, against the target (p99 50 us; of 16 steps, about the worst): 1-10 us
    # max in 14 runs of this test, 8 of them beside two CPU hogs (2026-12-25, docs/session.md)
    assert np.percentile(latch_error_us, 99) <= LATCH_P99_US, latch_error_us
    # and the session's own record of each latch (LATCHED, through the clock fit) against the true one
    reported_us = np.abs(np.array([st["latched_ns"] for st in steps]) - true_ns) / 1e3
    assert np.percentile(reported_us, 99) <= LATCH_P99_US, reported_us
    # angle error: the true turntable angle at the true latch against theta_k
    true_angle = np.array(backdoor.call("angles", times_ns=true_ns.tolist())["angles_deg"])
    angle_error = np.abs(true_angle - np.array([st["angle_deg"] for st in steps]))
    # against the target (p99 10 mdeg, 1 ms at 10 deg/s): 1.1-1.8 mdeg max in the same 14 runs
    assert np.percentile(angle_error, 99) <= ANGLE_P99_DEG, angle_error
    # the surface holds the final table, the table stands still, the run is complete on disk
    state = backdoor.call("state")
    assert state["queue_len"] == 0
    assert not backdoor.call("turntable")["moving"]
    assert s["collapse_events"] == 0 and s["lost_samples"] == 0
    assert s["median_abs_error_db"] <= 1.0
    on_disk = read_run(result.path)
    assert on_disk["finished"] and len(on_disk["streams"]["samples"]) == s["samples"]
    # the bursts written as they came rebuild the samples exactly (what a killed run is left with)
    streams = on_disk["streams"]
    assert {r["burst"] for r in streams["readings"]} == {100}, "50 ms bursts at the 0.5 ms aperture"
    rebuilt = samples_from_readings(streams["readings"], streams["position"], streams["steps"])
    assert [(r["t_ns"], r["dbm"], r["step"]) for r in rebuilt] == [(r["t_ns"], r["dbm"], r["step"])
                                                                  for r in streams["samples"]]
    # each step on disk once, complete: its angle at the switch and its error, as in the summary
    assert [(st["index"], st["angle_error_deg"]) for st in streams["steps"]] == \
        [(st["index"], st["angle_error_deg"]) for st in steps]
    import h5py
    with h5py.File(result.path / "run.h5") as h5:
        assert np.allclose(h5["steps/angle_error_deg"][:], [st["angle_error_deg"] for st in steps])
        # everything: the bursts' levels (a burst a row), each step's rows, flags as flags
        assert np.array_equal(np.concatenate(h5["readings/dbm"][:]), [v for r in streams["readings"] for v in r["dbm"]])
        assert [list(r) for r in h5["steps/rows"][:]] == [st["rows"] for st in steps]
        assert h5["steps/late"].dtype == bool and not h5["steps/late"][:].any()
    assert (result.path / "level.png").exists()
    assert any(e.get("event") == "run ended" and e.get("ended") == "done" for e in on_disk["streams"]["events"])
    instruments = json.loads((result.path / "metadata.json").read_text())["instruments"]
    assert instruments["powermeter"] and instruments["turntable"]["identity"]["device_type"] == "0x00020192"


def test_a_prediction_that_moves_rebooks_what_is_pending(chamber, tmp_path):
    """A drag from 4 deg on slows the table by 1% (within the angle fit's tolerance): the crossings
    booked at the old speed come later by up to 3 ms (0.3 s ahead); the angle fit sees the newest
    positions leave its line and starts again where they did, what is pending is cancelled and booked
    again, and the device latches each step once, at its last booking."""
    inst, backdoor = chamber
    backdoor.call("turntable_drag", speed_factor=0.99, from_deg=4.0)
    try:
        result, latches = _run(chamber, tmp_path, plan="row-by-row")
    finally:
        backdoor.call("turntable_drag", speed_factor=1.0)
    s = result.summary
    assert s["ended"] == "done" and s["steps_latched"] == 16
    assert len(latches) == 16, "a cancelled booking never latched"
    steps = s["steps_detail"]
    rebooked = [st["index"] for st in steps if st["reschedules"] and st["angle_deg"] > 4.0]
    assert len(rebooked) >= 3, "the steps past the drag's start were booked again"
    events = read_run(result.path)["streams"]["events"]
    assert any(e.get("event") == "steps rebooked: the predicted instants moved" for e in events)
    true_ns = np.array([e["host_ns"] for e in latches])
    latch_error_us = np.abs(true_ns - np.array([st["scheduled_ns"] for st in steps])) / 1e3
    assert np.percentile(latch_error_us, 99) <= LATCH_P99_US, latch_error_us  # at the last booking, not the first
    true_angle = np.array(backdoor.call("angles", times_ns=true_ns.tolist())["angles_deg"])
    angle_error = np.abs(true_angle - np.array([st["angle_deg"] for st in steps]))
    # past 6 deg (0.2 s after the drag's start): 0.1-3.6 mdeg, the angle fit restarted at the
    # change; 13-20 mdeg with the fit over its whole 1 s window, 36-42 mdeg booked once (measured
    # 2026-12-18); the median is robust to one late drive sample
    assert np.median(angle_error[[st["angle_deg"] > 6.0 for st in steps]]) <= 0.01, angle_error
    assert any(e.get("event", "").startswith("the table's speed changed") for e in events)
    assert backdoor.call("state")["queue_len"] == 0 and not backdoor.call("turntable")["moving"]


def test_signals_while_the_run_ends_do_not_cut_its_ending_short(chamber, tmp_path):
    """As the run's ending stops the table, an emergency stop comes (the daemon's SIGUSR1), then a
    Ctrl-C: the stop becomes a quick stop, and the cancel and the record go on; the run reads
    "done" (before, the Ctrl-C raised in the middle of the ending: no summary, nothing cancelled)."""
    inst, backdoor = chamber
    stops_sent = []

    def signal_on(event):
        if event.get("event") == "turntable stop sent":
            stops_sent.append(event)
            if len(stops_sent) == 2:  # the first is the run's own, at its end; the second the ending's
                os.kill(os.getpid(), ESTOP)
        elif event.get("event") == "turntable stopped" and "why" in event:
            os.kill(os.getpid(), signal.SIGINT)

    logs.add_sink(signal_on)
    try:
        with signals_raise(SIGNALS + (ESTOP,)):
            result, latches = _run(chamber, tmp_path, plan="row-by-row")
    finally:
        logs.remove_sink(signal_on)
    assert result.summary["ended"] == "done" and len(latches) == 16
    events = read_run(result.path)["streams"]["events"]
    names = [e.get("event") for e in events]
    assert "turntable quick stop sent: emergency stop" in names and names[-1] == "run ended"
    assert [e["quick_stop"] for e in events if e.get("event") == "turntable stopped" and "why" in e] == [True]
    assert backdoor.call("turntable")["last_stop"]["quick"], "the drive's truth: a quick stop"
    assert not backdoor.call("turntable")["moving"] and backdoor.call("state")["queue_len"] == 0


def test_a_first_signal_just_as_the_run_ends_still_stops_and_records_it(chamber, tmp_path, monkeypatch):
    """A first SIGTERM in the instant between the run's end (here done) and its ending's hold on
    signals: the ending runs for the signal (before, it was cut short: no summary, the table left
    to the instruments' close)."""
    from rishw.session.run import Run

    inst, backdoor = chamber
    finish, calls = Run._finish, []

    def signal_first(self, ended, *rest):
        calls.append(ended)
        if len(calls) == 1:
            raise Interrupted(signal.SIGTERM)
        return finish(self, ended, *rest)

    monkeypatch.setattr(Run, "_finish", signal_first)
    with pytest.raises(Interrupted):
        _run(chamber, tmp_path, plan="row-by-row")
    assert calls == ["done", "SIGTERM"]
    (path,) = tmp_path.iterdir()
    on_disk = read_run(path)
    assert on_disk["finished"] and on_disk["summary"]["ended"] == "SIGTERM"
    events = on_disk["streams"]["events"]
    assert any(e.get("event") == "turntable stopped" and e.get("why") == "SIGTERM" for e in events)
    assert not backdoor.call("turntable")["moving"] and backdoor.call("state")["queue_len"] == 0


@pytest.mark.parametrize("preroll_deg", [10.0, 5.0])  # 5: the default, a young line at the horizon
def test_time_synchronised_steps_keep_the_plans_intervals_from_one_origin(chamber, tmp_path, preroll_deg):
    """sync = "time": step k at t0 + t_k, t0 the predicted crossing of the start angle, fixed
    before the first step is booked (refined until the crossing, the first steps' bookings were
    from origins up to 106 us apart in a loaded suite run)."""
    result, latches = _run(chamber, tmp_path, plan="row-by-row", sync="time", preroll_deg=preroll_deg)
    s = result.summary
    assert s["ended"] == "done" and s["sync"] == "time" and s["steps_latched"] == 16 and len(latches) == 16
    steps = s["steps_detail"]
    true_ns = np.array([e["host_ns"] for e in latches])
    origin_ns = true_ns - np.array([st["plan_t_s"] for st in steps]) * 1e9  # t0 as each true latch implies it
    spread_us = np.abs(origin_ns - np.median(origin_ns)) / 1e3
    assert np.percentile(spread_us, 99) <= 2 * LATCH_P99_US, spread_us  # two latch errors: one in the median
    assert len({st["planned_ns"] - round(st["plan_t_s"] * 1e9) for st in steps}) <= 2, "one origin (ns rounding)"
    true_angle = np.array(chamber[1].call("angles", times_ns=true_ns.tolist())["angles_deg"])
    assert np.median(np.abs(true_angle - [st["angle_deg"] for st in steps])) <= ANGLE_MEDIAN_DEG
    events = read_run(result.path)["streams"]["events"]
    (fixed,) = [e for e in events if e.get("event") == "time origin fixed"]
    assert fixed["fit_samples"] >= 10 and fixed["first_step_in_ms"] <= 300, fixed
    booked_origin = {st["scheduled_ns"] - round(st["plan_t_s"] * 1e9) for st in steps if not st["late"]}
    assert max(booked_origin, default=0) - min(booked_origin, default=0) <= 2, "every booking from the one origin"


def test_direct_switching_collapses_and_flip_budget_does_not(chamber, tmp_path):
    direct, _ = _run(chamber, tmp_path, plan="direct")
    assert direct.summary["collapse_events"] >= 1, "the whole table at once: the beam collapses for an instant"
    budget, _ = _run(chamber, tmp_path, plan="flip-budget")
    assert budget.summary["collapse_events"] == 0
    assert budget.summary["median_abs_error_db"] <= 1.0
    assert abs(budget.summary["worst_level_db"] - budget.summary["sim_worst_level_db"]) <= 1.0
    assert budget.summary["crc_mismatches"] == direct.summary["crc_mismatches"] == 0


def test_host_timing_writes_each_step_on_its_deadline(chamber, tmp_path):
    """The step process writes each frame early by its wire time and the device's processing, so
    the true latch lands on the deadline."""
    inst, backdoor = chamber
    before = backdoor.call("latches")["count"]
    result = run(SessionSpec(name="t", timing="host", clock_history_s=HISTORY_S), config.load(None), inst, tmp_path,
                 {"ris": {"processing_delay_s": 100e-6}})
    s = result.summary
    assert s["ended"] == "done" and s["steps_latched"] == 16 and s["lateness_us"] is not None
    # what each step process got of SCHED_FIFO, pinning and mlockall, recorded (what it lacks: a list)
    assert len({p["cpu"] for p in s["step_processes"]}) == 2 and all(isinstance(p["missing"], list)
                                                                      for p in s["step_processes"])
    steps = s["steps_detail"]
    seqs = {st["seq"] for st in steps}  # not the start table's write
    latches = [e for e in backdoor.call("latches", since=before)["latches"] if e["seq"] in seqs]
    assert len(latches) == 16
    error_us = np.abs(np.array([e["host_ns"] for e in latches]) - np.array([st["scheduled_ns"] for st in steps])) / 1e3
    # the median, not the p99: the latch follows the write, and the write is late now and then
    # (below); the emulated UART takes the kernel's arrival stamp of the frame
    assert np.median(error_us) <= 1000, error_us
    # on time but for what the host took from the step process, which no process can prevent: a
    # VM's vCPU taken by the hypervisor, seen here 1-64 ms now and then (cpu_lost_us: not running
    # between its wake-up and the write; stolen_us: the steal on its CPU from its last sleep on, in
    # 10 ms ticks; woke_late_us: woken late, under SCHED_FIFO, and the twin did not write it
    # either: the whole VM paused, seen here 9.3 ms with no tick of steal)
    fifo = not any("SCHED_FIFO" in p["missing"] for p in s["step_processes"])
    late = [(st["index"], st["lateness_us"], st["woke_late_us"], st["cpu_lost_us"], st["stolen_us"],
             st["handover_lead_us"]) for st in steps
            if st["lateness_us"] - max((st["woke_late_us"] if fifo else 0) + st["cpu_lost_us"], st["stolen_us"]) >= 1000]
    assert not late, ("the step process wrote late (step, lateness, woke late, CPU lost, stolen, handed over "
                      f"ahead, us): {late}")
    assert np.all(np.diff([e["host_ns"] for e in latches]) > 0), "in order"
    true_angle = np.array(backdoor.call("angles", times_ns=[e["host_ns"] for e in latches])["angles_deg"])
    assert np.median(np.abs(true_angle - [st["angle_deg"] for st in steps])) <= ANGLE_MEDIAN_DEG
    assert s["collapse_events"] == 0


def test_a_switch_whose_write_was_never_reported_is_recorded_from_its_ack(chamber, tmp_path, monkeypatch):
    """The ACK is the switch: a step process ended between its write and its report (at the end
    of a run, a signal's kill) left that switch unrecorded and, mid-run, the run waiting on it."""
    from rishw.session.host_timing import HostTimedSteps

    unreported = {7, 15}
    reported = HostTimedSteps._reported
    monkeypatch.setattr(HostTimedSteps, "_reported",
                        lambda self, msg: None if msg.get("k") in unreported else reported(self, msg))
    inst, backdoor = chamber
    before = backdoor.call("latches")["count"]
    result = run(SessionSpec(name="t", timing="host", clock_history_s=HISTORY_S), config.load(None), inst, tmp_path)
    s = result.summary
    assert s["ended"] == "done" and s["steps_latched"] == 16
    steps = s["steps_detail"]
    latches = {e["seq"]: e for e in backdoor.call("latches", since=before)["latches"]}
    for st in steps:
        assert st["seq"] in latches, st["index"]  # every step the run records as switched, switched
        assert (st["write_ns"] is None) == (st["index"] in unreported)
    # each recorded latch is the device's own: the ACK's t_us, through the clock fit, on the true one
    error_us = [abs(st["latched_ns"] - latches[st["seq"]]["host_ns"]) / 1e3 for st in steps]
    assert max(error_us) <= 1000, error_us
    said = [e for e in read_run(result.path)["streams"]["events"] if "never reported" in e.get("event", "")]
    assert len(said) == 1 and said[0]["steps"] == sorted(unreported), said


@pytest.mark.parametrize("lost, said", [(5, r"not acknowledged though step \d+ after them was"),
                                         (15, r"written and not acknowledged 0.5 s after their replies were due")])
def test_a_host_timed_step_whose_frame_is_lost_on_the_line_ends_the_run_at_once(chamber, tmp_path, monkeypatch,
                                                                                lost, said):
    """A step's frame reaches the controller with a CRC error (dropped, unanswered): the steps
    after it would write their rows on a table not the plan's. The run ends when the next step
    is acknowledged (the controller answers in order: the message says which), or, the last
    step's, ACK_WAIT_S after its reply was due; the table stopped, and it says which step
    (before, it turned on to the table's end)."""
    from rishw.drivers.ris import RisError
    from rishw.session.host_timing import HostTimedSteps

    inst, backdoor = chamber
    start = HostTimedSteps.start

    def garble(self):  # its CRC's last byte changed (never to the 0 delimiter), as by noise on the line
        start(self)
        frame = self.prepared[lost].frame
        self.prepared[lost] = dataclasses.replace(self.prepared[lost], frame=frame[:-2] + bytes([frame[-2] % 255 + 1])
                                                  + frame[-1:])

    monkeypatch.setattr(HostTimedSteps, "start", garble)

    crc_errors = backdoor.call("state")["counters"]["crc_errors"]
    with pytest.raises(RisError, match=rf"^steps \[{lost}\] {said}: a frame or its reply lost on the line"):
        # a longer post-roll: the last step's 0.5 s would end near the overrun check's angle
        run(SessionSpec(name="t", timing="host", clock_history_s=HISTORY_S, postroll_deg=5.0), config.load(None),
            inst, tmp_path)
    assert backdoor.call("state")["counters"]["crc_errors"] == crc_errors + 1, "the device dropped the frame"
    assert not backdoor.call("turntable")["moving"]
    (path,) = tmp_path.iterdir()
    on_disk = read_run(path)
    s = on_disk["summary"]
    assert on_disk["finished"] and s["ended"].startswith(f"fault: steps [{lost}]")
    steps = s["steps_detail"]
    assert steps[lost]["write_ns"] is not None and steps[lost]["latched_ns"] is None

def test_a_controller_without_the_timed_latch_queue_is_host_timed_by_default(tmp_path):
    """timing defaults to what INFO reports: device with the queue, host without it; device
    timing asked of a controller without the queue is refused before anything moves."""
    small = tmp_path / "small.toml"
    small.write_text("[ris_emulator]\ntimed_latch_queue = false\n")
    runs = tmp_path / "runs"
    with emulator("--config", str(small)) as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        with connect(sections_from_endpoints(ep)) as inst:
            at_deg = backdoor.call("turntable")["position_deg"]
            with pytest.raises(ConfigError, match=r'timing = "device": this RIS controller has no timed latch queue'):
                run(SessionSpec(name="t", timing="device"), config.load(None), inst, runs)
            assert backdoor.call("turntable")["position_deg"] == at_deg and not runs.exists()
            before = backdoor.call("latches")["count"]
            result = run(SessionSpec(name="t", clock_history_s=1.0), config.load(None), inst, runs)
            latches = backdoor.call("latches", since=before)["latches"]
    s = result.summary
    assert s["ended"] == "done" and s["timing"] == "host" and s["steps_latched"] == 16
    assert 'timing = "host"' in (result.path / "session.toml").read_text()
    assert len(latches) >= 16 and not any(e["source"] == "schedule" for e in latches)
    events = read_run(result.path)["streams"]["events"]
    assert not any(e.get("level") == "error" for e in events), [e for e in events if e.get("level") == "error"]


def test_a_controller_that_restarts_as_the_run_is_prepared_ends_it_before_anything_moves(tmp_path, monkeypatch):
    """A brown-out while the run waits for the clock fit: the start table may be the old
    clock's, the fit two readings of the new; the run ends after the start table, nothing
    moved, and says why (restarts from then on end it mid-run: tests/test_session_faults.py)."""
    from rishw.drivers.ris import RisStateError

    with emulator() as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        with connect(sections_from_endpoints(ep)) as inst:
            wait_ready, restarts = inst.keeper.wait_ready, inst.ris.clock_history.restarts

            def brown_out_first(*args, **kwargs):
                backdoor.call("reset")
                deadline = time.monotonic() + 10
                while inst.ris.clock_history.restarts == restarts:  # seen by the clock keeper
                    assert time.monotonic() < deadline, "the clock keeper never saw the restart"
                    time.sleep(0.01)
                return wait_ready(*args, **kwargs)

            monkeypatch.setattr(inst.keeper, "wait_ready", brown_out_first)
            at_deg = backdoor.call("turntable")["position_deg"]
            with pytest.raises(RisStateError, match=r"restarted \(its clock began again as the run was prepared; "
                                                    r"nothing moved\): a reset or a brown-out"):
                run(SessionSpec(name="t", clock_history_s=2.0), config.load(None), inst, tmp_path)
            assert backdoor.call("turntable")["position_deg"] == at_deg and inst.ris.table is None
    (path,) = tmp_path.iterdir()
    assert read_run(path)["summary"]["ended"].startswith("fault: RIS controller")


def test_a_run_on_the_serial_positioner_switches_on_its_angles(tmp_path):
    """The 2090 reads its angle in 0.1 deg steps, so its velocity over 0.25 s strays up to 0.4
    deg/s at 10 deg/s: the angle fit's band was 2 % (0.2 deg/s), took almost no sample, and a
    run on it never switched a step (the table turned past the run's end)."""
    with emulator() as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        with connect(sections_from_endpoints(ep, turntable="serial")) as inst:
            before = backdoor.call("latches")["count"]
            result = run(SessionSpec(name="t", clock_history_s=3.0), config.load(None), inst, tmp_path)
            latched_ns = {e["seq"]: e["host_ns"] for e in backdoor.call("latches", since=before)["latches"]}
            steps = result.summary["steps_detail"]
            assert all(st["seq"] in latched_ns for st in steps), "each step switched on the surface"
            on_time = [st for st in steps if not st["late"]]  # a busy host books overdue ones together
            true_angle = np.array(backdoor.call("angles", times_ns=[latched_ns[st["seq"]] for st in on_time])
                                  ["angles_deg"])
            assert not backdoor.call("turntable")["moving"]
    s = result.summary
    assert s["ended"] == "done" and s["steps_latched"] == 16 and len(on_time) >= 8, s["ended"]
    angle_error = np.abs(true_angle - [st["angle_deg"] for st in on_time])
    # 0.1 deg readings stamped at the middle of their 11 ms round trip at 9600 baud (when the
    # controller samples within it is not published): 4-37 mdeg, median 19, idle; 7-261 mdeg,
    # median 38, beside two CPU hogs (2026-12-18). Switched on its angles, not never
    assert np.median(angle_error) <= 0.1 and np.max(angle_error) <= 0.5, angle_error


def test_an_emulated_chamber_keeps_the_configs_settings_but_not_its_instruments(tmp_path):
    """--emulated --config FILE: the emulator says where the instruments are and what they are;
    the file still says how to drive them (it was dropped whole: its soft limits went unused)."""
    file = tmp_path / "chamber.toml"
    file.write_text('[ris]\nport = "/dev/ttyUSB9"\nstep_cpus = [0]\n[turntable]\nchannel = "can0"\n'
                    'counts_per_deg = 1.0\nmin_deg = -20.0\ncan_link = true\n'
                    '[powermeter]\nresource = "TCPIP::10.0.0.9::5025::SOCKET"\ntimeout_ms = 3000\n')
    ep = {"ris_tcp": "socket://127.0.0.1:1", "ris_baud": 115200, "ris_processing_delay_s": 1e-4,
          "powermeter": "TCPIP::127.0.0.1::2::SOCKET", "turntable_can": {
              "interface": "slcan", "channel_tcp": "socket://127.0.0.1:3", "bitrate": 500000, "node_id": 1,
              "counts_per_deg": 10000}}
    s = emulated_sections(ep, config.load(file))
    assert s["ris"] == {"port": "socket://127.0.0.1:1", "baud": 115200, "processing_delay_s": 1e-4, "step_cpus": [0]}
    assert (s["turntable"]["channel"], s["turntable"]["counts_per_deg"]) == ("socket://127.0.0.1:3", 10000)
    assert s["turntable"]["min_deg"] == -20.0 and s["turntable"]["can_link"] is True
    assert s["powermeter"] == {"resource": "TCPIP::127.0.0.1::2::SOCKET", "timeout_ms": 3000}


def test_a_plan_for_another_surface_is_refused_by_its_shape(chamber, tmp_path):
    """An 8-row [surface] against the 16-row controller: the shape is the error, not the plan's
    steps (16 do not fit 8 rows, which is what the plan would have said first)."""
    inst, backdoor = chamber
    at_deg = backdoor.call("turntable")["position_deg"]
    with pytest.raises(ConfigError, match=r"is for a 8 x 16, 1-bit surface; the controller drives 16 x 16"):
        run(SessionSpec(name="t"), config.load(None, {("surface", "rows"): (8, "--rows")}), inst, tmp_path)
    assert backdoor.call("turntable")["position_deg"] == at_deg and not any(tmp_path.iterdir())


def test_step_cpus_it_may_not_use_are_refused_before_anything_moves(chamber, tmp_path):
    inst, backdoor = chamber
    at_deg = backdoor.call("turntable")["position_deg"]
    with pytest.raises(ConfigError, match=r"^\[ris\] step_cpus = \[4096\]: .*nothing moved$"):
        run(SessionSpec(name="t", timing="host"), config.load(None), inst, tmp_path, {"ris": {"step_cpus": [4096]}})
    assert backdoor.call("turntable")["position_deg"] == at_deg and not any(tmp_path.iterdir())


def test_an_aperture_longer_than_the_meters_timeout_allows_is_refused_before_anything_moves(chamber, tmp_path):
    inst, backdoor = chamber
    at_deg = backdoor.call("turntable")["position_deg"]
    timeout_ms, inst.powermeter.timeout_ms = inst.powermeter.timeout_ms, 1500
    try:
        with pytest.raises(ConfigError, match=r"^session aperture_s = 1: over half the power meter's timeout "
                                              r"\(1500 ms\); raise \[powermeter\] timeout_ms .*nothing moved$"):
            run(SessionSpec(name="t", aperture_s=1.0), config.load(None), inst, tmp_path)
    finally:
        inst.powermeter.timeout_ms = timeout_ms
    assert backdoor.call("turntable")["position_deg"] == at_deg and not any(tmp_path.iterdir())


def test_device_timing_on_a_clock_fit_too_short_is_refused_before_anything_moves(chamber, tmp_path):
    inst, backdoor = chamber
    at_deg = backdoor.call("turntable")["position_deg"]
    with pytest.raises(ConfigError, match=r"^session clock_history_s = 1.5: device timing books in the controller's "
                                          r"clock, whose fit needs 2 s of history at least .*nothing moved$"):
        run(SessionSpec(name="t", clock_history_s=1.5), config.load(None), inst, tmp_path)
    assert backdoor.call("turntable")["position_deg"] == at_deg and not any(tmp_path.iterdir())


def test_latched_reports_read_late_do_not_hold_the_bookings_back(chamber, tmp_path):
    """The device frees a place in its queue at each latch, whenever its LATCHED report is read:
    reports read late (held here for longer than the queue covers; 100-175 ms late at 5 ms steps
    in the benchmark) throttled the bookings, counted as still queued, and steps went late."""
    inst, backdoor = chamber
    period, steps, hold_s = 0.01, 160, 0.6  # the queue (31 bookings) covers 0.31 s
    plan = toggling_plan(config.load(None).surface, steps, period, 5.0, -10.0)
    read_events, nothing, hold = inst.ris.read_events, collections.deque(), {"handed": 0, "until": None}

    def late_reports():
        events = read_events()  # read off the port as ever, handed on late
        if hold["until"] is None:
            hold["handed"] += len(events)  # the caller takes them all
            if hold["handed"] >= 30:
                hold["from_ns"], hold["until"] = time.monotonic_ns(), time.monotonic() + hold_s
        return nothing if hold["until"] and time.monotonic() < hold["until"] else events

    schedule_window, refused = inst.ris.schedule_window, []

    def full_once(bookings):  # the device refuses a window, its queue full (a latch of it ran late): next turn
        if hold["until"] is not None and not refused:
            backdoor.call("queue_full", n=len(bookings))
            refused.extend(schedule_window(bookings))
            return refused
        return schedule_window(bookings)

    inst.ris.read_events, inst.ris.schedule_window = late_reports, full_once
    try:
        result = run(SessionSpec(name="t", plan="row-by-row", from_deg=-10.0, to_deg=plan.move.to_deg, speed_deg_s=5.0,
                                 clock_history_s=HISTORY_S), config.load(None), inst, tmp_path, plan=plan)
    finally:
        del inst.ris.read_events, inst.ris.schedule_window
        backdoor.call("queue_full", n=0)
    s = result.summary
    assert hold["until"] is not None and refused, "the reports were held, a booking refused"
    assert all(isinstance(r, fp.Nak) and r.code == fp.NakCode.QUEUE_FULL for r in refused), refused
    events = [e.get("event", "") for e in read_run(result.path)["streams"]["events"]]
    assert any(e.startswith("the device's queue of timed latches is full") for e in events)
    assert s["ended"] == "done" and s["steps_latched"] == steps
    held_ns = (hold["from_ns"], hold["from_ns"] + (hold_s + HORIZON_S) * 1e9)  # and what was booked after it
    late = [st["index"] for st in s["steps_detail"] if st["late"] and held_ns[0] <= st["planned_ns"] <= held_ns[1]]
    assert late == [], "booked late while the reports were"
    booked_us = [st["scheduled_us"] for st in s["steps_detail"]]
    assert booked_us == sorted(booked_us), "in order"
    # each as planned: by its report, or, held here for longer than a lost one, learnt from STATUS
    assert all(st["crc_ok"] or st["reported"] is False and st["crc_ok"] is None for st in s["steps_detail"])
    assert not backdoor.call("turntable")["moving"]


def test_a_latched_report_lost_on_the_way_is_learnt_from_status(chamber, tmp_path):
    """LATCHED is sent once (PROTOCOL.md 5): the first step's report and the last's reach the host
    with a CRC error. Each step is latched from STATUS (its last latch at or after the booking),
    the last one's table checked by TABLE_CRC; the run ends done, and the driver's table is the
    surface's (before, the run waited for the reports and failed at the table's end)."""
    inst, backdoor = chamber
    backdoor.call("garble_latched", at=[0, 15])  # the run's first LATCHED reports are its steps'
    try:
        result, latches = _run(chamber, tmp_path, plan="row-by-row")
    finally:
        backdoor.call("garble_latched", at=[])
    s = result.summary
    assert s["ended"] == "done" and s["steps_latched"] == 16 and len(latches) == 16
    steps = s["steps_detail"]
    assert [st["index"] for st in steps if st["reported"] is False] == [0, 15]
    assert all(st["reported"] for st in steps[1:15])
    true_ns = np.array([e["host_ns"] for e in latches])
    assert np.max(np.abs(np.array([st["latched_ns"] for st in steps]) - true_ns)) / 1e3 <= LATCH_P99_US
    assert steps[15]["crc_ok"] is True and steps[0]["crc_ok"] is None and s["crc_mismatches"] == 0
    events = [e.get("event", "") for e in read_run(result.path)["streams"]["events"]]
    assert sum(e.startswith("a LATCHED report never came") for e in events) == 2
    assert np.array_equal(inst.ris.table, backdoor.call("state")["table"]), "the driver follows the surface"
    assert backdoor.call("state")["queue_len"] == 0 and not backdoor.call("turntable")["moving"]


def test_a_latched_report_lost_just_before_an_abort_is_learnt_as_the_run_ends(chamber, tmp_path, monkeypatch):
    """Step 3's LATCHED report is lost and a SIGINT comes as step 5's is read, before STATUS was
    asked for step 3 (UNREPORTED_S made long here): the ending asks it after the final cancel, so
    every switch the surface made is in the run (before, step 3 was recorded as never latched)."""
    from rishw.session import device_timing
    from rishw.session.run import Run

    inst, backdoor = chamber
    monkeypatch.setattr(device_timing, "UNREPORTED_S", 60.0)
    on_latched = Run.on_latched

    def abort_at_step_5(self, step):
        on_latched(self, step)
        if step.index == 5:
            os.kill(os.getpid(), signal.SIGINT)  # raised once the reports read with it are recorded

    monkeypatch.setattr(Run, "on_latched", abort_at_step_5)
    before = backdoor.call("latches")["count"]
    backdoor.call("garble_latched", at=[3])  # the run's first LATCHED reports are its steps'
    try:
        with signals_raise(SIGNALS), pytest.raises(Interrupted):
            _run(chamber, tmp_path, plan="row-by-row")
    finally:
        backdoor.call("garble_latched", at=[])
    (path,) = tmp_path.iterdir()
    on_disk = read_run(path)
    assert on_disk["finished"] and on_disk["summary"]["ended"] == "aborted"
    steps = on_disk["summary"]["steps_detail"]
    switched = {e["seq"] for e in backdoor.call("latches", since=before)["latches"] if e["source"] == "schedule"}
    assert switched == {st["seq"] for st in steps if st["latched_us"] is not None}, steps
    assert steps[3]["reported"] is False and steps[3]["crc_ok"] is None, steps[3]
    assert all(st["reported"] for st in steps[:6] if st["index"] != 3)
    assert backdoor.call("state")["queue_len"] == 0 and not backdoor.call("turntable")["moving"]


def test_an_unexpected_exception_mid_run_still_stops_cancels_and_records(chamber, tmp_path, monkeypatch):
    """A bug (here a ValueError in the step loop's bookkeeping as step 4 latches) ends the run as
    a fault named by its type: the table stopped before the run's end, the pending timed latches
    cancelled, the run written and readable, and the exception raised to the caller."""
    from rishw.session.run import Run

    inst, backdoor = chamber
    on_latched = Run.on_latched

    def fail_at_step_4(self, step):
        on_latched(self, step)
        if step.index == 4:
            raise ValueError("injected")

    monkeypatch.setattr(Run, "on_latched", fail_at_step_4)
    with pytest.raises(ValueError, match="injected"):
        _run(chamber, tmp_path, plan="row-by-row")
    (path,) = tmp_path.iterdir()
    on_disk = read_run(path)
    ended = on_disk["summary"]["ended"]
    assert on_disk["finished"] and ended == "fault: ValueError: injected", ended
    events = on_disk["streams"]["events"]
    assert any(e.get("event") == "turntable stopped" and e.get("why") == ended for e in events)
    assert events[-1].get("event") == "run ended" and events[-1].get("ended") == ended
    assert on_disk["summary"]["steps_detail"][4]["latched_us"] is not None
    assert not backdoor.call("turntable")["moving"] and backdoor.call("turntable")["position_deg"] < 10.0
    assert backdoor.call("state")["queue_len"] == 0, "pending timed latches cancelled"


def test_device_timing_rejoins_the_plan_after_a_stall(chamber, tmp_path):
    """The session cannot reach the RIS port for longer than its queue of bookings covers (here
    the port held 1.2 s; a GIL-starved host does the same): the steps due meanwhile are late, and
    booked together once the port is free, so the run rejoins the plan instead of trailing it by
    the stall to the end."""
    inst, backdoor = chamber
    period, steps, stall_s = 0.02, 200, 1.2  # the queue (31 bookings) covers 0.62 s
    plan = toggling_plan(config.load(None).surface, steps, period, 5.0, -10.0)
    before = backdoor.call("latches")["count"]
    stalled = []

    def stall():
        deadline = time.monotonic() + 60
        while backdoor.call("latches")["count"] < before + 40 and time.monotonic() < deadline:
            time.sleep(0.01)
        with inst.keeper.port_lock:
            stalled.append(time.monotonic_ns())
            time.sleep(stall_s)
        stalled.append(time.monotonic_ns())

    holder = threading.Thread(target=stall, daemon=True)
    holder.start()
    result = run(SessionSpec(name="t", plan="row-by-row", from_deg=-10.0, to_deg=plan.move.to_deg, speed_deg_s=5.0,
                             clock_history_s=HISTORY_S), config.load(None), inst, tmp_path, plan=plan)
    holder.join(timeout=5)
    s = result.summary
    assert s["ended"] == "done" and s["steps_latched"] == steps and len(stalled) == 2
    true_ns = {e["seq"]: e["host_ns"] for e in backdoor.call("latches", since=before)["latches"]
               if e["source"] == "schedule"}
    detail = s["steps_detail"]
    late_ms = np.array([(true_ns[st["seq"]] - st["planned_ns"]) / 1e6 for st in detail])
    planned = np.array([st["planned_ns"] for st in detail])
    after = late_ms[planned > stalled[1] + 0.5e9]  # half a second after the port was free
    assert len(after) > 50
    # the old way: every later step booked ahead of the soonest instant, late by the stall to the end
    assert np.median(np.abs(after)) < 1.0 and np.mean(np.abs(after) > 5.0) < 0.1, np.round(after, 1)
    overdue = [st for st in detail if st["late"]]
    assert overdue and all(stalled[0] < st["planned_ns"] < stalled[1] + 0.5e9 for st in overdue)
    assert s["late_steps"] == len(overdue) < 60, "the steps due while the port was held, and a few after"
    assert any(st["booked_with"] is not None for st in overdue), "booked together"
    booked_us = [st["scheduled_us"] for st in detail if st["booked_with"] in (None, st["index"])]
    assert all(a < b for a, b in zip(booked_us, booked_us[1:])), "each booking later than the one before"
    assert not backdoor.call("turntable")["moving"]


@pytest.mark.parametrize("spoilt_bookings", ["first", "all"])
def test_a_booking_refused_before_others_taken_books_every_pending_step_again(chamber, tmp_path, spoilt_bookings):
    """A window of bookings whose first the device refuses (TIME_PAST: here an instant sent in
    the past) and whose next ones it takes: booked again further ahead, the refused step would
    latch after them, out of the plan's order. Every pending step is cancelled and booked again.
    All refused: all booked again, together and in order (only the first was, and the others
    went after the later steps)."""
    inst, backdoor = chamber
    steps = 60
    plan = toggling_plan(config.load(None).surface, steps, 0.01, 5.0, -10.0)
    schedule_window, spoilt, calls = inst.ris.schedule_window, [], []

    def one_in_the_past(bookings):
        calls.append(len(bookings))
        if len(calls) == 20:
            time.sleep(0.2)  # the steps that enter the horizon meanwhile go in the next windows, one full
        elif len(calls) > 20 and not spoilt and len(bookings) >= 2:
            n = 1 if spoilt_bookings == "first" else len(bookings)
            spoilt.extend(bookings[:n])
            bookings = [(inst.ris.time_us() - 1000, rows) for _, rows in bookings[:n]] + bookings[n:]
        return schedule_window(bookings)

    before = backdoor.call("latches")["count"]
    inst.ris.schedule_window = one_in_the_past
    try:
        result = run(SessionSpec(name="t", plan="row-by-row", from_deg=-10.0, to_deg=plan.move.to_deg, speed_deg_s=5.0,
                                 clock_history_s=HISTORY_S), config.load(None), inst, tmp_path, plan=plan)
    finally:
        del inst.ris.schedule_window
    s = result.summary
    # all refused: a full window, so steps after it were booked in the same turn (and would go first)
    assert len(spoilt) == (1 if spoilt_bookings == "first" else WINDOW)
    assert s["ended"] == "done" and s["steps_latched"] == steps
    assert all(st["crc_ok"] for st in s["steps_detail"]), "each latch showed the plan's table after its step"
    # cancelled for the refusal in the first case only (a rebooking for a moved prediction, at
    # the run's start, may come in either: the log says which)
    events = [e.get("event", "") for e in read_run(result.path)["streams"]["events"]]
    assert any(e.startswith("a booking refused before others taken") for e in events) == (spoilt_bookings == "first")
    assert any(e.startswith("steps booked too late for the device") for e in events) == (spoilt_bookings == "all")
    assert (sum(st["reschedules"] for st in s["steps_detail"]) > 0) or spoilt_bookings == "all", "cancelled"
    latches = [e for e in backdoor.call("latches", since=before)["latches"] if e["source"] == "schedule"]
    assert [e["host_ns"] for e in latches] == sorted(e["host_ns"] for e in latches)
    assert [e["seq"] for e in latches] == sorted({st["seq"] for st in s["steps_detail"]},
                                                 key=[st["seq"] for st in s["steps_detail"]].index), "in plan order"
    np.testing.assert_array_equal(np.array(backdoor.call("state")["true_table"]), plan.steps[-1].table)
    assert not backdoor.call("turntable")["moving"]
