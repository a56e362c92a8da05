"""Every way a command can fail gives one line on stderr that says what to do, never a traceback."""

import errno
import importlib.metadata
import json
import os
import pathlib
import signal
import subprocess
import sys
import tempfile

import matplotlib.figure
import pytest
import structlog

from rishw import config
from rishw.cli import main
from rishw.emulators.motion import MotionLimits
from rishw.errors import ConfigError


def fails(capsys, *argv, code=2):
    """Run the command, expect it to fail with `code` and one line on stderr; return that line."""
    try:
        got = main(list(argv))
    except SystemExit as exc:  # argparse: a bad flag
        got = exc.code
    out, err = capsys.readouterr()
    assert got == code, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err.strip()


def no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "out/file")


# ---------------------------------------------------------------------------- output paths

def test_out_on_a_file_where_a_folder_is_expected(capsys, tmp_path):
    (tmp_path / "f").write_text("")
    assert "is a file, not a folder" in fails(capsys, "simulate", "--plan", "direct", "--out", str(tmp_path / "f"))
    assert "a part of the path is a file" in fails(capsys, "demo", "--out", str(tmp_path / "f" / "sub"))
    assert "is a file, not a folder" in fails(capsys, "plot", "feed", "--out", str(tmp_path / "f" / "x.png"))
    (tmp_path / "d.png").mkdir()
    assert "is a folder; give a file name" in fails(capsys, "plot", "feed", "--out", str(tmp_path / "d.png"))


@pytest.mark.parametrize("name, needle", [("x.jpgg", "unknown image type .jpgg"), ("x", "no image type")])
def test_plot_needs_an_image_type_it_can_write(capsys, tmp_path, name, needle):
    """No silent coercion: without a type matplotlib would write x.png while we print x."""
    line = fails(capsys, "plot", "feed", "--out", str(tmp_path / name))
    assert needle in line and ".png" in line
    assert list(tmp_path.iterdir()) == []


