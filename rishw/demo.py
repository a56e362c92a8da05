"""The main job for a fresh clone: everything the project can show, written to one folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rishw import plots
from rishw.config import Config
from rishw.model.pattern import half_power_width
from rishw.tablefile import table_json


def run(cfg: Config, out: Path, log=print) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    s = cfg.surface
    bits = s.geometry.bits
    az = np.round(np.arange(-90, 90.0001, 0.1), 10) + 0.0  # no -0
    offset = cfg.link.offset_db(s)

    plots.feed_maps(s.feed.amplitude, s.feed.phase_rad, out / "feed.png", f"feed: {s.feed.kind}")
    tables, cuts = {}, {}
    for target in (0.0, 10.0):
        table, phi0 = s.synthesize(target)
        tables[target] = table
        (out / f"table_{target:g}deg.json").write_text(
            json.dumps(table_json(table, bits, az_deg=target, el_deg=0.0, phi0_rad=phi0)) + "\n")
        level = s.level_db(table, az)
        cuts[f"{target:g} deg table"] = level
        log(f"table {target:g} deg: peak {level.max():.2f} dB at {az[np.argmax(level)]:g} deg, "
            f"half-power width {half_power_width(az, level):.2f} deg, "
            f"{level.max() + offset:.1f} dBm at {cfg.link.distance_m:g} m")
    with (out / "pattern_cuts.csv").open("w") as fh:
        fh.write("az_deg," + ",".join(f"level_db_{k.split()[0]}deg" for k in cuts) + "\n")
        for i, a in enumerate(az):
            fh.write(f"{a:g}," + ",".join(f"{v[i]:.4f}" for v in cuts.values()) + "\n")
    plots.code_tables(list(tables.values()), [f"{k:g} deg" for k in tables], out / "tables.png", bits)
    plots.pattern_cuts(az, cuts, out / "pattern_cuts.png", "azimuth cuts, el 0 deg")
    track(cfg, out, log)
    return out


def track(cfg: Config, out: Path, log=print) -> None:
    """The paper's move with every plan (Fig. 6), and a large move where row-by-row fails."""
    from rishw import plans, simulate

    for (start, stop, duration, flips), folder in (((0.0, 10.0, 1.0, 16), "track_0_10"),
                                                   ((0.0, 30.0, 3.0, 32), "track_0_30")):
        move = plans.Move(start, stop, duration)
        log(f"terminal {start:g} -> {stop:g} deg in {duration:g} s:")
        traces = {}
        for name in plans.NAMES:
            plan = plans.build(name, cfg.surface, move, flips=flips)
            trace = simulate.run(cfg.surface, plan, 5e-4, cfg.transient)
            r = simulate.write(out / folder / name, cfg.surface, cfg.link, plan, trace, cfg.transient)
            traces[name] = trace
            log(f"  {name:12s} worst {r['worst_level_db']:7.2f} dB, with switching transients "
                f"{r['transient_worst_level_db']:7.2f} dB, at most {r['max_flips_per_step']} flips a step")
        plots.overlay({n: tr.t_s * 1e3 for n, tr in traces.items()}, {n: tr.level_db for n, tr in traces.items()},
                      out / folder / "compare.png", f"terminal {start:g} -> {stop:g} deg, transients on")
