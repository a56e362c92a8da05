"""A finished run's figure and HDF5 file, made from its directory in a process of its own.

Drawing 200,000 samples and writing HDF5 hold the interpreter for tens to hundreds of ms at a
time; in the run's process that is time the drivers' threads (the drive's heartbeat) wait, so
the run asks this module to do it apart and waits. The process is started with the run
(`Finalizer`) and imports numpy, matplotlib and h5py while the run prepares (over a second,
most of the work): the run's end waits only for the drawing and the writing, which keeps a
daemon's stop within its 5 s.
"""

from __future__ import annotations

import importlib
import json
import signal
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


class Finalizer:
    """A finalize process started ahead, waiting on its stdin for the run's directory (one JSON
    line), or killed if the run ended before it had files. From its first line it ignores
    SIGTERM (systemd's stop sends it to every process of the service at once, and this one
    exists to complete the run's files) and runs at the normal priority, not the run's raised
    one it inherits; it ends itself TIMEOUT_S after its job came (a run killed meanwhile
    waits for it no more)."""

    def __init__(self) -> None:
        try:
            self.proc: subprocess.Popen | None = subprocess.Popen(
                [sys.executable, "-c", "import os, signal; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                 "os.setpriority(os.PRIO_PROCESS, 0, max(0, os.getpriority(os.PRIO_PROCESS, 0))); "
                 "from rishw.session.finalize import serve; serve()"], stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                process_group=0)  # a terminal's Ctrl-C is the run's to handle
            self.error = None
        except OSError as exc:
            self.proc, self.error = None, f"finalize process not started: {exc}"  # finish() says it

    def finish(self, path: Path, offset_db: float, title: str) -> str | None:
        """finalize() of the run in that process; None, or what went wrong (the JSON files hold everything)."""
        proc, self.proc = self.proc, None
        if proc is None:
            return self.error
        job = json.dumps({"path": str(path), "offset_db": offset_db, "title": title}) + "\n"
        try:  # a process that ended already: its stderr says why
            _, err = proc.communicate(job, timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            return f"level.png and run.h5 not written within {TIMEOUT_S:g} s: finalize process killed"
        if proc.returncode == 0:
            return None
        return (err.strip().splitlines() or [f"finalize process exit {proc.returncode}"])[-1]

    def close(self) -> None:
        """Not needed (the run ended before its files): ended at once, mid-import as it may be."""
        proc, self.proc = self.proc, None
        if proc is not None:
            proc.kill()
            proc.communicate()


def serve() -> None:
    """The libraries first (while the run prepares), then the run's directory from stdin
    (none: nothing to do)."""
    for module in ("h5py", "rishw.plots", "rishw.session.analysis", "rishw.store"):  # ahead: most of the time
        importlib.import_module(module)
    line = sys.stdin.readline()
    if line.strip():
        signal.alarm(int(TIMEOUT_S))  # SIGALRM's default: the process ends
        job = json.loads(line)
        finalize(Path(job["path"]), float(job["offset_db"]), job["title"])