def test_out_in_an_unwritable_folder(capsys, tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    if os.geteuid() == 0:  # root may write anywhere: let the check see what a user's would
        monkeypatch.setattr(os, "access", lambda path, mode: False)
    assert "not writable" in fails(capsys, "simulate", "--plan", "direct", "--out", str(locked))
    assert "not writable" in fails(capsys, "plot", "feed", "--out", str(locked / "x.png"))
    assert "not writable" in fails(capsys, "emulate", "--endpoints", str(locked / "ep.json"))


def test_full_disk_while_simulating_or_plotting(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(pathlib.Path, "write_text", no_space)
    line = fails(capsys, "simulate", "--plan", "direct", "--dt", "0.01", "--out", str(tmp_path / "run"))
    assert line.startswith("rishw simulate: error: --out") and "No space left on device" in line
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", no_space)
    line = fails(capsys, "plot", "feed", "--out", str(tmp_path / "feed.png"))
    assert "--out" in line and "No space left on device; free some space" in line


def test_full_disk_behind_stdout():
    with open("/dev/full", "w") as full:
        result = subprocess.run([sys.executable, "-m", "rishw", "table", "--az", "0", "--json"], stdout=full,
                                stderr=subprocess.PIPE, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["rishw table: error: No space left on device; "
                                                  "free some space or write elsewhere"]


# ---------------------------------------------------------------------------- emulate --endpoints

def test_emulate_endpoints_in_a_missing_folder_fails_before_the_chamber(tmp_path):
    runtime = tmp_path / "runtime"
    runtime.mkdir()
    result = subprocess.run([sys.executable, "-m", "rishw", "emulate", "--endpoints", str(tmp_path / "no" / "ep.json")],
                            capture_output=True, text=True, timeout=60, env={**os.environ, "TMPDIR": str(runtime)})
    assert result.returncode == 2 and result.stdout == ""
    assert len(result.stderr.strip().splitlines()) == 1
    assert "--endpoints" in result.stderr and "does not exist" in result.stderr
    assert list(runtime.iterdir()) == [], "no rishw-emu-* folder left behind"


def test_emulate_leaves_no_runtime_folder_when_the_chamber_cannot_be_built(capsys, tmp_path, monkeypatch):
    runtime = tmp_path / "runtime"
    runtime.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(runtime))
    (tmp_path / "c.toml").write_text("[turntable_emulator]\nsoft_max_deg = 190\n")
    line = fails(capsys, "--quiet", "emulate", "--config", str(tmp_path / "c.toml"))
    assert "[turntable_emulator] soft_max_deg: limits: need" in line
    assert list(runtime.iterdir()) == []


def test_emulate_stops_the_chamber_when_endpoints_cannot_be_written(capsys, tmp_path, monkeypatch):
    runtime = tmp_path / "runtime"
    runtime.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(runtime))
    monkeypatch.setattr(pathlib.Path, "write_text", no_space)
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    line = fails(capsys, "--quiet", "emulate", "--endpoints", str(tmp_path / "ep.json"))
    assert "--endpoints" in line and "No space left on device" in line
    assert list(runtime.iterdir()) == [], "the chamber was stopped and its runtime folder removed"
    assert list(tmp_path.iterdir()) == [runtime], "no endpoints file, no .tmp"
    assert {sig: signal.getsignal(sig) for sig in before} == before


# ---------------------------------------------------------------------------- table files

@pytest.mark.parametrize("name, text, needle", [
    ("ragged.csv", "0,1,0\n1,0\n", "rows of different lengths: row 0 has 3 states, row 1 has 2"),
    ("ragged.json", '{"table": [[0, 1], [1]]}', "rows of different lengths"),
    ("words.csv", "0,1\n1,x\n", "line 2 holds something other than whole numbers"),
    ("empty.csv", "# nothing\n", "not a list of rows"),
    ("rows.json", json.dumps({"rows": 3, "cols": 2, "table": [[0, 1], [1, 0]]}), "says rows 3 but its table has 2"),
    ("bits.json", json.dumps({"rows": 16, "cols": 16, "bits": 2, "table": [[0] * 16] * 16}),
     "was made for bits 2, the surface has 1"),
    ("size.json", json.dumps({"rows": 2, "cols": 2, "table": [[0, 1], [1, 0]]}),
     "was made for rows 2, the surface has 16"),
])
def test_bad_table_files(capsys, tmp_path, name, text, needle):
    (tmp_path / name).write_text(text)
    line = fails(capsys, "pattern", "--table", str(tmp_path / name))
    assert needle in line and name in line
    assert "inhomogeneous" not in line and "invalid literal" not in line, "numpy's and Python's words stay inside"


def test_table_file_for_this_surface_is_accepted(capsys, tmp_path):
    (tmp_path / "t.json").write_text(json.dumps({"rows": 2, "cols": 2, "bits": 1, "table": [[0, 1], [1, 0]]}))
    assert main(["pattern", "--table", str(tmp_path / "t.json"), "--rows", "2", "--cols", "2", "--json"]) == 0


# ---------------------------------------------------------------------------- non-finite numbers

@pytest.mark.parametrize("argv", [
    ["table", "--az", "0", "--phi0", "nan"],
    ["table", "--az", "0", "--phi0", "inf"],
    ["table", "--az=-inf"],
    ["table", "--az", "0", "--freq", "nan"],
    ["table", "--az", "0", "--spacing", "inf"],
    ["pattern", "--az", "0", "--step", "nan"],
    ["simulate", "--duration", "inf", "--out", "x"],
    ["simulate", "--dt", "nan", "--out", "x"],
    ["turntable", "--serial", "loop://", "move", "--to", "nan"],
])
def test_non_finite_numbers_are_refused(capsys, argv):
    line = fails(capsys, *argv)
    assert "is not a finite number" in line and "--help" in line


# ---------------------------------------------------------------------------- simulate options

@pytest.mark.parametrize("argv, needle", [
    (["--plan", "direct", "--steps", "16"], "--steps applies to --plan row-by-row and flip-budget"),
    (["--plan", "row-by-row", "--flips", "8"], "--flips applies to --plan flip-budget, not to --plan row-by-row"),
    (["--plan", "direct", "--max-simultaneous", "4"], "--max-simultaneous applies to --plan flip-budget"),
    (["--plan", "flip-budget", "--order", "bottom-up"], "--order applies to --plan row-by-row"),
    (["--plan", "row-by-row", "--switch-at", "0.5"], "--switch-at applies to --plan direct"),
    (["--plan", "direct", "--compare"], "not allowed with argument --plan"),
])
def test_simulate_refuses_options_its_plan_ignores(capsys, tmp_path, argv, needle):
    assert needle in fails(capsys, "simulate", *argv, "--out", str(tmp_path / "x"))
    assert not (tmp_path / "x").exists(), "refused before any work"


# ---------------------------------------------------------------------------- --version, --quiet

def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"rishw {importlib.metadata.version('rishw')}"


def test_quiet_logs_only_warnings_and_errors(capsys):
    assert main(["--quiet", "table", "--az", "0"]) == 0
    capsys.readouterr()
    structlog.get_logger("test").info("an info line")
    structlog.get_logger("test").warning("a warning line")
    err = capsys.readouterr().err
    assert "a warning line" in err and "an info line" not in err


# ---------------------------------------------------------------------------- config sections as a whole

def test_config_section_is_validated_as_a_whole(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[transient]\nmargin_min = 1.5\nmargin_max = 2.0\n")
    assert main(["table", "--az", "0", "--config", str(cfg)]) == 0
    capsys.readouterr()
    cfg.write_text("[transient]\nmargin_min = 1.5\n")
    line = fails(capsys, "table", "--az", "0", "--config", str(cfg))
    assert "[transient] margin_min: margin_max=1.0: must be >= margin_min (1.5)" in line
    cfg.write_text("[transient]\nmargin_min = 3\nmargin_max = 2\n")
    assert "[transient] margin_min, margin_max: margin_max=2" in fails(capsys, "table", "--az", "0", "--config",
                                                                       str(cfg))


def test_limits_that_depend_on_each_other():
    where = "config file c [turntable_emulator] "
    values = {"soft_max_deg": 190, "hard_max_deg": 200}
    limits = config.build(MotionLimits, values, {k: where + k for k in values})
    assert (limits.soft_max_deg, limits.hard_max_deg) == (190, 200)
    with pytest.raises(ConfigError, match=r"^config file c \[turntable_emulator\] soft_max_deg: limits: need"):
        config.build(MotionLimits, {"soft_max_deg": 190}, {"soft_max_deg": where + "soft_max_deg"})


def test_a_value_of_the_wrong_type_is_named(capsys, tmp_path):
    with pytest.raises(ConfigError, match=r"^--x: 'far' has the wrong type; give a number$"):
        config.build(MotionLimits, {"soft_max_deg": "far", "hard_max_deg": 200}, {"soft_max_deg": "--x",
                                                                                   "hard_max_deg": "--y"})
    cfg = tmp_path / "c.toml"
    cfg.write_text('[feed]\nq = "six"\n')
    assert "[feed] q: 'six' has the wrong type; give a number" in fails(capsys, "table", "--az", "0", "--config",
                                                                         str(cfg))


# ---------------------------------------------------------------------------- the backstop

def test_an_unexpected_os_error_names_its_path(capsys, monkeypatch):
    def denied(args):
        raise PermissionError(errno.EACCES, "Permission denied", "/some/file")

    monkeypatch.setattr("rishw.cli.surface_cmds.cmd_feed", denied)
    assert fails(capsys, "feed") == "rishw feed: error: /some/file: Permission denied; check the permissions " \
                                    "or write elsewhere"


def test_a_bug_is_one_line_and_the_traceback_only_on_request(capsys, monkeypatch):
    def bug(args):
        raise RuntimeError("something\nbroke")

    monkeypatch.setattr("rishw.cli.surface_cmds.cmd_feed", bug)
    monkeypatch.delenv("RISHW_DEBUG", raising=False)
    assert fails(capsys, "feed", code=1) == ("rishw feed: internal error: RuntimeError: something broke "
                                             "(set RISHW_DEBUG=1 for the traceback)")
    monkeypatch.setenv("RISHW_DEBUG", "1")
    assert main(["feed"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().endswith("(set RISHW_DEBUG=1 for the traceback)")


# ---------------------------------------------------------------------------- session files
@pytest.mark.parametrize("text, needle", [
    ('plan = "row-by-row"\nspeeed_deg_s = 10\n', "unknown key 'speeed_deg_s'"),
    ('plan = "zigzag"\n', "session plan = 'zigzag'"),
    ('speed_deg_s = 0\n', "session speed_deg_s = 0: must be > 0"),
    ('from_deg = 10\nto_deg = 5\n', "must be above from_deg"),
    ('steps = 2.5\n', "session steps = 2.5: must be a whole number"),
    ('timing = "soon"\n', "session timing = 'soon'"),
    ('plan = "row-by-row"\nswitch_deg = 5\n', "only the direct plan has one switch"),
    ('plan = [1, 2\n', "not valid TOML"),
    ('name = 5\n', "give a name (in quotes)"),
    ('preroll_deg = 0\n', "session preroll_deg = 0: give a run-up"),
    ('speed_deg_s = 0.0001\n', "session speed_deg_s = 0.0001: the move from 0 to 10 deg would take 1e+05 s"),
    ('plan = "direct"\nsteps = 8\n', "steps = 8: the direct plan has none"),
    ('plan = "row-by-row"\nflips = 8\n', "flips = 8: the row-by-row plan has none"),
    ('clock_history_s = 120\n', "session clock_history_s = 120: must be from 0 to 55"),
    ('timing = "device"\nclock_history_s = 1\n', "session clock_history_s = 1: device timing books in the controller"),
])
def test_bad_session_files_name_the_key_and_nothing_moves(capsys, tmp_path, text, needle):
    session = tmp_path / "bad.toml"
    session.write_text(text)
    assert needle in fails(capsys, "run", str(session), "--emulated", "--out", str(tmp_path / "runs"))
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


@pytest.mark.parametrize("plan", ["direct", "direct-tracking", "row-by-row", "flip-budget"])
def test_a_runs_resolved_session_reads_back_as_it_was(plan):
    """session.toml (and the daemon's queue) hold what the run used: read back, it is accepted
    and the same (the keys its plan has none of are left out, not refused)."""
    import tomllib

    from rishw.session.spec import SessionSpec, from_dict

    spec = SessionSpec(plan=plan, switch_deg=4.0 if plan == "direct" else None, timing="host")
    assert from_dict(tomllib.loads(spec.to_toml()), "session.toml") == spec


def test_a_session_beyond_the_soft_limits_is_refused_once_the_chamber_is_known(capsys, tmp_path):
    session = tmp_path / "far.toml"
    session.write_text("from_deg = 170\nto_deg = 179.5\n")
    assert main(["run", str(session), "--emulated", "--out", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err.strip().splitlines()  # the chamber's log lines, then the one error line
    assert "to_deg + postroll_deg = 180.5 deg is outside the turntable's soft limits" in err[-1], err


def test_a_daemon_given_both_a_config_and_emulated_says_so_and_leaves_no_socket(capsys, tmp_path):
    sock = tmp_path / "d.sock"
    assert "not both" in fails(capsys, "daemon", "--config", "/dev/null", "--emulated", "--socket", str(sock))
    assert "or --emulated" in fails(capsys, "daemon", "--socket", str(sock))
    assert not sock.exists()


def test_runs_of_a_missing_folder_or_with_a_damaged_summary(capsys, tmp_path):
    assert "no such folder" in fails(capsys, "runs", "list", str(tmp_path / "nothing"))
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "events.jsonl").write_text("")
    (tmp_path / "a" / "summary.json").write_text("{bad")
    assert "summary.json: damaged, not JSON" in fails(capsys, "runs", "show", str(tmp_path / "a"))
    assert main(["runs", "list", str(tmp_path)]) == 0, "one damaged run does not end the list"
    assert "DAMAGED summary.json" in capsys.readouterr().out


def test_run_needs_a_session_and_a_chamber(capsys, tmp_path):
    assert "give a SESSION" in fails(capsys, "run")
    assert "no such file and no such preset" in fails(capsys, "run", "paper-nothing")
    assert "no [ris] section" in fails(capsys, "run", "paper-direct", "--out", str(tmp_path / "runs"))


@pytest.mark.parametrize("files, needle", [
    ({"summary.json": "[]"}, "summary.json: damaged, not a JSON object"),
    ({"summary.json": "{}"}, "summary.json: damaged or of another version: it lacks 'plan'"),
    ({"summary.json": '{"plan": 5}'}, "summary.json: damaged or of another version: it has '5' for 'plan'"),
    ({"samples.jsonl": '{"t_ns": 1, "dbm": "x", "angle_deg": null, "sim_dbm": null}\n'},
     "samples.jsonl line 1: damaged or of another version: it has 'x' for 'dbm'"),
    ({"steps.jsonl": '{"index": 0, "latched_ns": 1.5, "angle_at_switch_deg": null}\n'},
     "steps.jsonl line 1: damaged or of another version: it has '1.5' for 'latched_ns'"),
    ({"events.jsonl": '5\n{"event": "run ended"}\n'}, "events.jsonl line 1: damaged, not a JSON object"),
    ({"events.jsonl": '{"a": 1}\n{bad\n{"b": 2}\n'}, "events.jsonl line 2: damaged, not JSON"),
    ({"events.jsonl": b"\xff\xfe"}, "events.jsonl: damaged, not UTF-8"),
    ({"readings.jsonl": '{"x": 1}\n'}, "readings.jsonl line 1: damaged or of another version: it lacks 'dbm'"),
])
def test_a_run_whose_files_are_damaged_is_said_in_one_line(capsys, tmp_path, files, needle):
    run = tmp_path / "a"
    run.mkdir()
    (run / "events.jsonl").write_text("")
    for name, text in files.items():
        (run / name).write_bytes(text if isinstance(text, bytes) else text.encode())
    assert needle in fails(capsys, "runs", "show", str(run))


@pytest.mark.parametrize("toml, needle", [
    ("[surface]\nbits = 1.0\n", "[surface] bits: 1.0 has the wrong type; give a whole number"),
    ("[surface]\nbits = true\n", "[surface] bits: True has the wrong type; give a whole number"),
    ('[transient]\nenabled = "false"\n', "[transient] enabled: 'false' has the wrong type; give true or false"),
    ('[feed]\nkind = "file"\namplitude = 5\nphase = "p.csv"\n', "[feed] amplitude: 5: give the file's path"),
])
def test_a_config_value_of_another_type_is_refused_not_coerced(capsys, tmp_path, toml, needle):
    (tmp_path / "c.toml").write_text(toml)
    assert needle in fails(capsys, "table", "--az", "10", "--config", str(tmp_path / "c.toml"))


@pytest.mark.parametrize("argv, needle", [
    (["ris", "--port", "/dev/null", "--baud", "0", "info"], "RIS baud rate 0: give a whole number"),
    (["ris", "--port", "/dev/null", "--baud", "99999999999999999999", "info"], "RIS baud rate 9999"),
    (["turntable", "--serial", "/dev/null", "--baud", "99999999999999999999", "status"], "baud=9999"),
    (["powermeter", "--resource", "TCPIP::nohost.invalid::5025::SOCKET", "idn"], "cannot open it (could not connect"),
    (["powermeter", "--resource", "GPIB0::12::INSTR", "idn"], "GPIB0::12::INSTR: cannot open it"),  # was two lines
    (["--bogus"], "rishw: error: unrecognized arguments: --bogus"),  # was "required: COMMAND"
    (["ris", "--bogus"], "rishw: error: unrecognized arguments: --bogus"),  # was "required: ACTION"
    ([], "rishw: error: COMMAND missing; give one of table, feed,"),
    (["runs"], "rishw runs: error: ACTION missing; give one of list, show, plot"),
    (["ris", "--port", "socket://127.0.0.1:99999", "info"], "give socket://HOST:PORT, the port from 1 to 65535"),
    (["turntable", "--can", "/dev/null", "--baud", "9600", "status"], "--baud: not for a CAN drive"),
    (["turntable", "--serial", "/dev/null", "--bitrate", "250000", "status"], "--bitrate: not for a positioner"),
    (["powermeter", "--resource", "TCPIP::127.0.0.1::9::SOCKET", "--freq", "0", "read"], "--freq 0: give"),
    (["table", "--az", "10", "--phi0", "1e20"], "--phi0 1e+20: give a reference phase in radians"),
    (["pattern", "--az", "10", "--from", "10", "--to", "10"], "need --from < --to"),
    (["pattern", "--az", "10", "--step", "1e300"], "no larger than the cut"),
    (["runs", "list", ""], "root is empty; give a value"),
    (["simulate", "--plan", "direct", "--out", ""], "out is empty; give a value"),
])
def test_bad_instrument_settings_and_empty_values_are_one_line(capsys, argv, needle):
    assert needle in fails(capsys, *argv)


@pytest.mark.parametrize("argv", [["--plan", "flip-budget", "--steps", "0"], ["--compare", "--steps", "17"],
                                  ["--plan", "flip-budget", "--seed=-1"]])
def test_a_refused_simulation_leaves_no_folder(capsys, tmp_path, argv):
    """--steps 0 was 16 steps; --compare wrote the plans before the refused one."""
    fails(capsys, "simulate", *argv, "--out", str(tmp_path / "s"))
    assert not (tmp_path / "s").exists()


def test_ris_settings_of_the_wrong_kind_are_refused_by_the_driver():
    from rishw.drivers.ris import RisController, RisError
    from rishw.session.instruments import make_ris
    with pytest.raises(ConfigError, match=r"\[ris\] retries = 2.5: must be a whole number"):
        make_ris({"port": "/dev/null", "retries": 2.5})
    for kwargs, needle in (({"retries": True}, "RIS retries True"), ({"timeout_s": float("inf")}, "RIS timeout_s inf")):
        with pytest.raises(RisError, match=needle):
            RisController("/dev/null", 115200, **kwargs)


def test_a_feed_file_that_is_complex_or_empty_is_one_line(capsys, tmp_path):
    import numpy as np
    np.save(tmp_path / "c.npy", np.ones((16, 16)) * (1 + 1j))
    np.savetxt(tmp_path / "ok.csv", np.zeros((16, 16)), delimiter=",")
    (tmp_path / "empty.csv").write_text("")
    assert "complex values" in fails(capsys, "feed", "--feed", f"file:{tmp_path / 'c.npy'},{tmp_path / 'ok.csv'}")
    assert "empty.csv: cannot be read" in fails(capsys, "feed", "--feed",
                                                f"file:{tmp_path / 'empty.csv'},{tmp_path / 'ok.csv'}")


def test_a_negative_number_in_exponent_form_is_a_value(capsys):
    """argparse took `--az -1.5e1` for an option, and --az for a flag without its value."""
    assert main(["table", "--az", "-1.5e1", "--json"]) == 0
    exponent = capsys.readouterr().out
    assert main(["table", "--az", "-15", "--json"]) == 0
    assert exponent == capsys.readouterr().out


def test_a_visa_backend_that_is_not_installed_is_named():
    from rishw.drivers.powermeter import PowerMeter, PowerMeterError
    with pytest.raises(PowerMeterError, match=r"cannot load the VISA backend '@nonexistent' \(.*\); install it"):
        PowerMeter("TCPIP::127.0.0.1::9::SOCKET", backend="@nonexistent").open()
