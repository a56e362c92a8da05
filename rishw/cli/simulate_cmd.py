"""`rishw simulate`: run a plan (or all of them) against a moving terminal and write the results."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from rishw import plans, simulate
from rishw.cli.common import add_surface_flags, load_config, output_dir, writing
from rishw.errors import ConfigError


def register(sub) -> None:
    p = sub.add_parser("simulate", help="track a moving terminal with a switching plan")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--plan", choices=plans.NAMES, default="row-by-row")
    which.add_argument("--compare", action="store_true", help="run every plan on the same move, side by side")
    p.add_argument("--flips", type=int, metavar="K", help="flip-budget: elements per step (default 16)")
    p.add_argument("--max-simultaneous", type=int, metavar="N",
                   help="flip-budget: apply a step's changes in groups of at most N, 12 ms apart")
    p.add_argument("--from", dest="start", type=float, default=0.0, metavar="DEG")
    p.add_argument("--to", dest="stop", type=float, default=10.0, metavar="DEG")
    p.add_argument("--el", type=float, default=0.0, metavar="DEG")
    p.add_argument("--duration", type=float, default=1.0, metavar="S")
    p.add_argument("--steps", type=int, metavar="N", help="steps (default: one per row; flip-budget 16)")
    p.add_argument("--order", metavar="ORDER",
                   help="row-by-row: top-down, bottom-up, centre-out, or a list like 3,2,1,0,...")
    p.add_argument("--switch-at", type=float, metavar="S", help="direct: switch time (default: mid-move)")
    p.add_argument("--dt", type=float, default=5e-4, metavar="S", help="trace sampling interval (default 0.0005)")
    p.add_argument("--seed", type=int, help="seed of the transient model (overrides [transient] seed)")
    p.add_argument("--out", required=True, metavar="DIR")
    add_surface_flags(p)
    p.set_defaults(func=cmd_simulate)


# The plans each option applies to; given for another plan it would be ignored, so it is refused.
APPLIES_TO = {"steps": ("row-by-row", "flip-budget"), "order": ("row-by-row",), "flips": ("flip-budget",),
              "max_simultaneous": ("flip-budget",), "switch_at": ("direct",)}


def check_options(args, names) -> None:
    for dest, takers in APPLIES_TO.items():
        if getattr(args, dest) is not None and not set(takers) & set(names):
            flag = "--" + dest.replace("_", "-")
            raise ConfigError(f"{flag} applies to --plan {' and '.join(takers)}, not to --plan {names[0]}; "
                              f"drop it or choose that plan")


def _order(text: str | None):
    if text is None:
        return "top-down"
    if "," in text or text.isdigit():
        try:
            return [int(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"--order {text}: a list of rows must be whole numbers separated by commas") from None
    return text


def make_plans(cfg, names, move: plans.Move, args) -> dict[str, plans.Plan]:
    """Every plan asked for, before anything is written: a refused one leaves no folder behind."""
    if not (np.isfinite(args.dt) and 1e-6 <= args.dt <= move.duration_s):
        raise ConfigError(f"--dt {args.dt}: must be from 1e-6 s to the duration of the move")
    return {name: plans.build(name, cfg.surface, move, steps=args.steps, flips=16 if args.flips is None else args.flips,
                              order=_order(args.order), at_s=args.switch_at, max_simultaneous=args.max_simultaneous)
            for name in names}


def run_plans(cfg, built: dict[str, plans.Plan], model, move: plans.Move, args, out: Path,
              log=print) -> dict[str, dict]:
    results, traces = {}, {}
    names = list(built)
    for name, plan in built.items():
        trace = simulate.run(cfg.surface, plan, args.dt, model)
        folder = out / name if len(names) > 1 else out
        results[name] = simulate.write(folder, cfg.surface, cfg.link, plan, trace, model)
        traces[name] = (trace, plan)
        r = results[name]
        log(f"{name:12s} steps {r['steps']:3d}  max flips/step {r['max_flips_per_step']:4d}  "
            f"worst {r['worst_level_db']:7.2f} dB  mean {r['mean_level_db']:6.2f} dB  "
            f"with transients worst {r['transient_worst_level_db']:7.2f} dB (dip {r['transient_max_dip_db']:.2f} dB)")
    if len(names) > 1:
        from rishw import plots

        curves = {n: tr.level_db for n, (tr, _) in traces.items()}
        t_ms = {n: tr.t_s * 1e3 for n, (tr, _) in traces.items()}
        plots.overlay(t_ms, curves, out / "compare.png",
                      f"terminal {move.from_deg:g} -> {move.to_deg:g} deg in {move.duration_s:g} s, transients on")
        keys = ["plan", "steps", "max_flips_per_step", "worst_level_db", "mean_level_db", "transient_worst_level_db",
                "transient_max_dip_db"]
        with (out / "compare.csv").open("w") as fh:
            fh.write(",".join(keys) + "\n")
            for r in results.values():
                fh.write(",".join(str(r[k]) for k in keys) + "\n")
        (out / "compare.json").write_text(json.dumps(list(results.values()), indent=2) + "\n")
    return results


def cmd_simulate(args) -> None:
    cfg = load_config(args)
    names = list(plans.NAMES) if args.compare else [args.plan]
    check_options(args, names)
    try:
        move = plans.Move(args.start, args.stop, args.duration, args.el)
    except ConfigError as exc:
        raise ConfigError(f"--from/--to/--el/--duration: {exc}") from None
    # the transient model with --seed, and every plan, checked before the folder exists
    model = cfg.transient if args.seed is None else dataclasses.replace(cfg.transient, seed=args.seed)
    built = make_plans(cfg, names, move, args)
    out = output_dir(args.out)
    with writing("--out", out):
        run_plans(cfg, built, model, move, args, out)
    print(f"results in {out.resolve()}")
