"""`rishw emulate`: the emulated chamber as a process of its own."""

from __future__ import annotations

import json
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

from rishw import config as configuration
from rishw.cli.common import add_surface_flags, load_config, output_file, writing
from rishw.priority import raise_thread_priority
from rishw.emulators.chamber import Chamber, RisEmulatorSettings

SWITCH_INTERVAL_S = 0.0002


def register(sub) -> None:
    p = sub.add_parser("emulate", help="run the emulated chamber; prints its endpoints as one JSON line")
    p.add_argument("--endpoints", metavar="FILE", help="also write the endpoints JSON to this file")
    p.add_argument("--chamber-config", metavar="FILE",
                   help="also write a chamber config (TOML: [ris], [turntable], [powermeter]) for `rishw run --config`")
    p.add_argument("--baud", type=int, help="emulated RIS controller UART rate (default 115200)")
    p.add_argument("--drift-ppm", type=float, help="emulated RIS controller clock drift against the host")
    add_surface_flags(p)
    p.set_defaults(func=cmd_emulate)


def cmd_emulate(args) -> None:
    cfg = load_config(args)
    values = cfg.section("ris_emulator")
    sources = {k: cfg.sources[("ris_emulator", k)] for k in values}
    if args.baud is not None:
        values["baud"], sources["baud"] = args.baud, "--baud"
    if args.drift_ppm is not None:
        values["clock_drift_ppm"], sources["clock_drift_ppm"] = args.drift_ppm, "--drift-ppm"
    settings = configuration.build(RisEmulatorSettings, values, sources)
    # checked before the chamber exists: a bad path then costs no ports, threads or runtime folder
    endpoints = output_file(args.endpoints, "--endpoints") if args.endpoints else None
    chamber_config = output_file(args.chamber_config, "--chamber-config") if args.chamber_config else None
    # the emulated instruments stand for hardware with CPUs of their own: their threads (which
    # inherit this) must not starve behind a busy host's other processes
    raise_thread_priority(why="emulated chamber")
    # and one instrument's busy thread must not hold the others back: the GIL changes hands every
    # 0.2 ms instead of 5 ms, so a SYNC or a timed latch is taken within a fraction of a millisecond
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    stop = threading.Event()
    runtime = tempfile.mkdtemp(prefix="rishw-emu-")  # ours: removed even if the chamber fails while built
    try:
        chamber = Chamber(cfg, settings, runtime)
        handlers = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            chamber.start()
            line = json.dumps(chamber.endpoints())
            if endpoints:
                _write_whole(endpoints, line + "\n", "--endpoints")
            if chamber_config:
                from rishw.session.instruments import sections_from_endpoints, to_toml

                _write_whole(chamber_config, to_toml(sections_from_endpoints(chamber.endpoints())), "--chamber-config")
            print(line, flush=True)
            stop.wait()
        finally:
            chamber.stop()
            for sig, handler in handlers.items():
                if handler is not None:  # None: not set from Python, nothing to put back
                    signal.signal(sig, handler)
            for written in (endpoints, chamber_config):
                if written:
                    written.unlink(missing_ok=True)
    finally:
        shutil.rmtree(runtime, ignore_errors=True)


def _write_whole(path: Path, text: str, flag: str) -> None:
    """Whole or not at all: a reader polling for the file never sees half of it."""
    tmp = path.with_name(path.name + ".tmp")
    with writing(flag, path):
        try:
            tmp.write_text(text)
            tmp.replace(path)
        finally:
            tmp.unlink(missing_ok=True)
