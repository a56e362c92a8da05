"""`rishw run SESSION` (a measured run) and `rishw runs list|show|plot` (what runs left)."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from rishw.cli.common import add_surface_flags, load_config, output_dir, print_json, surface_args
from rishw.errors import ConfigError, RishwError
from rishw.interrupts import ESTOP, SIGNALS, Interrupted, signals_raise
from rishw.priority import raise_thread_priority


def register(sub) -> None:
    p = sub.add_parser("run", help="a measured run: the turntable turns, the plan steps, the level is logged")
    p.add_argument("session", nargs="?", metavar="SESSION", help="a session TOML file or a preset name (--list)")
    p.add_argument("--list", action="store_true", help="list the presets shipped in the package")
    p.add_argument("--emulated", action="store_true", help="start the emulated chamber and run against it")
    p.add_argument("--out", default="runs", metavar="DIR", help="runs folder (default ./runs)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_surface_flags(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("runs", help="list, show or plot run directories")
    actions = p.add_subparsers(dest="action", metavar="ACTION")
    a = actions.add_parser("list", help="the runs under a folder, or a daemon's (--socket / --url)")
    a.add_argument("root", nargs="?", default="runs", metavar="DIR")
    a.add_argument("--json", action="store_true")
    _daemon_flags(a)
    a = actions.add_parser("show", help="a run's summary (an unfinished run says so)")
    a.add_argument("path", metavar="DIR", help="a run directory, or a run's name with --socket / --url")
    a.add_argument("--json", action="store_true")
    _daemon_flags(a)
    a = actions.add_parser("plot", help="write a run's level figure again")
    a.add_argument("path", metavar="DIR")
    a.add_argument("--out", metavar="FILE", help="default DIR/level.png")
    p.set_defaults(func=cmd_runs)


def _daemon_flags(a) -> None:
    a.add_argument("--socket", metavar="PATH", help="ask the daemon on this Unix socket")
    a.add_argument("--url", help="ask the daemon at this TCP address (with --token-file)")
    a.add_argument("--token-file", metavar="FILE")


def cmd_run(args) -> int:
    from rishw import session

    if args.list:
        for name, path in sorted(session.presets().items()):
            spec = session.load(name)
            print(f"{name:20s} {spec.plan:12s} {spec.from_deg:g} -> {spec.to_deg:g} deg at {spec.speed_deg_s:g} "
                  f"deg/s, sync {spec.sync}, timing {spec.timing or 'auto'}")
        return 0
    if not args.session:
        raise ConfigError("give a SESSION (a TOML file or a preset name; rishw run --list shows the presets)")
    spec = session.load(args.session)
    cfg = load_config(args)
    raise_thread_priority(why="rishw run")  # before the drivers' threads, which inherit it
    emulator_args = surface_args(args)
    with signals_raise(SIGNALS + (ESTOP,)):
        try:
            with session.chamber(cfg, args.emulated, emulator_args) as (inst, sections, _):
                root = output_dir(args.out)  # once the chamber is there: a refused run leaves no folder
                with Progress(spec.name) as progress:
                    result = session.run(spec, cfg, inst, root, sections, progress.update)
        except Interrupted as exc:
            print(f"rishw run: {exc.signal_name}: run aborted, {exc.stopped}", file=sys.stderr)
            return exc.exit_code
    if args.json:
        print_json({"path": str(result.path)} | {k: v for k, v in result.summary.items() if k != "steps_detail"})
    else:
        print(summary_text(result.summary))
        print(f"run in {result.path.resolve()}")
    return 0


def summary_text(s: dict) -> str:
    def pct(d, unit, scale=1.0):
        return "n/a" if not d else f"p50 {d['p50'] * scale:.3g} p99 {d['p99'] * scale:.3g} max {d['max'] * scale:.3g} {unit}"
    lines = [f"{s['plan']} ({s['sync']} sync, {s['timing']} timing): {s['steps_latched']} of {s['steps']} steps "
             f"switched, {s['late_steps']} late; ended: {s['ended']}",
             f"  latch error {pct(s['latch_error_us'], 'us')}; angle error {pct(s['angle_error_deg'], 'mdeg', 1e3)}",
             f"  {s['samples']} samples at {s['sample_rate_hz'] or 0:.0f}/s, {s['lost_samples']} lost; worst "
             f"{_f(s['worst_level_dbm'])} dBm ({_f(s['worst_level_db'])} dB); {s['collapse_events']} collapse event(s); "
             f"median |measured - simulated| {_f(s['median_abs_error_db'])} dB"]
    return "\n".join(lines)


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


class Progress:
    """A live line (angle, step, level) on a terminal, drawn by rich; plain lines once a second
    otherwise. Updated from the drivers' threads, drawn from its own (never blocks them)."""

    def __init__(self, title: str) -> None:
        self.state = {"title": title, "phase": "connecting", "angle_deg": None, "step": -1, "level_dbm": None}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._draw, name="run-progress", daemon=True)

    def update(self, **values) -> None:
        self.state.update(values)

    def text(self) -> str:
        s = self.state
        angle = "--" if s["angle_deg"] is None else f"{s['angle_deg']:8.3f} deg"
        level = "--" if s["level_dbm"] is None else f"{s['level_dbm']:7.2f} dBm"
        return f"{s['title']}: {s['phase']:<28s} {angle}  step {s['step'] + 1:3d}  {level}"

    def _draw(self) -> None:
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.live import Live
            from rich.text import Text

            # on stderr, as the plain lines: stdout is the summary's (`--json > FILE`)
            with Live(Text(self.text()), console=Console(stderr=True), refresh_per_second=10, transient=False) as live:
                while not self._stop.wait(0.1):
                    live.update(Text(self.text()))
                live.update(Text(self.text()))
        else:
            while not self._stop.wait(1.0):
                print(self.text(), file=sys.stderr, flush=True)

    def __enter__(self) -> "Progress":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


