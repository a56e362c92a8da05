"""What a run shows: per-sample angle, active step and simulated level; the summary; figures.

The simulated level of a sample is the model's steady level (eq. 2 and the link budget, no
switching transients) of the table active at that instant toward the terminal at that
instant's angle. A collapse event is a stretch of samples more than COLLAPSE_DB below it: the
beam lost for an instant, as direct switching does.
"""

from __future__ import annotations

import numpy as np

COLLAPSE_DB = 10.0


def percentiles(values) -> dict | None:
    values = np.abs(np.asarray([v for v in values if v is not None], dtype=float))
    if not len(values):
        return None
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)),
            "max": float(values.max())}


def angles_at(t_ns: np.ndarray, position: list[dict]) -> np.ndarray:
    """The turntable angle at each instant, interpolated in its timestamped stream."""
    if len(position) < 2:
        return np.full(len(t_ns), np.nan)
    pt = np.array([p["t_ns"] for p in position], dtype=float)
    pa = np.array([p["angle_deg"] for p in position], dtype=float)
    order = np.argsort(pt)
    return np.interp(np.asarray(t_ns, dtype=float), pt[order], pa[order], left=np.nan, right=np.nan)


def angles_at_switches(t_ns, position: list[dict], half_window_s: float = 0.1) -> list[float | None]:
    """The turntable angle at each switch, from a robust line through the positions within
    half_window_s of it: one misstamped sample next to the switch must not decide its angle."""
    from rishw.session.angle_fit import robust_line

    pt = np.array([p["t_ns"] for p in position], dtype=np.int64)
    pa = np.array([p["angle_deg"] for p in position], dtype=float)
    out = []
    for t in t_ns:
        near = np.abs(pt - t) <= half_window_s * 1e9
        line = robust_line(pt[near], pa[near], int(t)) if near.sum() >= 5 else None
        out.append(None if line is None else line.angle_deg)
    return out


def active_steps(t_ns: np.ndarray, steps: list[dict]) -> np.ndarray:
    """Index of the last step latched at each instant (-1: the start table)."""
    latched = [(s["latched_ns"], s["index"]) for s in steps if s.get("latched_ns") is not None]
    if not latched:
        return np.full(len(t_ns), -1)
    latched.sort()
    at = np.array([t for t, _ in latched], dtype=np.int64)
    index = np.array([i for _, i in latched])
    k = np.searchsorted(at, np.asarray(t_ns, dtype=np.int64), side="right") - 1
    return np.where(k >= 0, index[np.maximum(k, 0)], -1)


def samples_from_readings(readings: list[dict], position: list[dict], steps: list[dict]) -> list[dict]:
    """The samples of a run that never finished, rebuilt from its bursts as they were written:
    the instants as the acquisition dates them, the angle and the active step from the streams."""
    from rishw.drivers.powermeter import burst_times

    if not readings:
        return []
    # runs written before armed_ns was kept have bound_ns (the answer's arrival less a one-way delay)
    t_ns, _ = burst_times([r.get("armed_ns") for r in readings],
                          [r.get("answered_ns", r.get("bound_ns")) for r in readings],
                          [len(r["dbm"]) for r in readings], readings[0]["period_s"], readings[0]["burst"])
    dbm = [v for r in readings for v in r["dbm"]]
    angle = angles_at(t_ns, position)
    active = active_steps(t_ns, steps)
    return [{"t_ns": int(t), "dbm": float(d), "angle_deg": float(a) if np.isfinite(a) else None, "step": int(k),
             "sim_dbm": None} for t, d, a, k in zip(t_ns, dbm, angle, active)]


def simulated_db(surface, tables: np.ndarray, step_tables: list[int], active: np.ndarray,
                 angle_deg: np.ndarray, terminal_offset_deg: float = 0.0) -> np.ndarray:
    """tables: plan.tables(); step_tables[k]: the plan step of run step k; level relative to broadside."""
    out = np.full(len(active), np.nan)
    ok = np.isfinite(angle_deg)
    for k in np.unique(active):
        mask = (active == k) & ok
        if mask.any():
            table = tables[0] if k < 0 else tables[step_tables[int(k)] + 1]
            out[mask] = surface.level_db(table, angle_deg[mask] + terminal_offset_deg)
    return out


def collapse_events(measured_db: np.ndarray, simulated: np.ndarray) -> int:
    low = np.nan_to_num(measured_db - simulated, nan=0.0) < -COLLAPSE_DB
    return int(np.count_nonzero(low[1:] & ~low[:-1]) + (1 if len(low) and low[0] else 0))


