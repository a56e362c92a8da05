"""The clock keeper: TIME round trips with the RIS controller for as long as it is connected.

A device-timed run converts host instants to the controller's clock through a fit of its TIME
replies, and that fit needs history (docs/ris.md: about 20 s at 20 exchanges a second for an
error under 50 us). So the keeper runs from connection on, in a thread of its own, and a run
waits until `history_s` is long enough. It is the one user of the port besides the session,
which takes `port_lock` for every request it makes (the driver itself is single-threaded).
"""

from __future__ import annotations

import threading
import time

import structlog

from rishw.drivers.clock_sync import ClockFit
from rishw.drivers.ris import RisController, RisError

log = structlog.get_logger("rishw.clock")
# the fit of 60 s of history holds the GIL for milliseconds; four a second keep it fresh (a line:
# it extrapolates), twenty a second, under the port lock, delayed 5 ms bookings by tens of ms
FIT_EVERY = 5


class ClockKeeper:
    def __init__(self, ris: RisController, rate_hz: float = 20.0) -> None:
        self.ris = ris
        self.period_s = 1.0 / rate_hz
        self.port_lock = threading.RLock()
        self.error: str | None = None  # the last failure, cleared by the next good exchange
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "ClockKeeper":
        self._thread = threading.Thread(target=self._keep, name="ris-clock-keeper", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)

    def __enter__(self) -> "ClockKeeper":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def fit(self) -> ClockFit | None:
        return self.ris.clock

    def _recent(self) -> list:
        """The round trips the next fit keeps: a host-timed run holds the port for minutes, and
        what came before it is older than the history's window."""
        history = self.ris.clock_history
        since = time.monotonic_ns() - history.window_ns
        return [s for s in list(history.samples) if s[0] >= since]  # list(): one step, while the keeper appends

    @property
    def history_s(self) -> float:
        samples = self._recent()
        return (samples[-1][0] - samples[0][0]) / 1e9 if len(samples) >= 2 else 0.0

    def _keep(self) -> None:
        next_at = time.monotonic()
        exchanges = 0
        while not self._stop.is_set():
            try:
                with self.port_lock:
                    self.ris.exchange_time(1 if len(self._recent()) >= 2 else 2)  # a fit needs two
                exchanges += 1
                if self.ris.clock is None or exchanges % FIT_EVERY == 0 or self.error:
                    self.ris.refit_clock()  # outside the port lock: the session's bookings wait for it
                self.error = None
            except Exception as exc:  # noqa: BLE001 - a lost port too: reported once, retried, never a dead thread
                text = str(exc) if isinstance(exc, RisError) else f"{type(exc).__name__}: {exc}"
                if self.error is None:
                    log.warning("ris clock exchange failed; retrying", error=text)
                self.error = text
            next_at = max(next_at + self.period_s, time.monotonic())
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    def wait_ready(self, history_s: float, timeout_s: float, on_wait=None) -> ClockFit:
        """Block until the fit spans history_s (on_wait(seconds so far) about once a second)."""
        deadline = time.monotonic() + timeout_s
        last_said = 0.0
        while self.history_s < history_s or self.fit is None:
            now = time.monotonic()
            if now > deadline:
                raise RisError(f"the RIS controller's clock fit has {self.history_s:.1f} s of history after "
                               f"{timeout_s:g} s, {history_s:g} s needed ({self.error or 'replies too few'}); "
                               f"check the RIS link")
            if on_wait is not None and now - last_said >= 1.0:
                on_wait(self.history_s)
                last_said = now
            time.sleep(0.05)
        return self.fit