def cmd_runs(args) -> int:
    if args.action in ("list", "show") and (args.socket or args.url):
        return _daemon_runs(args)
    return _local_runs(args)  # store.read_run checks what is read below (store.FIELDS)


def _local_runs(args) -> int:
    from rishw import store
    from rishw.cli.surface_cmds import plot_path
    from rishw.session import analysis

    if args.action == "list":
        if not Path(args.root).is_dir():
            raise RishwError(f"{args.root}: no such folder; give the folder that holds the runs (rishw runs list "
                             f"DIR; default: runs)")
        return _list_runs(store.list_runs(Path(args.root)), "path", args.json)
    run = store.read_run(Path(args.path))
    if args.action == "show":
        streams = {k: len(v) for k, v in run["streams"].items()}
        if args.json:
            print_json({"path": run["path"], "finished": run["finished"], "records": streams,
                        "summary": run["summary"]})
        elif run["finished"]:
            print(summary_text(run["summary"]))
        else:
            ended = [e for e in run["streams"]["events"] if e.get("event") == "run ended"]
            print(f"{run['path']}: UNFINISHED (no summary.json: the run was killed or is still going); "
                  f"readable: " + ", ".join(f"{n} {k}" for k, n in streams.items())
                  + (" (samples rebuilt from the power meter's bursts)" if run["samples_rebuilt"] else "")
                  + (f"; ended: {ended[-1].get('ended')}" if ended else ""))
        return 0
    samples = run["streams"]["samples"]
    if not samples:
        raise RishwError(f"{args.path}: no samples to plot")
    import numpy as np

    offset = np.array([s["dbm"] - (s["sim_dbm"] if s["sim_dbm"] is not None else np.nan) for s in samples])
    data = {"t_ns": np.array([s["t_ns"] for s in samples]), "angle_deg": np.array([np.nan if s["angle_deg"] is None else s["angle_deg"] for s in samples]),
            "level_db": np.array([s["dbm"] for s in samples]), "sim_db": np.array([s["dbm"] for s in samples]) - offset}
    out = plot_path(args.out) if args.out else Path(args.path) / "level.png"  # no silent .png added
    analysis.figure(out, data, run["summary"]["steps_detail"] if run["summary"] else run["streams"]["steps"],
                    Path(args.path).name, ylabel="level (dBm)")
    print(f"wrote {out}")
    return 0


def _daemon_runs(args) -> int:
    """`rishw runs list|show` of the runs a daemon serves (its runs folder, through its API)."""
    from rishw.cli.daemon_cmd import _client

    with _client(args) as c:
        if args.action == "list":
            return _list_runs(c.runs(), "name", args.json)
        run = c.run(args.path)
        if args.json:
            print_json(run)
        elif run["finished"]:
            print(summary_text(run["summary"]))
        else:
            print(f"{args.path}: UNFINISHED (no summary.json: the run was killed or is still going)")
        return 0


def _list_runs(runs: list[dict], key: str, as_json: bool) -> int:
    """One line a run (its `key`: a path, or a daemon's run name), or the list as JSON."""
    if as_json:
        print_json(runs)
        return 0
    for r in runs:
        s = r["summary"]
        print(f"{r[key]}  " + (f"{s['plan']:12s} {s['collapse_events']} collapse(s), ended {s['ended']}"
                               if s else "DAMAGED summary.json" if r.get("damaged") else "UNFINISHED"))
    return 0

