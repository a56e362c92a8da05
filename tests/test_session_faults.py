"""Faults mid-run, each ending with the turntable stopped (the emulator's truth), the run readable
and the reason logged. `rishw run` runs as its own process against an emulated chamber started
separately, driven through the chamber config it wrote, exactly as a real chamber is."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from emulator_process import emulator
from rishw.emulators.backdoor import BackdoorClient
from rishw.store import read_run

SESSION = """plan = "row-by-row"
from_deg = 0.0
to_deg = 10.0
speed_deg_s = 5.0
clock_history_s = 3.0
"""


@pytest.fixture
def chamber(tmp_path):
    config = tmp_path / "chamber.toml"
    with emulator("--chamber-config", str(config)) as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        session = tmp_path / "faulty.toml"
        session.write_text(SESSION)
        yield config, session, backdoor, tmp_path / "runs"


def _start(config: Path, session: Path, runs: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rishw", "run", str(session), "--config", str(config),
                             "--out", str(runs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_turning(backdoor, proc, timeout: float = 60.0) -> None:
    """Until the table turns at the run's speed (events, not sleeps: the backdoor's truth)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if backdoor.call("turntable")["velocity_deg_s"] > 4.0:
            return
        time.sleep(0.02)
    raise AssertionError("the run never started turning")


