"""SIGINT, SIGTERM and SIGHUP as one exception in the main thread, so every `with` block that
holds moving hardware unwinds through its stop; a second signal while stopping is ignored."""

from __future__ import annotations

import signal
import sys
from contextlib import contextmanager

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
ESTOP = signal.SIGUSR1  # the daemon's emergency stop of a `rishw run`: quick stop, not a halt


class Interrupted(KeyboardInterrupt):
    """A signal asked us to end: a KeyboardInterrupt, so `except Exception` does not swallow it."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.signal_name = "emergency stop" if signum == ESTOP else signal.Signals(signum).name
        super().__init__(self.signal_name)

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


@contextmanager
def signals_raise(signals=SIGNALS):
    """Within the block, the first of `signals` raises Interrupted; later ones only say we are stopping."""
    raised = []

    def handler(signum, frame):
        if raised:
            print(f"{signal.Signals(signum).name} again: still stopping the turntable", file=sys.stderr)
            return
        raised.append(signum)
        raise Interrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
