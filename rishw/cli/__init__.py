"""`rishw` command line: parse, call the library, print. Errors become one clear line, no traceback."""

from __future__ import annotations

import argparse
import io
import math
import os
import re
import sys
import traceback

from rishw.errors import RishwError, os_error_text


def finite_float(text: str) -> float:
    """A float flag: nan and inf are refused here, not passed on (a nan angle gives an all-zero table)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text} is not a finite number; give a number such as 1.5")
    return value


class Parser(argparse.ArgumentParser):
    """Every `type=float` flag of every command is finite_float, and a usage error is one line."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.register("type", float, finite_float)  # subcommand parsers are Parsers too
        # a negative number in any float form is a value, not an option: argparse's own pattern
        # (-1, -1.5) took `--az -1.5e1` for a missing value (no public way to widen it)
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")

    def add_subparsers(self, **kwargs):
        """Never required for argparse, checked by `check_chosen` instead: argparse names a
        missing COMMAND or ACTION before an unknown option (`rishw --bogus`, `rishw ris --bogus`)."""
        kwargs.pop("required", None)
        self._chosen = super().add_subparsers(**kwargs)
        return self._chosen

    def check_chosen(self, args: argparse.Namespace) -> None:
        """One line when a COMMAND, or a command's ACTION, was not given."""
        parser = self
        while getattr(parser, "_chosen", None) is not None:
            chosen = parser._chosen
            name = getattr(args, chosen.dest, None)
            if name is None:
                parser.error(f"{chosen.metavar} missing; give one of {', '.join(chosen.choices)}")
            parser = chosen.choices[name]


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version as package_version

    try:
        return package_version("rishw")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    from rishw.cli import (daemon_cmd, demo_cmd, emulate_cmd, powermeter_cmd, ris_cmd, run_cmd, simulate_cmd,
                           surface_cmds, turntable_cmd)

    parser = Parser(prog="rishw", description="RIS beam-tracking rig: model, plans, instruments.")
    parser.add_argument("--version", action="version", version=f"rishw {version()}")
    parser.add_argument("--quiet", action="store_true", help="log only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    surface_cmds.register(sub)
    simulate_cmd.register(sub)
    ris_cmd.register(sub)
    powermeter_cmd.register(sub)
    turntable_cmd.register(sub)
    emulate_cmd.register(sub)
    run_cmd.register(sub)
    demo_cmd.register(sub)
    daemon_cmd.register(sub)
    return parser


def _drop_stdout() -> None:
    """Point stdout at /dev/null once its reader is gone, so that Python's flush at exit stays quiet."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError, io.UnsupportedOperation):
        pass


def main(argv: list[str] | None = None) -> int:
    from rishw import logs

    parser = build_parser()
    args = parser.parse_args(argv)
    parser.check_chosen(args)
    logs.configure(level="warning" if args.quiet else "info")
    name = f"rishw {args.command}"
    empty = [k for k, v in vars(args).items() if v == "" or isinstance(v, list) and "" in v]
    if empty:  # an empty path is not the current folder, an empty address not the default
        print(f"{name}: error: {empty[0].replace('_', '-')} is empty; give a value", file=sys.stderr)
        return 2
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # what was printed, out now: a full disk is told below, not at exit
        return code
    except RishwError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # rishw.interrupts.Interrupted carries its signal's exit code
        print(f"{name}: interrupted", file=sys.stderr)
        return getattr(exc, "exit_code", 130)
    except MemoryError:
        print(f"{name}: error: out of memory; ask for less (fewer steps, a coarser --dt, a smaller surface)",
              file=sys.stderr)
        return 2
    except BrokenPipeError:
        _drop_stdout()
        return 0
    except OSError as exc:  # the backstop: an OSError no command turned into a message of its own
        where = "" if exc.filename is None else f"{exc.filename}: "
        print(f"{name}: error: {where}{os_error_text(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # the backstop: a bug; one line, the traceback only when asked for
        if os.environ.get("RISHW_DEBUG") == "1":
            traceback.print_exc()
        text = " ".join(str(exc).split())
        print(f"{name}: internal error: {type(exc).__name__}: {text} (set RISHW_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
