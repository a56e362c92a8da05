"""The turntable is never left turning, a fault is never cleared behind the user's back, nothing
waits forever on a dead link, read only means read only, and nothing is silently coerced. Each
against the emulated chamber in its own process; its backdoor decides what the table did."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import serial

from emulator_process import emulator
from rishw.cli import main
from rishw.drivers.turntable import TurntableError, TurntableFault, TurntableLimitError
from rishw.drivers.turntable.ascii_positioner import AsciiPositioner
from rishw.drivers.turntable.cia402 import Cia402Turntable
from rishw.emulators.backdoor import BackdoorClient


@pytest.fixture
def chamber():
    with emulator() as (endpoints, proc):
        with BackdoorClient(endpoints["backdoor"]) as backdoor:
            yield endpoints, backdoor


def can_turntable(endpoints, **kwargs):
    can = endpoints["turntable_can"]
    # the socket endpoint: the pty's kernel worker is delayed by a busy host (docs/turntable.md)
    return Cia402Turntable(can["channel_tcp"], node_id=can["node_id"], counts_per_deg=can["counts_per_deg"], **kwargs)


def can_cli(endpoints):
    return ["turntable", "--can", endpoints["turntable_can"]["channel_tcp"]]  # node id 1: the emulator's default too


def wait_until(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def rishw_process(*args: str, **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rishw", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}, **popen)


# ---------------------------------------------------------------------- faults are reported, not cleared
def test_a_latched_fault_at_open_is_an_error_until_cleared_explicitly(chamber, capsys):
    endpoints, backdoor = chamber
    backdoor.call("turntable_fault", reason="hard limit switch")
    wait_until(lambda: backdoor.call("drive")["state"] == "FAULT", 2, "the injected fault did not latch")
    before = backdoor.call("drive_objects")
    with pytest.raises(TurntableFault, match=r"0x7320.*--reset-fault"):
        can_turntable(endpoints).open()
    assert main(can_cli(endpoints) + ["move", "--to", "5"]) == 2
    assert "0x7320" in capsys.readouterr().err
    assert main(can_cli(endpoints) + ["status"]) == 0  # read only: the fault is reported, not an error
    assert "FAULT: 0x7320" in capsys.readouterr().out
    after = backdoor.call("drive_objects")
    assert after == before, "a refused open changes nothing on the drive"
    assert backdoor.call("turntable")["position_deg"] == 0.0, "nothing moved"
    assert main(can_cli(endpoints) + ["--reset-fault", "move", "--to", "1", "--speed", "10"]) == 0
    err = capsys.readouterr().err
    assert "fault cleared on request" in err and "0x7320" in err
    assert backdoor.call("turntable")["position_deg"] == pytest.approx(1.0, abs=1e-3)


# ---------------------------------------------------------------------- read only
def test_status_changes_nothing_on_the_drive(chamber, capsys):
    endpoints, backdoor = chamber
    before = backdoor.call("drive_objects")
    assert main(can_cli(endpoints) + ["status", "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["state"] == "SWITCH ON DISABLED" and status["moving"] is False
    assert "drive enabled" not in capsys.readouterr().err
    assert backdoor.call("drive_objects") == before, "0x607D, PDO maps, 0x1016/0x1017, NMT and SYNC untouched"


# ---------------------------------------------------------------------- no silent coercion
def test_speeds_and_settings_that_make_no_sense_are_errors(chamber, capsys):
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        for bad in (0, -5, float("nan"), 25):
            with pytest.raises(TurntableLimitError, match="nothing was sent"):
                tt.move_to(20, bad)
        with pytest.raises(TurntableLimitError, match="other than 0"):
            tt.run(0)
        peak = 0.0
        tt.move_to(20)  # the default speed: the configured maximum, 20 deg/s
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and (peak == 0.0 or backdoor.call("turntable")["moving"]):
            peak = max(peak, abs(backdoor.call("turntable")["velocity_deg_s"]))
        assert 19 < peak <= 20 * 1.003, f"peak {peak:.2f} deg/s against a 20 deg/s limit (0.2 % ripple)"
    for args, words in ((["jog", "--velocity", "5", "--for", "0"], "--for 0"),
                        (["jog", "--velocity", "5", "--for", "-1"], "--for -1"),
                        (["jog", "--velocity", "0"], "other than 0"),
                        (["move", "--to", "5", "--speed", "0"], "speed 0"),
                        (["--node-id", "0", "status"], "node_id=0"),
                        (["--node-id", "128", "status"], "node_id=128"),
                        (["--counts-per-deg", "0", "status"], "counts_per_deg=0")):
        assert main(can_cli(endpoints) + args) == 2, args
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err, err
    assert backdoor.call("turntable")["position_deg"] == pytest.approx(20.0, abs=1e-3)


def test_a_jog_that_stops_at_a_soft_limit_says_so(chamber, capsys, tmp_path):
    endpoints, backdoor = chamber
    config = tmp_path / "limits.toml"
    config.write_text("[turntable]\nmin_deg = -2.0\nmax_deg = 2.0\n")
    assert main(can_cli(endpoints) + ["--config", str(config), "jog", "--velocity", "10", "--for", "5"]) == 2
    assert "stopped turning" in capsys.readouterr().err
    assert backdoor.call("turntable")["position_deg"] == pytest.approx(2.0, abs=0.05)
    assert main(can_cli(endpoints) + ["--config", str(config), "move", "--to", "2"]) == 0  # exactly at it
    assert main(can_cli(endpoints) + ["--config", str(config), "jog", "--velocity", "10"]) == 2
    assert "at the soft limit" in capsys.readouterr().err
    assert backdoor.call("turntable")["position_deg"] == pytest.approx(2.0, abs=1e-6), "nothing moved"


# ---------------------------------------------------------------------- every exit path stops the turntable
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
@pytest.mark.parametrize("kind", ["can", "serial"])
def test_every_signal_stops_a_jog(chamber, kind, signum):
    """The signal goes to the whole process group, as a terminal's Ctrl-C or a service manager's
    stop sends it (with can_link the CAN link process ignores it, so the stop can go out through it)."""
    endpoints, backdoor = chamber
    link = can_cli(endpoints) if kind == "can" else ["turntable", "--serial", endpoints["turntable_serial"]]
    proc = rishw_process(*link, "jog", "--velocity", "5", start_new_session=True)
    try:
        wait_until(lambda: backdoor.call("turntable")["velocity_deg_s"] > 4.5 or proc.poll() is not None, 10,
                   "the jog did not start")
        assert proc.poll() is None, proc.stderr.read()
        os.killpg(proc.pid, signum)
        proc.wait(timeout=10)
        err = proc.stderr.read()
        assert proc.returncode == 128 + signum, err
        assert f"{signum.name}: turntable stopped" in err and "Traceback" not in err, err
        state = backdoor.call("turntable")
        assert state["velocity_deg_s"] == 0 and not state["moving"], state
    finally:
        if proc.poll() is None:
            proc.kill()


# ---------------------------------------------------------------------- nothing waits forever on a dead link
def test_unplugged_can_adapter_mid_move_is_one_clear_error_and_the_drive_stops(chamber):
    endpoints, backdoor = chamber
    proc = rishw_process(*can_cli(endpoints), "move", "--to", "90", "--speed", "10")
    try:
        wait_until(lambda: backdoor.call("turntable")["velocity_deg_s"] > 9.5, 10, "the move did not start")
        backdoor.call("can_unplug")
        unplugged = time.monotonic()
        proc.wait(timeout=15)
        took = time.monotonic() - unplugged
        err = proc.stderr.read()
        assert proc.returncode == 2, err
        assert "Traceback" not in err and re.search("link lost|stale", err.splitlines()[-1]), err
        assert len(err.splitlines()) <= 6, err
        assert took < 5, f"the command took {took:.1f} s to give up"
        wait_until(lambda: backdoor.call("turntable")["velocity_deg_s"] == 0, 1,
                   "the drive kept turning: its heartbeat consumer must stop it")
        assert backdoor.call("drive")["error_code"] == 0x8130
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_host_starved_of_its_interpreter_does_not_stop_the_drive(chamber):
    """With can_link, SYNC and the heartbeat come from the CAN link process: this process keeping the GIL from
    its own threads for 0.55 s (beyond the drive's 400 ms consumer time, which stopped the drive
    when they were threads of the session's process) changes nothing on the drive, and the
    samples of that time keep the instants of their SYNCs."""
    endpoints, backdoor = chamber
    with can_turntable(endpoints, can_link=True) as tt:
        tt.run(10)
        tt.wait_for(lambda s: s.angle_deg > 1.0, timeout=5)
        samples = []
        tt.add_listener(samples.append)
        time.sleep(0.1)
        interval = sys.getswitchinterval()
        sys.setswitchinterval(5.0)  # no other thread of this process runs until this one waits
        try:
            end = time.monotonic() + 0.55
            while time.monotonic() < end:
                pass
        finally:
            sys.setswitchinterval(interval)
        time.sleep(0.3)
        tt.remove_listener(samples.append)
        assert tt.lost is None
        assert backdoor.call("turntable")["velocity_deg_s"] > 9 and backdoor.call("drive")["error_code"] == 0
        gaps_ms = [(b.t_ns - a.t_ns) / 1e6 for a, b in zip(samples, samples[1:])]
        assert sum(gaps_ms) > 900 and max(gaps_ms) < 3 * tt.sync_period_s * 1000, max(gaps_ms)
        tt.stop()


def test_a_receive_thread_that_hands_nothing_on_stops_the_drive(chamber):
    """With can_link the link process sees the drive and this process's keepalive, not whether
    this process still takes its frames: a receive thread blocked (here in a listener; a log
    line to a stderr nobody reads does the same) left the drive turning with nobody hearing it.
    What this process has taken is watched as without the link: stale, the link is lost."""
    endpoints, backdoor = chamber
    with can_turntable(endpoints, can_link=True) as tt:
        tt.run(10)
        tt.wait_for(lambda s: s.angle_deg > 1.0, timeout=5)
        release = threading.Event()
        tt.add_listener(lambda sample: release.wait(10))  # canopen's receive thread, held
        try:
            wait_until(lambda: backdoor.call("turntable")["velocity_deg_s"] == 0, 5,
                       "the drive kept turning while this process heard nothing")
            assert tt.lost and tt.lost.startswith("no position from the drive"), tt.lost
        finally:
            release.set()
        with pytest.raises(TurntableError, match="link lost"):
            tt.run(5)


def test_statuses_read_late_are_old_news_not_a_fresh_standstill(chamber):
    """A stop is confirmed by statuses measured after it (each at the SYNC it answers): a backlog
    the receive thread reads late (held here in a listener, as a busy host holds it) counted as
    fresh when a status was stamped as it was processed."""
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        held, release = threading.Event(), threading.Event()

        def hold(sample):
            if not held.is_set():
                held.set()
                release.wait(1.0)
        tt.add_listener(hold)
        assert held.wait(2.0)
        time.sleep(0.15)  # the statuses of these SYNCs wait in the socket, unread
        began = time.monotonic_ns()
        release.set()
        wait_until(lambda: tt._status_ns > began, 2.0, "the backlog was never read")
        time.sleep(0.02)
        fresh = [measured for _, measured, _ in list(tt._statuses) if measured > began]
        syncs_after = [index for index, sent in list(tt._syncs) if sent > began]
        assert len(fresh) <= len(syncs_after), (len(fresh), len(syncs_after))
        tt.stop()  # confirmed by statuses that came after
        assert not backdoor.call("turntable")["moving"]


def test_a_standstill_is_fresh_statuses_in_a_row_and_any_read_since_that_moves_starts_it_again():
    tt = Cia402Turntable("socket://127.0.0.1:9")  # never opened: the rule alone
    began = 1_000

    def stood_still(*statuses) -> bool:  # (processed, measured, stands still)
        tt._statuses.clear()
        tt._statuses.extend(statuses)
        return tt._stood_still_since(began)
    fresh = [(began + i, began + i, True) for i in (1, 2, 3)]
    assert stood_still(*fresh)
    assert not stood_still(*fresh[:2]), "two are not three"
    assert not stood_still(*[(began + i, began - 5, True) for i in (1, 2, 3)]), "read after, measured before"
    assert not stood_still(fresh[0], (began + 2, began + 2, False), *fresh[1:]), "a moving one between"
    assert not stood_still(*fresh[:2], (began + 3, began - 5, False)), "old news that it moved counts too"
    assert not stood_still(fresh[0], (began + 2, 0, True), *fresh[1:]), "one whose position was lost"
    assert stood_still((began - 9, began - 9, False), (began + 1, began - 5, True), *fresh), "before the call: not read"


def test_a_dead_can_link_process_is_a_lost_link_and_the_drive_stops(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints, can_link=True) as tt:
        tt.run(10)
        tt.wait_for(lambda s: s.angle_deg > 1.0, timeout=5)
        os.kill(tt._link._proc.pid, signal.SIGKILL)
        wait_until(lambda: tt.lost, 1, "the link process's end not noticed")
        assert "CAN link process ended" in tt.lost, tt.lost
        wait_until(lambda: backdoor.call("turntable")["velocity_deg_s"] == 0, 1, "the drive kept turning")
        assert backdoor.call("drive")["error_code"] == 0x8130
        with pytest.raises(TurntableError, match="link lost"):
            tt.run(5)


def test_every_wait_on_a_dead_can_link_ends_within_a_second(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        tt.run(5)
        backdoor.call("can_faults", silence_s=30)  # nothing from the drive reaches us any more
        silenced = time.monotonic()
        with pytest.raises(TurntableError, match="link lost|stale"):
            tt.wait_for(lambda s: s.angle_deg > 90, timeout=60)
        assert time.monotonic() - silenced < 1.5
        for wait in (tt.latest, tt.wait_until_stopped, lambda: tt.wait_for(lambda s: True, 5), lambda: tt.run(5)):
            with pytest.raises(TurntableError, match="link lost|stale"):
                wait()
        wait_until(lambda: backdoor.call("turntable")["velocity_deg_s"] == 0, 2, "the lost drive kept turning")


def test_unplugged_positioner_is_an_error_for_every_caller(chamber):
    endpoints, backdoor = chamber
    tt = AsciiPositioner(endpoints["turntable_serial"])
    tt.open()
    try:
        tt.latest()
        backdoor.call("positioner_fault", unplug=True)
        unplugged = time.monotonic()
        with pytest.raises(TurntableError, match="link lost|stale"):
            tt.wait_for(lambda s: s.angle_deg > 90, timeout=60)
        assert time.monotonic() - unplugged < 1.5
        wait_until(lambda: tt.lost is not None, 2, "the dead poll was not reported")
        for wait in (tt.latest, tt.status, lambda: tt.run(5)):
            with pytest.raises(TurntableError, match="link lost"):
                wait()
    finally:
        tt.close()


def test_positioner_late_replies_are_never_taken_for_the_next_query(chamber):
    endpoints, backdoor = chamber
    with AsciiPositioner(endpoints["turntable_serial"], poll=False, min_deg=-30, max_deg=30) as tt:
        backdoor.call("positioner_fault", reply_delay_s=0.8)  # the next reply comes after the timeout
        with pytest.raises(TurntableError, match="no answer"):
            tt.query("UL?")
        for query, answer in (("LL?", "-30.0"), ("S?", "6"), ("UL?", "30.0"), ("CP?", "0.0")):
            assert tt.query(query) == answer


def test_stray_bytes_on_the_positioner_line_do_not_break_identification(chamber):
    endpoints, backdoor = chamber
    with serial.serial_for_url(endpoints["turntable_serial"], baudrate=9600, timeout=0.1) as other:
        other.write(b"CP?\rS?\rDIR?\rSK 1")  # another program's queries, and half a command
        time.sleep(0.02)
    with AsciiPositioner(endpoints["turntable_serial"]) as tt:
        assert "2090" in tt.identity
        tt.move_to(0.5, 10)
        tt.wait_until_stopped(5)
    assert backdoor.call("turntable")["position_deg"] == pytest.approx(0.5, abs=0.05), "SK 1 was never executed"


# ---------------------------------------------------------------------- the 2090 command set
def test_positioner_speed_presets_are_s1_to_s8_and_wai_holds_until_the_motion_ends(chamber):
    endpoints, backdoor = chamber
    with AsciiPositioner(endpoints["turntable_serial"], poll=False, timeout_s=3) as tt:
        tt.command("S1")
        assert tt.query("S?") == "1"
        tt.command("S0")  # no such preset on a 2090
        assert tt.query("S?") == "1"
        tt.move_to(2.0, 10)  # S6 = 10 deg/s
        assert tt.query("S?") == "6"
        tt.command("*WAI")
        started = time.monotonic()
        assert tt.query("CP?") == "2.0", "*WAI held the query until the seek ended"
        assert time.monotonic() - started > 0.15


# ---------------------------------------------------------------------- conformance
def test_sdo_from_two_threads_never_mix_their_answers(chamber):
    """canopen's SDO client has no lock: the driver's own serialises every SDO."""
    import threading
    from rishw import cia402 as p

    endpoints, backdoor = chamber
    errors = []
    with can_turntable(endpoints) as tt:
        stop = threading.Event()

        def reader():
            while not stop.is_set():
                try:
                    assert tt._get(p.MODES_DISPLAY) in (1, 3)
                    assert tt._get(p.CONSUMER_HEARTBEAT, 1) >> 16 == 0x7F
                except Exception as exc:  # noqa: BLE001
                    errors.append(exc)
        thread = threading.Thread(target=reader)
        tt.move_to(0.5, 10)  # mode 1 before the reader starts
        thread.start()
        try:
            for target in (1.0, 0.0, 1.0, 0.0):
                tt.move_to(target, 20)
                tt.wait_until_stopped(5)
                tt.run(5)
                tt.stop()
        finally:
            stop.set()
            thread.join()
    assert not errors, errors[:3]


def check_stamps_against_the_truth(tt, backdoor, counts_per_deg: float) -> None:
    """Turning at 10 deg/s, each sample's stamp against the emulated drive's true sampling
    instant of the same position: the median within 2 ms, strictly increasing."""
    samples = []
    tt.run(10)
    tt.wait_for(lambda s: s.angle_deg > 1, 5)
    tt.add_listener(samples.append)
    tt.wait_for(lambda s: s.angle_deg > 6, 5)
    tt.remove_listener(samples.append)
    true = {c: t for _, t, c in backdoor.call("drive_samples")["samples"]}
    errors_ms = sorted(abs(s.t_ns - true[round(s.angle_deg * counts_per_deg)]) / 1e6 for s in samples
                       if round(s.angle_deg * counts_per_deg) in true)
    assert len(errors_ms) > 0.9 * len(samples) > 30
    assert errors_ms[len(errors_ms) // 2] < 2.0, f"median timestamp error {errors_ms[len(errors_ms) // 2]:.2f} ms"
    assert all(b.t_ns > a.t_ns for a, b in zip(samples, samples[1:]))


def test_sync_stamps_are_near_the_true_sampling_instants(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        check_stamps_against_the_truth(tt, backdoor, endpoints["turntable_can"]["counts_per_deg"])


def test_positions_stamped_from_the_drive_clock_when_configured(tmp_path):
    """The drive-side sample time (a manufacturer object) is an option a config names; on a drive
    clock with an offset and a drift, stamps still land near the true sampling instants."""
    from rishw import cia402 as p

    config = tmp_path / "drive.toml"
    config.write_text("[drive_emulator]\nsample_time_object = true\nclock_offset_us = 987654321\n"
                      "clock_drift_ppm = 50.0\n")
    with emulator("--config", str(config)) as (endpoints, _), BackdoorClient(endpoints["backdoor"]) as backdoor:
        with can_turntable(endpoints, sample_time_index=p.SAMPLE_TIME_US) as tt:
            check_stamps_against_the_truth(tt, backdoor, endpoints["turntable_can"]["counts_per_deg"])


@pytest.mark.parametrize("case", ["periodic", "bunched", "wrapping"])
def test_drive_clock_stamps_never_go_back_when_a_smaller_delay_is_learnt(case):
    """Every frame read 30 ms late for a while (a busy host), then one on time: the new offset is
    slewed in, so no stamp is earlier than the one before (a loaded suite run saw one). Also when
    a late SYNC thread sends the SYNCs after it close together (the drive samples at each), and
    across the drive clock's wrap (32-bit microseconds: every 71.6 minutes)."""
    tt = Cia402Turntable("socket://127.0.0.1:9")  # never opened: the stamping alone
    period_ns, offset_ns, wrap_ns = 10_000_000, 5_000_000_000, 2**32 * 1000
    delays_ms = [30] * 250 + [0.2] + [1] * 50
    host_ns = [offset_ns + k * period_ns for k in range(len(delays_ms))]  # the true sampling instants
    if case == "bunched":
        host_ns[250:255] = [host_ns[250] + int(k * 0.5e6) for k in range(5)]
    start_ns = wrap_ns - 100 * period_ns if case == "wrapping" else 0
    stamps = [tt._drive_time((start_ns + t - offset_ns) % wrap_ns, t + int(d * 1e6)) for t, d in zip(host_ns, delays_ms)]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert stamps[-1] == host_ns[-1] + 200_000, "the smaller delay taken in the end"


def test_config_values_of_the_wrong_type_are_one_line(chamber, capsys, tmp_path):
    endpoints, _ = chamber
    for body, words in (("[turntable]\nchannel = 5\n", "must be a string"),
                        ("[turntable]\nchannel = \"x\"\nnode_id = 1.5\n", "whole number"),
                        ("[turntable]\nkind = \"serial\"\nport = \"x\"\nspeed_presets = [0, 1]\n", "speed_presets"),
                        ("[turntable]\nchannel = \"x\"\nconsumer_ms = 100\n", "consumer_ms"),
                        ("[turntable]\nchannel = \"x\"\ncan_link = 1\n", "true or false")):
        config = tmp_path / "t.toml"
        config.write_text(body)
        assert main(["turntable", "--config", str(config), "status"]) == 2
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    config.write_text("[turntable]\ncan_link = true\nhost_timeout_ms = 1000\n")  # both settable from a config
    assert main(can_cli(endpoints) + ["--config", str(config), "status"]) == 0, capsys.readouterr().err


def test_opening_the_drive_never_resumes_the_last_velocity(chamber):
    """A run at 5 deg/s, stopped and closed (the drive keeps its target velocity, as a real one
    does): the next open enables the drive halted, and the table stays still until commanded."""
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        tt.run(5.0)
        wait_until(lambda: backdoor.call("turntable")["velocity_deg_s"] > 4.5, 10, "the run did not start")
        tt.stop()
    with can_turntable(endpoints) as tt:
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            assert not backdoor.call("turntable")["moving"], "opening the drive resumed the last velocity"
            time.sleep(0.02)
        tt.move_to(1.0, 5.0)  # and it still obeys commands
        tt.wait_until_stopped(10)
        assert abs(backdoor.call("turntable")["position_deg"] - 1.0) < 0.05
