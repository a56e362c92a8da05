"""rishw simulate: what the paper claims, and what we claim beyond it, from the physics."""

import csv
import json

import numpy as np
import pytest

from rishw.cli import main
from rishw.model import Surface
from rishw.model.transients import SurfaceState, TransientModel
from rishw.plans import Plan


def simulate(tmp_path, *argv):
    out = tmp_path / "run"
    assert main(["simulate", *argv, "--out", str(out)]) == 0
    return out


def read_trace(path):
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}, list(rows[0])


@pytest.fixture(scope="module")
def compare10(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp10")
    assert main(["simulate", "--compare", "--from", "0", "--to", "10", "--duration", "1", "--out", str(out)]) == 0
    return out


def summary(folder):
    return json.loads((folder / "summary.json").read_text())


def test_files_and_columns(compare10):
    for name in ("direct", "row-by-row", "flip-budget"):
        folder = compare10 / name
        for f in ("plan.json", "trace.csv", "summary.json", "trace.png", "patterns.png"):
            assert (folder / f).stat().st_size > 0, f
        trace, columns = read_trace(folder / "trace.csv")
        assert columns == ["t_s", "terminal_az_deg", "level_db", "level_dbm", "step"]
        assert trace["t_s"][0] == 0 and trace["t_s"][-1] == pytest.approx(1.0)
        assert np.all(np.diff(trace["t_s"]) > 0)
        assert trace["terminal_az_deg"][0] == 0 and trace["terminal_az_deg"][-1] == pytest.approx(10.0)
        assert trace["step"][0] == -1 or name == "flip-budget"
        s = summary(folder)
        assert {"plan", "steps", "max_flips_per_step", "worst_level_db", "mean_level_db",
                "transient_worst_level_db"} <= set(s) and s["plan"] == name
        plan = json.loads((folder / "plan.json").read_text())
        assert plan["plan"] == name and len(plan["steps"]) == s["steps"]
        assert {"t_s", "table", "flips"} <= set(plan["steps"][0])
    assert (compare10 / "compare.png").exists() and (compare10 / "compare.csv").read_text().startswith("plan,")


def test_direct_collapses_row_by_row_does_not(compare10):
    direct, rbr = summary(compare10 / "direct"), summary(compare10 / "row-by-row")
    assert direct["transient_max_dip_db"] >= 15.0
    assert direct["transient_worst_level_db"] < direct["worst_level_db"] - 15.0
    trace, _ = read_trace(compare10 / "direct" / "trace.csv")
    worst_t = trace["t_s"][np.argmin(trace["level_db"])]
    assert 0.5 <= worst_t <= 0.505, "the collapse is at the switch instant"
    assert rbr["transient_max_dip_db"] < 1.0
    assert rbr["transient_worst_level_db"] == pytest.approx(rbr["worst_level_db"], abs=1.0)
    assert rbr["max_flips_per_step"] <= 16 and rbr["steps"] == 16


def test_flip_budget_beats_the_paper_on_small_moves(compare10):
    fb = summary(compare10 / "flip-budget")
    assert fb["worst_level_db"] >= -1.0 and fb["max_flips_per_step"] <= 16
    assert fb["transient_max_dip_db"] < 1.0
    assert fb["worst_level_db"] > summary(compare10 / "row-by-row")["worst_level_db"] + 2
    assert fb["worst_level_db"] > summary(compare10 / "direct")["worst_level_db"] + 2


def test_large_move_flip_budget_32(tmp_path):
    out = tmp_path / "cmp30"
    assert main(["simulate", "--compare", "--from", "0", "--to", "30", "--duration", "3", "--flips", "32",
                 "--out", str(out)]) == 0
    fb, rbr, direct = (summary(out / n) for n in ("flip-budget", "row-by-row", "direct"))
    assert fb["worst_level_db"] >= -3.5 and fb["max_flips_per_step"] <= 32
    assert rbr["worst_level_db"] < -10, "the paper's own caveat: two beams, the terminal falls between them"
    assert direct["worst_level_db"] < -10


def test_trace_reproduced_from_plan_json(compare10):
    surface = Surface()
    for name in ("direct", "row-by-row", "flip-budget"):
        plan = Plan.load(compare10 / name / "plan.json")
        trace, _ = read_trace(compare10 / name / "trace.csv")
        state = SurfaceState(surface.feed, 1, plan.start_table, TransientModel())
        for s in plan.steps:
            state.switch(s.t_s, s.table)
        tables = plan.tables()
        outside = np.array([state.settled(t) for t in trace["t_s"]])
        assert outside.sum() > 0.9 * len(outside)
        steps = trace["step"].astype(int)
        np.testing.assert_array_equal(steps, plan.step_index(trace["t_s"]))
        recomputed = np.array([float(surface.level_db(tables[k + 1], az))
                               for k, az in zip(steps[outside], trace["terminal_az_deg"][outside])])
        np.testing.assert_allclose(recomputed, trace["level_db"][outside], atol=0.01)


def test_seed_changes_only_transients(tmp_path):
    a = summary(simulate(tmp_path / "a", "--plan", "direct", "--seed", "1"))
    b = summary(simulate(tmp_path / "b", "--plan", "direct", "--seed", "2"))
    again = summary(simulate(tmp_path / "c", "--plan", "direct", "--seed", "1"))
    assert a == again
    assert a["worst_level_db"] == b["worst_level_db"] and a["transient_worst_level_db"] != b["transient_worst_level_db"]


def test_simulate_errors(capsys, tmp_path):
    for argv, needle in ((["--to", "100"], "to_deg=100"), (["--duration", "0"], "duration_s=0"),
                         (["--dt", "0"], "--dt 0"), (["--plan", "row-by-row", "--steps", "40"], "1 to 16 steps"),
                         (["--plan", "flip-budget", "--flips", "0"], "flip budget K")):
        assert main(["simulate", *argv, "--out", str(tmp_path / "x")]) == 2
        assert needle in capsys.readouterr().err


def test_transient_config_section(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[transient]\nenabled = false\n")
    s = summary(simulate(tmp_path, "--plan", "direct", "--config", str(cfg)))
    assert s["transient_max_dip_db"] == 0.0
    cfg.write_text("[transient]\nrecovery_s = -1\n")
    assert main(["simulate", "--plan", "direct", "--config", str(cfg), "--out", str(tmp_path / "y")]) == 2
    assert "[transient] recovery_s" in capsys.readouterr().err
