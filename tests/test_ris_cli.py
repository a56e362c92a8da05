"""`rishw ris` and `rishw emulate` as a chamber engineer uses them."""

import json
import signal
import subprocess
import sys

import numpy as np

from emulator_process import emulator
from rishw.cli import main
from rishw.drivers.ris import RisController


def test_ris_cli_info_write_read(capsys, tmp_path):
    with emulator() as (ep, _):
        port = ep["ris"]
        assert main(["ris", "--port", port, "info", "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert (info["rows"], info["cols"], info["bits"], info["port"]) == (16, 16, 1, port)
        assert main(["table", "--az", "10", "--json"]) == 0
        table_json = capsys.readouterr().out
        (tmp_path / "t.json").write_text(table_json)
        assert main(["ris", "--port", port, "write", "--table", str(tmp_path / "t.json")]) == 0
        assert "verified" in capsys.readouterr().out
        assert main(["ris", "--port", port, "read", "--json"]) == 0
        read = json.loads(capsys.readouterr().out)
        assert read["table"] == json.loads(table_json)["table"] and read["rows"] == 16
        assert main(["ris", "--port", port, "status", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["latches"] == 1
        (tmp_path / "small.json").write_text(json.dumps({"table": [[0, 1], [1, 0]]}))
        assert main(["ris", "--port", port, "write", "--table", str(tmp_path / "small.json")]) == 2
        assert "controller drives 16 x 16" in capsys.readouterr().err


def test_ris_status_says_never_before_the_first_latch(capsys):
    """last_latch_us is all ones until a latch (PROTOCOL.md): a person reads "never", JSON null."""
    with emulator() as (ep, _):
        assert main(["ris", "--port", ep["ris"], "status"]) == 0
        lines = dict(line.split(None, 1) for line in capsys.readouterr().out.splitlines())
        assert lines["last_latch_us"] == "never"
        assert main(["ris", "--port", ep["ris"], "status", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["last_latch_us"] is None


def test_ris_cli_errors(capsys):
    assert main(["ris", "info"]) == 2
    assert "no RIS controller: give --port URL" in capsys.readouterr().err
    assert main(["ris", "--port", "/dev/does-not-exist", "info"]) == 2
    err = capsys.readouterr().err
    assert "/dev/does-not-exist: cannot open the port" in err and "Traceback" not in err


def test_spy_url_dumps_traffic(tmp_path):
    with emulator() as (ep, _):
        dump = tmp_path / "traffic.txt"
        with RisController(f"spy://{ep['ris']}?file={dump}") as ris:
            ris.write_table(np.ones((16, 16), dtype=np.uint8))
        assert "TX" in dump.read_text() or "RX" in dump.read_text()


def test_emulate_stops_cleanly_on_signals(tmp_path):
    for sig in (signal.SIGTERM, signal.SIGINT):
        endpoints = tmp_path / f"ep{int(sig)}.json"
        proc = subprocess.Popen([sys.executable, "-m", "rishw", "emulate", "--endpoints", str(endpoints)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = json.loads(proc.stdout.readline())
        assert json.loads(endpoints.read_text()) == line
        assert {"ris", "backdoor"} <= set(line)
        proc.send_signal(sig)
        assert proc.wait(timeout=20) == 0
        assert not endpoints.exists()


def test_emulate_bad_config(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[ris_emulator]\nbaud = 7\n")
    result = subprocess.run([sys.executable, "-m", "rishw", "emulate", "--config", str(cfg)],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "[ris_emulator] baud: baud=7" in result.stderr
