import json
import sys
from pathlib import Path

from rishw.cli import main
from rishw.cli.run_cmd import Progress


def test_demo_measures_the_three_plans_on_the_emulated_chamber(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert str(out.resolve()) in printed.splitlines()[-1], "the folder is named at the end"
    rows = {r["plan"]: r for r in json.loads((out / "compare.json").read_text())}
    assert set(rows) == {"direct", "row-by-row", "flip-budget"}
    assert rows["direct"]["collapse_events"] >= 1, "direct switching: the beam collapses"
    assert rows["row-by-row"]["collapse_events"] == 0 and rows["flip-budget"]["collapse_events"] == 0
    for r in rows.values():
        assert r["ended"] == "done" and r["median_abs_error_db"] <= 1.0 and r["lost_samples"] == 0
        assert (Path(r["run"]) / "summary.json").exists() and (Path(r["run"]) / "run.h5").exists()
    assert (out / "compare.png").stat().st_size > 0
    assert "collapses" in printed, "the table is printed"




def test_the_live_display_is_drawn_on_stderr_never_into_the_summary_on_stdout(monkeypatch, capsys):
    """On a terminal, rich draws the live line; `rishw run --json > FILE` keeps stdout the
    summary's (rich's default console is stdout: its last frame ended up in the JSON)."""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    with Progress("t") as progress:
        progress.update(phase="measuring", angle_deg=1.0)
    out, err = capsys.readouterr()
    assert out == "" and "measuring" in err and "1.000 deg" in err
