"""Flags every command shares: the surface from --config, overridden by --rows --cols ..."""

from __future__ import annotations

import argparse
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path

from rishw import config as configuration
from rishw.errors import ConfigError, os_error_text


def add_surface_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("surface (override the config file)")
    g.add_argument("--config", metavar="FILE", help="TOML configuration (see docs/configuration.md)")
    g.add_argument("--rows", type=int, help="rows of the code table (default 16)")
    g.add_argument("--cols", type=int, help="columns of the code table (default 16)")
    g.add_argument("--freq", type=float, metavar="HZ", help="frequency in Hz (default 5.8e9)")
    g.add_argument("--bits", type=int, help="bits per element: 1, 2 or 3 (default 1)")
    g.add_argument("--spacing", type=float, metavar="WL", help="element spacing in wavelengths (default 0.5)")
    g.add_argument("--feed", metavar="KIND", help="horn (default), uniform, or file:AMPLITUDE,PHASE")


def surface_args(args: argparse.Namespace) -> tuple[str, ...]:
    """--config and the surface flags given, for an emulated chamber started for this command:
    it then emulates the surface the command plans for."""
    flags = (("--config", args.config), ("--rows", args.rows), ("--cols", args.cols), ("--freq", args.freq),
             ("--bits", args.bits), ("--spacing", args.spacing), ("--feed", args.feed))
    return tuple(part for flag, value in flags if value is not None for part in (flag, str(value)))


def load_config(args: argparse.Namespace, schema=None) -> configuration.Config:
    overrides = {
        ("surface", "rows"): (args.rows, "--rows"),
        ("surface", "cols"): (args.cols, "--cols"),
        ("surface", "freq_hz"): (args.freq, "--freq"),
        ("surface", "bits"): (args.bits, "--bits"),
        ("surface", "spacing_wl"): (args.spacing, "--spacing"),
    }
    if args.feed is not None:
        kind, colon, files = args.feed.partition(":")
        overrides[("feed", "kind")] = (kind, "--feed")
        if kind == "file":
            amplitude, comma, phase = files.partition(",")
            if not (amplitude and comma and phase):
                raise ConfigError(f"--feed {args.feed}: give file:AMPLITUDE.csv,PHASE.csv (both files)")
            overrides[("feed", "amplitude")] = (amplitude, "--feed")
            overrides[("feed", "phase")] = (phase, "--feed")
        elif colon:
            raise ConfigError(f"--feed {args.feed}: only a file feed takes files (file:AMPLITUDE.csv,PHASE.csv)")
    return configuration.load(args.config, overrides, schema)


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, separators=(",", ":"))
    sys.stdout.write("\n")


@contextmanager
def writing(flag: str, path: str | Path):
    """An OSError while writing the output a flag names (a full disk, say) becomes one line naming both."""
    try:
        yield
    except OSError as exc:
        what = "" if exc.filename in (None, str(path)) else f"cannot write {exc.filename}: "
        raise ConfigError(f"{flag} {path}: {what}{os_error_text(exc)}") from None


def output_dir(text: str, flag: str = "--out") -> Path:
    """The output folder, created now: a file in the way or a folder without write permission is
    found before any work is done, not after."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{flag} {path}: is a file, not a folder; give a folder (it is created if missing)")
    with writing(flag, path):
        path.mkdir(parents=True, exist_ok=True)
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path}: the folder is not writable; check its permissions or give another")
    return path


def output_file(text: str, flag: str, create_folder: bool = False) -> Path:
    """An output file whose folder exists (or is created now) and is writable, checked before any work."""
    path = Path(text)
    folder = path.parent
    if path.is_dir():
        raise ConfigError(f"{flag} {path}: is a folder; give a file name")
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{flag} {path}: {folder} is a file, not a folder; give another path")
    if create_folder:
        with writing(flag, path):
            folder.mkdir(parents=True, exist_ok=True)
    if not folder.is_dir():
        raise ConfigError(f"{flag} {path}: the folder {folder} does not exist; create it or give another path")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path}: the folder {folder} is not writable; check its permissions or "
                          f"give another path")
    return path
