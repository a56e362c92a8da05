"""A finished run's figure and HDF5 file, made from its directory in a process of its own.

Drawing 200,000 samples and writing HDF5 hold the interpreter for tens to hundreds of ms at a
time; in the run's process that is time the drivers' threads (the drive's heartbeat) wait, so
the run asks this module to do it apart and waits (`python -m rishw.session.finalize DIR`).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

TIMEOUT_S = 300.0


def finalize(path: Path, offset_db: float, title: str) -> None:
    from rishw.session import analysis
    from rishw.store import read_run, write_hdf5

    run = read_run(path)
    samples = run["streams"]["samples"]
    if samples:
        def column(key):
            return np.array([np.nan if s[key] is None else s[key] for s in samples], dtype=float)
        data = {"t_ns": np.array([s["t_ns"] for s in samples], dtype=np.int64), "angle_deg": column("angle_deg"),
                "level_db": column("dbm") - offset_db, "sim_db": column("sim_dbm") - offset_db}
        analysis.figure(Path(path) / "level.png", data, (run["summary"] or {}).get("steps_detail", []), title)
    write_hdf5(path, run)


def finalize_apart(path: Path, offset_db: float, title: str) -> str | None:
    """finalize() in a child process; None, or what went wrong (the JSON files hold everything)."""
    try:
        out = subprocess.run([sys.executable, "-m", "rishw.session.finalize", str(path), "--offset-db",
                              repr(offset_db), "--title", title], capture_output=True, text=True, timeout=TIMEOUT_S,
                             process_group=0)  # a terminal's Ctrl-C is the run's to handle
    except (OSError, subprocess.TimeoutExpired) as exc:
        return str(exc)
    return None if out.returncode == 0 else (out.stderr.strip().splitlines() or ["exit %d" % out.returncode])[-1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("path")
    ap.add_argument("--offset-db", type=float, required=True)
    ap.add_argument("--title", default="")
    args = ap.parse_args()
    finalize(Path(args.path), args.offset_db, args.title)
    return 0


if __name__ == "__main__":
    sys.exit(main())
