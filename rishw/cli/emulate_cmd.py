"""`rishw emulate`: the emulated chamber as a process of its own."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

from rishw import config as configuration
from rishw.cli.common import add_surface_flags, load_config
from rishw.emulators.chamber import Chamber, RisEmulatorSettings

def register(sub) -> None:
    p = sub.add_parser("emulate", help="run the emulated chamber; prints its endpoints as one JSON line")
    p.add_argument("--endpoints", metavar="FILE", help="also write the endpoints JSON to this file")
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
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    chamber = Chamber(cfg, settings).start()
    try:
        line = json.dumps(chamber.endpoints())
        if args.endpoints:
            tmp = Path(args.endpoints + ".tmp")
            tmp.write_text(line + "\n")
            tmp.replace(args.endpoints)
        print(line, flush=True)
        stop.wait()
    finally:
        chamber.stop()
        if args.endpoints:
            Path(args.endpoints).unlink(missing_ok=True)
