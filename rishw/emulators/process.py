"""Start `rishw emulate` as a process of its own and read its endpoints line (no sleeps): for
`rishw run --emulated`, the demo, the tests and the benchmarks.

Bounded: the start has a timeout, and the emulator's stderr is read all the time by a thread
(a full pipe would block the emulator; what it said is shown when it fails to start).
"""

from __future__ import annotations

import ctypes
import functools
import json
import os
import queue
import signal
import subprocess
import sys
import threading
from contextlib import contextmanager


PR_SET_PDEATHSIG = 1
_prctl = ctypes.CDLL(None, use_errno=True).prctl  # looked up here: the child only calls it (no lock after fork)


def _end_with(parent: int) -> None:
    """In the child before exec: SIGTERM when the process that started it dies (a kill -9 of
    `rishw run --emulated`, of a test run), which the group's signal did before it had a group
    of its own; at once if that process is gone already."""
    _prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:
        os._exit(1)


def _pump(stream, into) -> None:
    for line in stream:
        into(line)
    into("")  # end of stream


@contextmanager
def emulator(*args: str, timeout: float = 30.0, start_timeout: float = 60.0):
    # a process group of its own: a terminal's Ctrl-C goes to the whole foreground group, and the
    # chamber must outlive it to let the run stop the turntable; it ends when told (below). Not a
    # session of its own: with autogroup scheduling a session is a CPU share of its own, which
    # changes what a busy host gives the run (loaded suite runs then had heartbeat trips)
    proc = subprocess.Popen([sys.executable, "-m", "rishw", "emulate", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            process_group=0, preexec_fn=functools.partial(_end_with, os.getpid()))
    stderr: list[str] = []
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_pump, args=(proc.stderr, stderr.append), daemon=True).start()
    threading.Thread(target=_pump, args=(proc.stdout, lines.put), daemon=True).start()
    try:
        try:
            line = lines.get(timeout=start_timeout)
        except queue.Empty:
            raise RuntimeError(f"rishw emulate did not start within {start_timeout:g} s: {''.join(stderr)}") from None
        if not line.strip():
            raise RuntimeError(f"rishw emulate did not start: {''.join(stderr)}")
        yield json.loads(line), proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
