"""The model from a shell: JSON shapes, text output, config and flag errors without tracebacks."""

import json
import subprocess
import sys

import numpy as np
import pytest

from rishw.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_table_json_shape(capsys):
    code, out, _ = run(capsys, "table", "--az", "10", "--json")
    data = json.loads(out)
    assert code == 0
    assert {k: data[k] for k in ("rows", "cols", "bits", "az_deg", "el_deg")} == \
        {"rows": 16, "cols": 16, "bits": 1, "az_deg": 10.0, "el_deg": 0.0}
    assert isinstance(data["phi0_rad"], float)
    table = np.array(data["table"])
    assert table.shape == (16, 16) and set(np.unique(table)) <= {0, 1}


def test_table_text_is_readable(capsys):
    code, out, _ = run(capsys, "table", "--az", "0", "--rows", "4", "--cols", "6", "--bits", "2")
    lines = [line for line in out.splitlines() if not line.startswith("#")]
    assert code == 0 and len(lines) == 4 and all(len(line.split()) == 7 for line in lines)


def test_feed_json(capsys):
    code, out, _ = run(capsys, "feed", "--json", "--feed", "uniform", "--rows", "3", "--cols", "2")
    data = json.loads(out)
    assert data["amplitude"] == [[1.0, 1.0]] * 3 and data["phase_rad"] == [[0.0, 0.0]] * 3


def test_pattern_json_and_table_roundtrip(capsys, tmp_path):
    _, table_out, _ = run(capsys, "table", "--az", "10", "--json")
    (tmp_path / "t.json").write_text(table_out)
    _, by_az, _ = run(capsys, "pattern", "--az", "10", "--from", "-30", "--to", "30", "--step", "0.5", "--json")
    _, by_file, _ = run(capsys, "pattern", "--table", str(tmp_path / "t.json"), "--from", "-30", "--to", "30",
                        "--step", "0.5", "--json")
    a, b = json.loads(by_az), json.loads(by_file)
    assert set(a) == {"az_deg", "el_deg", "level_db", "level_dbm"}
    assert len(a["az_deg"]) == 121 and a["az_deg"][0] == -30 and a["az_deg"][-1] == 30
    assert a == b
    peak = int(np.argmax(a["level_db"]))
    assert abs(a["az_deg"][peak] - 10) <= 0.5
    offsets = np.array(a["level_dbm"]) - np.array(a["level_db"])
    assert np.ptp(offsets) < 1e-3, "dBm is dB plus the link budget"

    csv = "\n".join(",".join(str(v) for v in row) for row in json.loads(table_out)["table"])
    (tmp_path / "t.csv").write_text(csv + "\n")
    _, by_csv, _ = run(capsys, "pattern", "--table", str(tmp_path / "t.csv"), "--from", "-30", "--to", "30",
                       "--step", "0.5", "--json")
    assert json.loads(by_csv) == a


def test_config_file_and_flag_override(capsys, tmp_path):
    cfg = tmp_path / "rig.toml"
    cfg.write_text('[surface]\nrows = 8\ncols = 8\nbits = 2\n[feed]\nkind = "uniform"\n')
    _, out, _ = run(capsys, "table", "--az", "5", "--json", "--config", str(cfg))
    assert json.loads(out)["rows"] == 8 and json.loads(out)["bits"] == 2
    _, out, _ = run(capsys, "table", "--az", "5", "--json", "--config", str(cfg), "--rows", "4")
    assert json.loads(out)["rows"] == 4


@pytest.mark.parametrize("toml, needle", [
    ('[surface]\nrows = 0\n', "[surface] rows: rows=0: must be a whole number"),
    ('[surface]\nrowz = 16\n', "unknown key 'rowz'; allowed: rows, cols"),
    ('[surfce]\nrows = 16\n', "unknown section [surfce]"),
    ('[surface]\nbits = 5\n', "[surface] bits: bits=5: must be 1, 2 or 3"),
    ('[feed]\nkind = "lens"\n', "'lens' is not a feed; allowed: horn, uniform, file"),
    ('[feed]\nkind = "file"\namplitude = "a.csv"\n', "missing: phase"),
    ('[feed]\nq = -1\n', "[feed] q: q=-1: must be from 0 to 50"),
    ('[link]\ndistance_m = "far"\n', "[link] distance_m: 'far' has the wrong type; give a number"),
    ('[surface\nrows = 16\n', "is not valid TOML"),
])
def test_bad_config_gets_a_clear_error(capsys, tmp_path, toml, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    code, out, err = run(capsys, "table", "--az", "0", "--config", str(cfg))
    assert code == 2 and out == ""
    assert needle in err and "Traceback" not in err
    assert "bad.toml" in err


@pytest.mark.parametrize("argv, needle", [
    (["table", "--az", "95"], "--az 95.0: must be an angle in degrees from -90 to 90"),
    (["table", "--az", "0", "--rows", "0"], "--rows: rows=0"),
    (["table", "--az", "0", "--freq", "1"], "--freq: freq_hz=1.0"),
    (["table", "--az", "0", "--spacing", "9"], "--spacing: spacing_wl=9.0"),
    (["table", "--az", "0", "--feed", "file:nope.csv,nope2.csv"], "nope.csv: cannot be read"),
    (["pattern", "--az", "0", "--step", "0"], "positive --step"),
    (["pattern", "--table", "/no/such/file.json"], "/no/such/file.json: cannot be read"),
    (["config-of-nothing"], None),
])
def test_bad_flags_get_a_clear_error(capsys, argv, needle):
    if needle is None:
        with pytest.raises(SystemExit):
            main(argv)
        return
    code, _, err = run(capsys, *argv)
    assert code == 2 and needle in err and "Traceback" not in err


def test_table_file_errors(capsys, tmp_path):
    (tmp_path / "garbage.json").write_text("{not json")
    (tmp_path / "states.csv").write_text("0,1\n2,0\n")
    code, _, err = run(capsys, "pattern", "--table", str(tmp_path / "garbage.json"))
    assert code == 2 and "garbage.json: is not a code table" in err
    code, _, err = run(capsys, "pattern", "--table", str(tmp_path / "states.csv"), "--rows", "2", "--cols", "2")
    assert code == 2 and "states outside 0..1" in err


def test_plots_are_written(capsys, tmp_path):
    for what, extra in (("feed", []), ("table", ["--az", "0", "--az", "10"]), ("pattern", ["--az", "10"])):
        out = tmp_path / f"{what}.png"
        assert main(["plot", what, "--out", str(out), *extra]) == 0
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["plot", "table", "--out", str(tmp_path / "x.png")]) == 2


def test_console_script_entry_point():
    result = subprocess.run([sys.executable, "-m", "rishw", "table", "--az", "3", "--json"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and json.loads(result.stdout)["az_deg"] == 3.0
