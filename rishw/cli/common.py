"""Flags every command shares: the surface from --config, overridden by --rows --cols ..."""

from __future__ import annotations

import argparse
import json
import sys

from rishw import config as configuration


def add_surface_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("surface (override the config file)")
    g.add_argument("--config", metavar="FILE", help="TOML configuration (see docs/configuration.md)")
    g.add_argument("--rows", type=int, help="rows of the code table (default 16)")
    g.add_argument("--cols", type=int, help="columns of the code table (default 16)")
    g.add_argument("--freq", type=float, metavar="HZ", help="frequency in Hz (default 5.8e9)")
    g.add_argument("--bits", type=int, help="bits per element: 1, 2 or 3 (default 1)")
    g.add_argument("--spacing", type=float, metavar="WL", help="element spacing in wavelengths (default 0.5)")
    g.add_argument("--feed", metavar="KIND", help="horn (default), uniform, or file:AMPLITUDE,PHASE")


def load_config(args: argparse.Namespace, schema=None) -> configuration.Config:
    overrides = {
        ("surface", "rows"): (args.rows, "--rows"),
        ("surface", "cols"): (args.cols, "--cols"),
        ("surface", "freq_hz"): (args.freq, "--freq"),
        ("surface", "bits"): (args.bits, "--bits"),
        ("surface", "spacing_wl"): (args.spacing, "--spacing"),
    }
    if args.feed is not None:
        kind, _, files = args.feed.partition(":")
        overrides[("feed", "kind")] = (kind, "--feed")
        if kind == "file":
            amplitude, _, phase = files.partition(",")
            overrides[("feed", "amplitude")] = (amplitude or None, "--feed")
            overrides[("feed", "phase")] = (phase or None, "--feed")
    return configuration.load(args.config, overrides, schema)


def print_json(obj) -> None:
    json.dump(obj, sys.stdout, separators=(",", ":"))
    sys.stdout.write("\n")
