"""SIGINT, SIGTERM and SIGHUP as one exception in the main thread, so every `with` block that
holds moving hardware unwinds through its stop; a second signal while stopping is ignored, and
so is a first one that comes while a run is already ending (`stopping()`): an exception there
would cut short the stop it asks for. An emergency stop among them is remembered
(`estop_asked()`), so the run's ending can still make its stop a quick stop."""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
ESTOP = signal.SIGUSR1  # the daemon's emergency stop of a `rishw run`: quick stop, not a halt


class Interrupted(KeyboardInterrupt):
    """A signal asked us to end: a KeyboardInterrupt, so `except Exception` does not swallow it."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        self.signal_name = "emergency stop" if signum == ESTOP else signal.Signals(signum).name
        super().__init__(self.signal_name)
        self.stopped = "nothing had moved"  # what the turntable did, once its driver closed (session.chamber)

    @property
    def ended(self) -> str:
        """Why a run ended, for its summary: a Ctrl-C (and the daemon's abort, the same SIGINT) aborts."""
        return "aborted" if self.signum == signal.SIGINT else self.signal_name

    @property
    def failure(self) -> Exception | None:
        """What failed as the signal came (a port read whose signal was held): the run ends for
        the signal, and says this too, once the turntable is stopped (a log line can block)."""
        return self.__context__ if isinstance(self.__context__, Exception) else None

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


_state = {"stopping": [], "estop": False, "held": 0, "pending": None}


@contextmanager
def stopping(doing: str = "stopping the turntable"):
    """Within the block (the end of a run: its stop, its cancel, its record; the instruments
    closed), no signal raises; one that comes is told what is still being done."""
    _state["stopping"].append(doing)
    try:
        yield
    finally:
        _state["stopping"].pop()


@contextmanager
def held():
    """Within the block (the main thread's read off a port and its decoding), a first signal is
    held and raised as the block ends: what was read is kept first (a Ctrl-C between a read and
    its decoding lost the LATCHED report of a switch the surface made). Other threads' blocks
    hold nothing: a signal is the main thread's."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state["held"] += 1
    try:
        yield
    finally:
        _state["held"] -= 1
        if not _state["held"] and _state["pending"] is not None:
            signum, _state["pending"] = _state["pending"], None
            raise Interrupted(signum)


def estop_asked() -> bool:
    """Whether an emergency stop came, first or while stopping."""
    return _state["estop"]


@contextmanager
def signals_raise(signals=SIGNALS):
    """Within the block, the first of `signals` raises Interrupted; later ones, and any while
    `stopping()`, only say we are stopping."""
    raised = []
    _state["estop"] = False

    def handler(signum, frame):
        _state["estop"] = _state["estop"] or signum == ESTOP
        if raised or _state["stopping"]:
            try:
                doing = _state["stopping"][-1] if _state["stopping"] else "stopping the turntable"
                print(f"{signal.Signals(signum).name}{' again' if raised else ''}: still {doing}", file=sys.stderr)
            except (OSError, ValueError):
                pass  # a hung-up terminal
            return
        raised.append(signum)
        if _state["held"]:
            _state["pending"] = signum  # raised as the held block ends
            return
        raise Interrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in signals}
    try:
        yield
    finally:
        _state["pending"] = None
        for sig, old in previous.items():
            signal.signal(sig, old)
