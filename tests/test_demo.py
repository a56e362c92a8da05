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
    # what the runs left, read back by `rishw runs`
    runs = {Path(r["run"]).parent for r in rows.values()}
    assert len(runs) == 1
    assert main(["runs", "list", str(runs.pop())]) == 0
    listed = capsys.readouterr().out.splitlines()
    assert len(listed) == 3 and not any("UNFINISHED" in line or "DAMAGED" in line for line in listed), listed
    assert any(rows["direct"]["run"] in line and "ended done" in line for line in listed), listed
    assert main(["runs", "show", rows["direct"]["run"]]) == 0
    shown = capsys.readouterr().out
    assert shown.startswith("direct (angle sync, device timing): 1 of 1 steps switched") and "ended: done" in shown
    png = tmp_path / "again.png"
    assert main(["runs", "plot", rows["flip-budget"]["run"], "--out", str(png)]) == 0 and png.stat().st_size > 0


def test_the_presets_are_listed_and_each_is_a_plan_for_the_emulated_chamber(capsys):
    from rishw import config
    from rishw.session import load, presets

    assert main(["run", "--list"]) == 0
    listed = capsys.readouterr().out
    names = sorted(presets())
    assert names == ["paper-direct", "paper-flip-budget", "paper-row-by-row", "wide-flip-budget"]
    assert all(name in listed for name in names) and "wide-flip-budget     flip-budget  0 -> 30 deg at 10 deg/s" in listed
    surface = config.load(None).surface
    for name in names:
        spec = load(name)
        spec.check_motion(-180.0, 180.0, 30.0)  # the emulated turntable's limits (MotionLimits)
        plan = spec.build_plan(surface)
        assert len(plan.steps) >= 1 and plan.move.to_deg == spec.to_deg, name




def test_the_live_display_is_drawn_on_stderr_never_into_the_summary_on_stdout(monkeypatch, capsys):
    """On a terminal, rich draws the live line; `rishw run --json > FILE` keeps stdout the
    summary's (rich's default console is stdout: its last frame ended up in the JSON)."""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    with Progress("t") as progress:
        progress.update(phase="measuring", angle_deg=1.0)
    out, err = capsys.readouterr()
    assert out == "" and "measuring" in err and "1.000 deg" in err