def summarize(spec, steps: list[dict], samples: dict, lost_samples: int, ended: str, timing_note: dict) -> dict:
    level_db = samples["level_db"]
    sim = samples["sim_db"]
    both = np.isfinite(level_db) & np.isfinite(sim)
    # the worst level and the collapses over the move itself (from_deg .. to_deg), as `rishw
    # simulate` reports them: not the run-up, where the start table points ahead of the terminal
    angle = samples["angle_deg"]
    in_move = np.isfinite(angle) & (angle >= spec.from_deg) & (angle <= spec.to_deg)
    masked = np.where(in_move, level_db, np.nan)
    worst = int(np.nanargmin(masked)) if in_move.any() else None
    return {
        "plan": spec.plan, "sync": spec.sync, "timing": spec.timing,
        "steps": len(steps), "steps_latched": sum(1 for s in steps if s.get("latched_us") is not None),
        "late_steps": sum(1 for s in steps if s.get("late")),
        "crc_mismatches": sum(1 for s in steps if s.get("crc_ok") is False),  # LATCHED's table CRC not the plan's
        "lateness_us": percentiles(s.get("lateness_us") for s in steps) if spec.timing == "host" else None,
        "cpu_lost_us": percentiles(s.get("cpu_lost_us") for s in steps) if spec.timing == "host" else None,
        "latch_error_us": percentiles(s.get("latch_error_us") for s in steps),
        "angle_error_deg": percentiles(s.get("angle_error_deg") for s in steps),
        "samples": int(len(level_db)), "sample_rate_hz": timing_note.get("sample_rate_hz"),
        "lost_samples": int(lost_samples),
        "worst_level_dbm": float(samples["dbm"][worst]) if worst is not None else None,
        "worst_level_db": float(level_db[worst]) if worst is not None else None,
        "sim_worst_level_db": float(np.nanmin(sim[in_move])) if np.isfinite(sim[in_move]).any() else None,
        "median_abs_error_db": float(np.median(np.abs(level_db[both] - sim[both]))) if both.any() else None,
        "collapse_events": collapse_events(level_db[in_move], sim[in_move]),
        "ended": ended,
    }


def figure(path, samples: dict, steps: list[dict], title: str, ylabel: str = "level (dB re broadside peak)"):
    """Received level against angle and time, the switches marked, the simulation overlaid (Fig. 8).

    Each trace is drawn through its minimum and maximum per PLOT_BINS stretch (every dip stays
    visible): a two-minute run has 240,000 samples, which drawn as they are would hold the
    interpreter for most of a second while the drivers' threads wait."""
    from rishw.plots import _save, plt

    fig, (ax_a, ax_t) = plt.subplots(2, 1, figsize=(9, 7))
    t0 = samples["t_ns"][0] if len(samples["t_ns"]) else 0
    t_ms = (samples["t_ns"] - t0) / 1e6
    for ax, x, label in ((ax_a, samples["angle_deg"], "turntable angle (deg)"), (ax_t, t_ms, "time (ms)")):
        ax.plot(*envelope(x, samples["level_db"]), lw=0.8, label="measured")
        ax.plot(*envelope(x, samples["sim_db"]), lw=0.8, ls="--", label="simulated (steady)")
        ax.set_xlabel(label)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    latched = [s for s in steps if s.get("latched_ns") is not None]
    marks = dict(color="grey", lw=0.4)
    ax_t.vlines([(s["latched_ns"] - t0) / 1e6 for s in latched], 0, 1, transform=ax_t.get_xaxis_transform(), **marks)
    ax_a.vlines([s["angle_at_switch_deg"] for s in latched if s.get("angle_at_switch_deg") is not None], 0, 1,
                transform=ax_a.get_xaxis_transform(), **marks)
    ax_a.legend(loc="lower left")
    ax_a.set_title(title)
    return _save(fig, path)


PLOT_BINS = 2000


def envelope(x: np.ndarray, y: np.ndarray, bins: int = PLOT_BINS) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) through each bin's minimum and maximum of y, in order: at most 2 * bins points."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) <= 2 * bins:
        return x, y
    edges = np.linspace(0, len(x), bins + 1).astype(int)
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        seg = y[a:b]
        if not np.isfinite(seg).any():
            continue
        i, j = sorted((a + int(np.nanargmin(seg)), a + int(np.nanargmax(seg))))
        out += [i, j]
    idx = np.array(out, dtype=int)
    return x[idx], y[idx]
