"""`rishw table`, `rishw feed`, `rishw pattern`, `rishw plot`: the model from a shell."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rishw.cli.common import add_surface_flags, load_config, output_file, print_json, writing
from rishw.errors import ConfigError
from rishw.model.pattern import half_power_width
from rishw.tablefile import load_table, table_json


def register(sub) -> None:
    p = sub.add_parser("table", help="code table for a direction (eq. 1)")
    p.add_argument("--az", type=float, required=True, metavar="DEG")
    p.add_argument("--el", type=float, default=0.0, metavar="DEG")
    p.add_argument("--phi0", type=float, metavar="RAD", help="fix the reference phase (default: best for the target)")
    p.add_argument("--json", action="store_true")
    add_surface_flags(p)
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("feed", help="amplitude and initial phase of each element")
    p.add_argument("--json", action="store_true")
    add_surface_flags(p)
    p.set_defaults(func=cmd_feed)

    p = sub.add_parser("pattern", help="azimuth cut of a table (eq. 2)")
    _add_pattern_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_pattern)

    p = sub.add_parser("plot", help="PNG figures: feed maps, code tables, pattern cuts")
    p.add_argument("what", choices=("feed", "table", "pattern"))
    p.add_argument("--az", type=float, action="append", metavar="DEG", help="target azimuth; repeat for several")
    p.add_argument("--table", action="append", metavar="FILE", help="a table file; repeat for several")
    p.add_argument("--el", type=float, default=0.0, metavar="DEG")
    p.add_argument("--from", dest="start", type=float, default=-90.0, metavar="DEG")
    p.add_argument("--to", dest="stop", type=float, default=90.0, metavar="DEG")
    p.add_argument("--step", type=float, default=0.1, metavar="DEG")
    p.add_argument("--out", required=True, metavar="PNG")
    add_surface_flags(p)
    p.set_defaults(func=cmd_plot)


def _add_pattern_args(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--az", type=float, metavar="DEG", help="synthesise the table for this azimuth")
    src.add_argument("--table", metavar="FILE", help="JSON of `rishw table --json`, or a CSV of states")
    p.add_argument("--el", type=float, default=0.0, metavar="DEG", help="elevation of the target and of the cut")
    p.add_argument("--from", dest="start", type=float, default=-90.0, metavar="DEG")
    p.add_argument("--to", dest="stop", type=float, default=90.0, metavar="DEG")
    p.add_argument("--step", type=float, default=0.1, metavar="DEG")
    add_surface_flags(p)


def check_angle(value: float, flag: str, limit: float = 90.0) -> float:
    if not np.isfinite(value) or abs(value) > limit:
        raise ConfigError(f"{flag} {value}: must be an angle in degrees from -{limit:g} to {limit:g}")
    return value


def cut_axis(start: float, stop: float, step: float) -> np.ndarray:
    check_angle(start, "--from")
    check_angle(stop, "--to")
    if not (np.isfinite(step) and 0 < step <= stop - start):
        raise ConfigError(f"--from {start} --to {stop} --step {step}: need --from < --to and a positive --step "
                          f"no larger than the cut")
    if (stop - start) / step > 1_000_000:
        raise ConfigError(f"--step {step}: gives more than a million points; take a larger step")
    return np.round(start + step * np.arange(int(np.floor((stop - start) / step + 1e-9)) + 1), 10) + 0.0


def read_table(surface, path: str) -> np.ndarray:
    """A table file for this surface: its rows, cols and bits, and its states, checked against it."""
    g = surface.geometry
    table = load_table(path, {"rows": g.rows, "cols": g.cols, "bits": g.bits})
    return surface.check_table(table, f"table file {path}")


def _tables(args, cfg) -> list[tuple[str, np.ndarray]]:
    out = [(f"{az:g} deg", cfg.surface.synthesize(check_angle(az, "--az"), check_angle(args.el, "--el"))[0])
           for az in (args.az or [])]
    out += [(Path(f).name, read_table(cfg.surface, f)) for f in (args.table or [])]
    return out


def cmd_table(args) -> None:
    cfg = load_config(args)
    s = cfg.surface
    if args.phi0 is not None and not (np.isfinite(args.phi0) and abs(args.phi0) <= 2 * np.pi):
        raise ConfigError(f"--phi0 {args.phi0}: give a reference phase in radians from -2 pi to 2 pi")
    table, phi0 = s.synthesize(check_angle(args.az, "--az"), check_angle(args.el, "--el"), args.phi0)
    if args.json:
        print_json(table_json(table, s.geometry.bits, az_deg=args.az, el_deg=args.el, phi0_rad=round(phi0, 9)))
        return
    g = s.geometry
    print(f"# code table for az {args.az:g} deg, el {args.el:g} deg: {g.rows} x {g.cols}, {g.bits} bit, "
          f"phi0 {phi0:.4f} rad, level toward target {float(s.level_db(table, args.az, args.el)):.2f} dB")
    for m, row in enumerate(table):
        print(f"{m:3d}  " + " ".join(str(int(v)) for v in row))


def cmd_feed(args) -> None:
    feed = load_config(args).surface.feed
    if args.json:
        print_json({"kind": feed.kind, "amplitude": np.round(feed.amplitude, 6).tolist(),
                    "phase_rad": np.round(feed.phase_rad, 6).tolist()})
        return
    print(f"# feed: {feed.kind}; amplitude in dB (peak 0), then initial phase in degrees; row 0 first")
    for row in 20 * np.log10(np.maximum(feed.amplitude, 1e-6)):
        print(" ".join(f"{v:6.1f}" for v in row))
    print()
    for row in np.degrees(feed.phase_rad):
        print(" ".join(f"{v:6.1f}" for v in row))


def cmd_pattern(args) -> None:
    cfg = load_config(args)
    s = cfg.surface
    check_angle(args.el, "--el")
    if args.table is not None:
        table = read_table(s, args.table)
    else:
        table = s.synthesize(check_angle(args.az, "--az"), args.el)[0]
    az = cut_axis(args.start, args.stop, args.step)
    level = s.level_db(table, az, args.el)
    dbm = level + cfg.link.offset_db(s)
    if args.json:
        print_json({"az_deg": az.tolist(), "el_deg": args.el, "level_db": np.round(level, 4).tolist(),
                    "level_dbm": np.round(dbm, 4).tolist()})
        return
    i = int(np.argmax(level))
    print(f"# azimuth cut at el {args.el:g} deg: peak {level[i]:.2f} dB ({dbm[i]:.2f} dBm) at {az[i]:g} deg, "
          f"half-power width {half_power_width(az, level):.2f} deg")
    print("# az_deg level_db level_dbm")
    for a, lv, p in zip(az, level, dbm):
        print(f"{a:8.3f} {lv:9.3f} {p:9.3f}")


def plot_path(text: str) -> Path:
    """--out of `rishw plot`: a name ending in an image type matplotlib writes, checked before any work."""
    from rishw import plots

    kind = Path(text).suffix[1:].lower()
    if kind not in plots.formats():
        what = f"unknown image type .{kind}" if kind else "no image type"
        raise ConfigError(f"--out {text}: {what}; end the name in .png, .pdf or .svg "
                          f"(or one of {', '.join(plots.formats())})")
    return output_file(text, "--out", create_folder=True)


def cmd_plot(args) -> None:
    from rishw import plots

    cfg = load_config(args)
    s = cfg.surface
    out = plot_path(args.out)
    if args.what == "feed":
        with writing("--out", out):
            path = plots.feed_maps(s.feed.amplitude, s.feed.phase_rad, out, f"feed: {s.feed.kind}")
    else:
        tables = _tables(args, cfg)
        if not tables:
            raise ConfigError(f"rishw plot {args.what}: give at least one --az DEG or --table FILE")
        if args.what == "table":
            with writing("--out", out):
                path = plots.code_tables([t for _, t in tables], [n for n, _ in tables], out, s.geometry.bits)
        else:
            az = cut_axis(args.start, args.stop, args.step)
            curves = {n: s.level_db(t, az, args.el) for n, t in tables}
            with writing("--out", out):
                path = plots.pattern_cuts(az, curves, out)
    print(path)
