"""The tracking simulator: a plan run against a moving terminal, with and without transients.

The steady level comes from eq. 2 with the table in force; the transient level from the
weights of rishw.model.transients.SurfaceState at each instant. The trace holds a regular grid
of times plus, for every step, samples through its switching transition, so that no dip falls
between samples.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rishw.model import Link, Surface, direction
from rishw.model.transients import SurfaceState, TransientModel
from rishw.plans import Plan

TRACE_COLUMNS = "t_s,terminal_az_deg,level_db,level_dbm,step"


@dataclass
class Trace:
    t_s: np.ndarray
    az_deg: np.ndarray
    steady_db: np.ndarray
    level_db: np.ndarray  # with transients
    step: np.ndarray
    settled: np.ndarray  # True where no transient disturbs the surface
    dip_db: np.ndarray  # how far the transient level is below the steady one (0 when settled)


def sample_times(plan: Plan, duration_s: float, dt_s: float, model: TransientModel) -> np.ndarray:
    grid = np.arange(0.0, duration_s + dt_s / 2, dt_s)
    extra = [t + model.switch_time_s * np.linspace(0, 1, 9) for t in plan.times if plan.steps]
    times = np.concatenate([grid, *extra]) if extra else grid
    return np.unique(np.round(times[(times >= 0) & (times <= duration_s)], 12))


def run(surface: Surface, plan: Plan, dt_s: float = 5e-4, model: TransientModel | None = None) -> Trace:
    model = model or TransientModel()
    move = plan.move
    t = sample_times(plan, move.duration_s, dt_s, model)
    az = move.az_at(t)
    u = direction(az, move.el_deg)
    step = plan.step_index(t)
    tables = plan.tables()
    fields = surface.field(tables, u)  # (steps + 1, P)
    cols = np.arange(len(t))
    power = np.abs(fields[step + 1, cols]) ** 2
    # before and after each table change: the reference for a dip during a transition
    prev_power = np.abs(fields[np.maximum(step, 0), cols]) ** 2

    state = SurfaceState(surface.feed, surface.geometry.bits, plan.start_table, model)
    for s in plan.steps:
        state.switch(s.t_s, s.table)
    transient = power.copy()
    settled = state.settled_many(t)
    reference = power.copy()
    for i in np.flatnonzero(~settled):
        ti = t[i]
        transient[i] = np.abs(surface.field_of_weights(state.weights(ti), u[i:i + 1])[0]) ** 2
        if step[i] >= 0 and ti - plan.steps[step[i]].t_s < model.switch_time_s:
            reference[i] = min(power[i], prev_power[i])
    ref = surface.reference_power
    to_db = lambda p: 10 * np.log10(np.maximum(p, 1e-300) / ref)  # noqa: E731
    return Trace(t, az, to_db(power), to_db(transient), step, settled, np.maximum(to_db(reference) - to_db(transient), 0))


def summary(plan: Plan, trace: Trace, link_offset_db: float, model: TransientModel) -> dict:
    flips = plan.flips_per_step()
    return {
        "plan": plan.name,
        "steps": len(plan.steps),
        "max_flips_per_step": max(flips, default=0),
        "total_flips": int(sum(flips)),
        "worst_level_db": round(float(trace.steady_db.min()), 4),
        "mean_level_db": round(float(trace.steady_db.mean()), 4),
        "transient_worst_level_db": round(float(trace.level_db.min()), 4),
        "transient_max_dip_db": round(float(trace.dip_db.max()), 4),
        "final_level_db": round(float(trace.steady_db[-1]), 4),
        "worst_level_dbm": round(float(trace.steady_db.min() + link_offset_db), 4),
        "move": plan.move.to_json(),
        "transient": {"seed": model.seed, "switch_time_s": model.switch_time_s, "droop_per_flip": model.droop_per_flip,
                      "recovery_s": model.recovery_s, "margin_min": model.margin_min, "margin_max": model.margin_max,
                      "unbiased_amplitude": model.unbiased_amplitude},
    }


def write(out: Path, surface: Surface, link: Link, plan: Plan, trace: Trace, model: TransientModel) -> dict:
    """plan.json, trace.csv, summary.json and the figures, in `out`."""
    from rishw import plots

    out.mkdir(parents=True, exist_ok=True)
    offset = link.offset_db(surface)
    plan.save(out / "plan.json")
    with (out / "trace.csv").open("w") as fh:
        fh.write(TRACE_COLUMNS + "\n")
        for row in zip(trace.t_s, trace.az_deg, trace.level_db, trace.level_db + offset, trace.step):
            fh.write(f"{row[0]:.9f},{row[1]:.6f},{row[2]:.4f},{row[3]:.4f},{row[4]}\n")
    result = summary(plan, trace, offset, model)
    (out / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    switches = [s.t_s * 1e3 for s in plan.steps if not s.noop]
    plots.trace(trace.t_s * 1e3, {f"{plan.name} (transients)": trace.level_db, f"{plan.name} (steady)": trace.steady_db},
                switches, out / "trace.png", f"{plan.name}: terminal {plan.move.from_deg:g} -> {plan.move.to_deg:g} deg")
    pattern_evolution(surface, plan, out / "patterns.png")
    return result


def pattern_evolution(surface: Surface, plan: Plan, path: Path) -> Path:
    """Azimuth cuts after a few steps of the plan (the paper's Fig. 5)."""
    from rishw import plots

    tables = plan.tables()
    picks = sorted({0, *np.linspace(0, len(tables) - 1, 5).round().astype(int)})
    lo, hi = sorted((plan.move.from_deg, plan.move.to_deg))
    az = np.round(np.arange(lo - 30, hi + 30.001, 0.1), 10)
    curves = {("start" if i == 0 else f"after step {i - 1} ({plan.steps[i - 1].t_s * 1e3:.1f} ms)"):
              surface.level_db(tables[i], az, plan.move.el_deg) for i in picks}
    return plots.pattern_cuts(az, curves, path, f"{plan.name}: pattern as the plan proceeds")
