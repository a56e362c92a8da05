"""Start `rishw emulate` as a process of its own and read its endpoints line (no sleeps)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from contextlib import contextmanager


@contextmanager
def emulator(*args: str, timeout: float = 30.0):
    proc = subprocess.Popen([sys.executable, "-m", "rishw", "emulate", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"rishw emulate did not start: {proc.stderr.read()}")
        yield json.loads(line), proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
