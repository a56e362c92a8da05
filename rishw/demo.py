"""The main job for a fresh clone: the paper's experiment, measured on the emulated chamber.

Direct, row-by-row and flip-budget switching, each a measured run (`rishw run paper-PLAN
--emulated`: the turntable turns 0 -> 10 deg at 10 deg/s, the RIS steps on its timed latches,
the power meter logs the level), one run directory each; then the comparison of the three,
measured against simulated, as a figure, a JSON file and a table. The simulation figures of
earlier versions stay one command away: `rishw simulate --compare`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rishw import interrupts, session
from rishw.store import read_run

PRESETS = ("paper-direct", "paper-row-by-row", "paper-flip-budget")
COLUMNS = ("plan", "steps", "collapse_events", "worst_level_db", "median_abs_error_db", "angle_error_p99_mdeg",
           "latch_error_p99_us", "samples", "lost_samples", "ended")


def run(cfg, out: Path, log=print, progress=None, emulator_args: tuple[str, ...] = ()) -> list[dict]:
    rows, curves = [], {}
    with session.chamber(cfg, emulated=True, emulator_args=emulator_args) as (inst, sections, _):
        for name in PRESETS:
            result = session.run(session.load(name), cfg, inst, out / "runs", sections, progress)
            s = result.summary
            rows.append({"plan": s["plan"], "steps": s["steps"], "collapse_events": s["collapse_events"],
                         "worst_level_db": s["worst_level_db"], "median_abs_error_db": s["median_abs_error_db"],
                         "angle_error_p99_mdeg": _p99(s["angle_error_deg"], 1e3),
                         "latch_error_p99_us": _p99(s["latch_error_us"]), "samples": s["samples"],
                         "lost_samples": s["lost_samples"], "ended": s["ended"], "run": str(result.path)})
            curves[s["plan"]] = _curve(result.path, cfg.link.offset_db(cfg.surface))
            log(f"{s['plan']:12s} done: {s['collapse_events']} collapse event(s), worst {s['worst_level_db']:.2f} dB")
    with interrupts.stopping("writing the comparison (the runs are complete, the turntable stopped)"):
        (out / "compare.json").write_text(json.dumps(rows, indent=2) + "\n")
        _figure(curves, out / "compare.png")
        log(table(rows))
    return rows


def table(rows: list[dict]) -> str:
    head = f"{'plan':12s} {'steps':>5s} {'collapses':>9s} {'worst dB':>9s} {'|meas-sim| dB':>13s} " \
           f"{'angle err p99':>13s} {'latch err p99':>13s} {'samples':>7s} {'lost':>4s}"
    lines = [head]
    for r in rows:
        lines.append(f"{r['plan']:12s} {r['steps']:5d} {r['collapse_events']:9d} {_f(r['worst_level_db'], 9, 2)} "
                     f"{_f(r['median_abs_error_db'], 13, 2)} {_f(r['angle_error_p99_mdeg'], 9, 1)} mdeg "
                     f"{_f(r['latch_error_p99_us'], 10, 1)} us {r['samples']:7d} {r['lost_samples']:4d}")
    return "\n".join(lines)


def _curve(path: Path, offset_db: float) -> dict:
    samples = read_run(path)["streams"]["samples"]
    angle = np.array([np.nan if s["angle_deg"] is None else s["angle_deg"] for s in samples])
    measured = np.array([s["dbm"] for s in samples]) - offset_db
    simulated = np.array([np.nan if s["sim_dbm"] is None else s["sim_dbm"] for s in samples]) - offset_db
    return {"angle_deg": angle, "measured_db": measured, "simulated_db": simulated}


def _figure(curves: dict, path: Path) -> Path:
    from rishw.plots import _save, plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for i, (plan, c) in enumerate(curves.items()):
        color = f"C{i}"
        ax.plot(c["angle_deg"], c["measured_db"], color=color, lw=0.8, label=f"{plan}, measured")
        ax.plot(c["angle_deg"], c["simulated_db"], color=color, lw=0.8, ls="--", alpha=0.7,
                label=f"{plan}, simulated (steady)")
    ax.set_xlabel("turntable angle (deg)")
    ax.set_ylabel("level toward the terminal (dB re broadside peak)")
    ax.set_title("the paper's experiment on the emulated chamber: 0 -> 10 deg at 10 deg/s")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    return _save(fig, path)


def _p99(d: dict | None, scale: float = 1.0) -> float | None:
    return None if not d else d["p99"] * scale


def _f(x, width: int, digits: int) -> str:
    return f"{'n/a':>{width}s}" if x is None else f"{x:{width}.{digits}f}"
