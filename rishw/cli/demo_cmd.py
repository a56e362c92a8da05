"""`rishw demo`: the main job, the paper's experiment measured on the emulated chamber."""

from __future__ import annotations

from rishw.cli.common import add_surface_flags, load_config, output_dir, surface_args, writing
from rishw.interrupts import Interrupted, signals_raise
from rishw.priority import raise_thread_priority


def register(sub) -> None:
    p = sub.add_parser("demo", help="the paper's experiment on the emulated chamber, three plans, compared")
    p.add_argument("--out", default="rishw-demo", metavar="DIR", help="output folder (default ./rishw-demo)")
    add_surface_flags(p)
    p.set_defaults(func=cmd_demo)


def cmd_demo(args) -> int:
    import sys

    from rishw import demo
    from rishw.cli.run_cmd import Progress

    cfg = load_config(args)
    out = output_dir(args.out)
    raise_thread_priority(why="rishw demo")
    emulator_args = surface_args(args)
    with signals_raise(), writing("--out", out):
        try:
            with Progress("demo") as progress:
                demo.run(cfg, out, print, progress.update, emulator_args)
        except Interrupted as exc:
            print(f"rishw demo: {exc.signal_name}: stopped, {exc.stopped}", file=sys.stderr)
            return exc.exit_code
    print(f"results in {out.resolve()}")
    return 0
