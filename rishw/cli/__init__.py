"""`rishw` command line: parse, call the library, print. Errors become one clear line, no traceback."""

from __future__ import annotations

import argparse
import sys

from rishw.errors import RishwError


def build_parser() -> argparse.ArgumentParser:
    from rishw.cli import demo_cmd, emulate_cmd, ris_cmd, simulate_cmd, surface_cmds, turntable_cmd

    parser = argparse.ArgumentParser(prog="rishw", description="RIS beam-tracking rig: model, plans, instruments.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    surface_cmds.register(sub)
    simulate_cmd.register(sub)
    ris_cmd.register(sub)
    turntable_cmd.register(sub)
    emulate_cmd.register(sub)
    demo_cmd.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from rishw import logs

    parser = build_parser()
    args = parser.parse_args(argv)
    logs.configure()
    try:
        return int(args.func(args) or 0)
    except RishwError as exc:
        print(f"rishw {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rishw {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
