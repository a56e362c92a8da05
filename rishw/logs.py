"""structlog set-up: a console renderer on stderr for people, JSON lines for run files.

A run's event log is a sink (`add_sink`): it receives every event at info and above, whatever
the console shows (`--quiet` quiets the console, not the run's record).
"""

from __future__ import annotations

import logging
import sys
from datetime import datetime, timezone

import structlog

_sinks: list = []
_LEVELS = {name: getattr(logging, name.upper()) for name in ("debug", "info", "warning", "error", "critical")}


class _CurrentStderr:
    """sys.stderr as it is at each write (tests and daemons swap it), not as it was at set-up.
    A console that is gone (a hung-up terminal: EIO, a closed pipe) is not an error: a log line
    is often written on the way to stopping the turntable, and must never stop the stopping."""

    def write(self, text: str) -> int:
        try:
            return sys.stderr.write(text)
        except (OSError, ValueError):
            return len(text)

    def flush(self) -> None:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass


def add_sink(fn) -> None:
    """fn(event_dict) for every event logged from now on (a copy; keep it short)."""
    _sinks.append(fn)


def remove_sink(fn) -> None:
    if fn in _sinks:
        _sinks.remove(fn)


def _sink_failed(sink, exc: Exception) -> None:
    """Said once per sink on the console (the sink is what failed)."""
    if getattr(sink, "rishw_failed", False):
        return
    try:
        sink.rishw_failed = True
    except AttributeError:
        pass
    _CurrentStderr().write(f"rishw: the run's event log could not be written ({type(exc).__name__}: {exc}); "
                           f"events from now on may be missing from it\n")


def _tee(console_level: int = 0):
    def tee(logger, method, event_dict):
        if _sinks:
            record = {"level": method, **event_dict}
            record.setdefault("timestamp", datetime.now(timezone.utc).isoformat())
            for sink in list(_sinks):
                try:
                    sink(record)
                except Exception as exc:  # noqa: BLE001 - a full disk must not stop the stopping
                    _sink_failed(sink, exc)
        if _LEVELS.get(event_dict.get("level", method), logging.INFO) < console_level:
            raise structlog.DropEvent
        return event_dict
    tee.rishw_tee = True
    return tee


def ensure_sinks_fed() -> None:
    """Sinks receive events even where structlog was set up by someone else (a script, a test):
    the tee goes first in its processors if it is not there yet."""
    processors = structlog.get_config()["processors"]
    if not any(getattr(p, "rishw_tee", False) for p in processors):
        structlog.configure(processors=[_tee()] + list(processors))


def configure(level: str = "info", json: bool = False, stream=None) -> None:
    console_level = getattr(logging, level.upper())
    processors = [structlog.processors.add_log_level, structlog.processors.TimeStamper(fmt="iso", utc=True),
                  _tee(console_level)]
    renderer = structlog.processors.JSONRenderer() if json else structlog.dev.ConsoleRenderer(colors=False)
    logging.basicConfig(level=logging.WARNING, stream=_CurrentStderr(), force=True,
                        format="%(asctime)s [%(levelname)-7s] %(name)s: %(message)s")  # canopen, pyvisa
    structlog.configure(
        processors=processors + [renderer],
        wrapper_class=structlog.make_filtering_bound_logger(min(console_level, logging.INFO)),
        logger_factory=structlog.PrintLoggerFactory(stream or _CurrentStderr()),
        cache_logger_on_first_use=False,
    )