def _stopped_within(backdoor, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if not backdoor.call("turntable")["moving"]:
            return True
        time.sleep(0.02)
    return False


def _switching(chamber, timing: str) -> tuple[subprocess.Popen, int]:
    """A run in this timing, started and turning, its start table and 2 steps latched: (its
    process, the emulator's latch count before it)."""
    config, session, backdoor, runs = chamber
    session.write_text(SESSION + f'timing = "{timing}"\n')
    before = backdoor.call("latches")["count"]
    proc = _start(config, session, runs)
    _wait_turning(backdoor, proc)
    deadline = time.monotonic() + 30
    while backdoor.call("latches")["count"] < before + 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    return proc, before


def _the_run(runs: Path) -> dict:
    (path,) = [p for p in runs.iterdir() if p.is_dir()]
    return read_run(path)


@pytest.mark.parametrize("sig, timing", [(signal.SIGINT, "device"), (signal.SIGTERM, "device"),
                                         (signal.SIGINT, "host"), (signal.SIGTERM, "host")])
def test_a_signal_mid_run_stops_the_table_and_ends_the_run(chamber, sig, timing):
    config, session, backdoor, runs = chamber
    proc, before = _switching(chamber, timing)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + sig, err
    assert not backdoor.call("turntable")["moving"]
    assert f"{signal.Signals(sig).name}: run aborted, turntable stopped" in err
    assert "Traceback" not in err
    run = _the_run(runs)
    assert run["finished"] and run["summary"]["ended"] == ("aborted" if sig == signal.SIGINT else "SIGTERM")
    assert any(e.get("event") == "run ended" for e in run["streams"]["events"])
    assert backdoor.call("state")["queue_len"] == 0, "pending timed latches cancelled"
    # every step the surface switched is recorded as switched (host timing: also one written
    # just before the abort, whose ACK came as the step processes were ended)
    steps = run["summary"]["steps_detail"]
    switched = {e["seq"] for e in backdoor.call("latches", since=before)["latches"]} & {st["seq"] for st in steps}
    assert switched and switched == {st["seq"] for st in steps if st["latched_us"] is not None}, steps


def test_kill_9_mid_run_the_drive_stops_itself_and_the_run_stays_readable(chamber):
    config, session, backdoor, runs = chamber
    proc = _start(config, session, runs)
    _wait_turning(backdoor, proc)
    time.sleep(0.6)  # some positions and steps flushed to disk
    proc.kill()
    proc.wait(timeout=10)
    assert _stopped_within(backdoor, 3.0), "the drive's heartbeat consumer stopped it"
    assert backdoor.call("drive")["error_code"] == 0x8130
    run = _the_run(runs)
    assert not run["finished"], "no summary: an unfinished run, and it says so"
    assert run["streams"]["position"], "the positions up to the last flush are readable"
    samples = run["streams"]["samples"]
    assert run["samples_rebuilt"] and samples, "the levels up to the last flush, rebuilt from the bursts"
    assert all(a["t_ns"] < b["t_ns"] for a, b in zip(samples, samples[1:]))
    angles = [s["angle_deg"] for s in samples if s["angle_deg"] is not None]
    assert angles and max(angles) - min(angles) > 0.5, "dated, and placed on the turn by the positions"
    out = subprocess.run([sys.executable, "-m", "rishw", "runs", "show", run["path"]], capture_output=True, text=True)
    assert out.returncode == 0 and "UNFINISHED" in out.stdout


@pytest.mark.parametrize("fault, named", [("ris_unplugged", "RIS controller"), ("powermeter_dropped", "power meter"),
                                          ("drive_fault", "drive fault during the run"), ("can_silent", "CiA 402 drive"),
                                          ("off_speed", "not at the run's 5 deg/s")])
def test_an_instrument_fault_mid_run_ends_it_with_the_table_stopped(chamber, fault, named):
    config, session, backdoor, runs = chamber
    proc = _start(config, session, runs)
    _wait_turning(backdoor, proc)
    if fault == "ris_unplugged":
        backdoor.call("unplug")
    elif fault == "powermeter_dropped":
        backdoor.call("powermeter_disconnect")
    elif fault == "can_silent":  # no CAN frame reaches the host for longer than the link is trusted
        backdoor.call("can_faults", silence_s=1.5)
    elif fault == "off_speed":  # 10 % slow from 1 deg on: no step can be timed, the run ends at once
        backdoor.call("turntable_drag", speed_factor=0.9, from_deg=1.0)
    else:
        backdoor.call("turntable_fault", reason="injected drive fault")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert "Traceback" not in err
    assert not backdoor.call("turntable")["moving"]
    assert backdoor.call("turntable")["position_deg"] < 10.0, "stopped before the run's end, not after a timeout"
    run = _the_run(runs)
    ended = run["summary"]["ended"]
    assert run["finished"] and ended.startswith("fault: ") and named in ended, ended
    assert any(e.get("event") == "run ended" and e.get("ended") == ended for e in run["streams"]["events"])
    names = [e.get("event") for e in run["streams"]["events"]]
    if fault == "ris_unplugged":  # what was booked latches on unseen: said, not hidden
        assert "pending timed latches not cancelled" in names
    else:
        assert "pending timed latches not cancelled" not in names and backdoor.call("state")["queue_len"] == 0


def test_a_speed_a_preset_positioner_cannot_turn_at_is_refused_before_anything_moves(tmp_path):
    """A serial positioner turns only at its presets (S1 .. S8): a run at 7 deg/s would turn at
    5 and no step could be timed by its angle (it turned on to a timeout, and blamed the RIS link)."""
    from rishw.session.instruments import sections_from_endpoints, to_toml

    config, session, runs = tmp_path / "chamber.toml", tmp_path / "fast.toml", tmp_path / "runs"
    with emulator() as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        config.write_text(to_toml(sections_from_endpoints(ep, turntable="serial")))
        session.write_text(SESSION.replace("speed_deg_s = 5.0", "speed_deg_s = 7.0"))
        at_deg = backdoor.call("turntable")["position_deg"]
        _, err = _start(config, session, runs).communicate(timeout=60)
        assert "session speed_deg_s = 7: positioner at" in err and "give one of them; nothing moved" in err, err
        assert "Traceback" not in err
        assert backdoor.call("turntable")["position_deg"] == at_deg


def test_a_few_lost_can_frames_mid_run_are_survived(chamber):
    """20 frames (a tenth of a second of the stream) never reach the host: a gap in the
    positions, not a fault; the run completes and its switches are still on their angles."""
    config, session, backdoor, runs = chamber
    proc = _start(config, session, runs)
    _wait_turning(backdoor, proc)
    backdoor.call("can_faults", drop_to_host=20)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert not backdoor.call("turntable")["moving"]
    summary = _the_run(runs)["summary"]
    assert summary["ended"] == "done" and summary["steps_latched"] == summary["steps"]
    assert summary["angle_error_deg"]["max"] < 0.1, summary["angle_error_deg"]


def test_a_terminal_ctrl_c_to_the_whole_group_still_lets_the_run_stop_the_table(tmp_path):
    """A terminal's Ctrl-C goes to every process of its foreground group: the emulated chamber of
    --emulated and the step processes must not end with it (the chamber did: the run could not
    stop the table and said "turntable could not be stopped: stop it by hand")."""
    import queue
    import threading

    session, runs = tmp_path / "s.toml", tmp_path / "runs"
    session.write_text(SESSION + 'timing = "host"\n')  # its step processes are in the group too
    proc = subprocess.Popen([sys.executable, "-m", "rishw", "run", str(session), "--emulated", "--out", str(runs)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stderr] + [lines.put("")], daemon=True).start()
    said, deadline = [], time.monotonic() + 90
    while not any("rotation started" in line for line in said):
        said.append(lines.get(timeout=max(0.1, deadline - time.monotonic())))
        assert said[-1], "".join(said)
    time.sleep(0.3)  # a few steps in
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    while said[-1]:
        said.append(lines.get(timeout=10))
    err = "".join(said)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "SIGINT: run aborted, turntable stopped" in err and "Traceback" not in err, err
    run = _the_run(runs)
    assert run["summary"]["ended"] == "aborted"
    events = run["streams"]["events"]
    assert [e["why"] for e in events if e.get("event") == "turntable stopped" and "why" in e] == ["aborted"]
    assert not any(e.get("level") in ("error", "critical") for e in events), [e for e in events if e.get("level")
                                                                               in ("error", "critical")]


def _children(pid: int, needle: str) -> list[int]:
    """The processes `pid` started whose command line has `needle` (from /proc: no pgrep needed)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue  # ended meanwhile
        if ppid == pid and needle in cmdline:
            found.append(int(stat.parent.name))
    return found


def test_a_step_process_killed_mid_run_ends_it_with_the_table_stopped(chamber):
    config, session, backdoor, runs = chamber
    session.write_text(SESSION + 'timing = "host"\n')
    proc = _start(config, session, runs)
    _wait_turning(backdoor, proc)
    step_processes = _children(proc.pid, "rishw.realtime.step_process")
    assert step_processes, "host timing runs its step processes from before the rotation"
    os.kill(step_processes[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "step process on CPU" in err, err
    assert "Traceback" not in err
    assert not backdoor.call("turntable")["moving"]
    ended = _the_run(runs)["summary"]["ended"]
    assert ended.startswith("fault: the step process on CPU") and "ended" in ended, ended


@pytest.mark.parametrize("timing", ["device", "host"])
def test_a_ris_controller_that_restarts_mid_run_ends_it_at_once(chamber, timing):
    """A brown-out loses the surface's table and its queue (PROTOCOL.md 5). The run ends when the
    restart is seen (the clock began again: the clock keeper's TIME, host timing's ACKs), not at
    the table's end, and it says so."""
    config, session, backdoor, runs = chamber
    proc, before = _switching(chamber, timing)
    backdoor.call("reset")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert "Traceback" not in err
    assert not backdoor.call("turntable")["moving"]
    assert backdoor.call("turntable")["position_deg"] < 10.0, "stopped at once, not at the run's end"
    ended = _the_run(runs)["summary"]["ended"]
    assert ended.startswith("fault: RIS controller") and "restarted" in ended and "brown-out" in ended, ended
