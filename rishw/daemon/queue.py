"""The sessions waiting, and the history of those that ran: the daemon's one shared state.

Items are submitted as a preset name, TOML text or a JSON object, each checked as `rishw run`
checks a session file before it is queued. `uid` changes with every change, so a client knows
when to fetch again (bluesky-queueserver's plan_queue_uid).
"""

from __future__ import annotations

import itertools
import threading
import time
import tomllib
import uuid
from dataclasses import dataclass, field

from rishw.errors import ConfigError
from rishw.session import spec as session_spec

HISTORY = 1000  # finished items kept


@dataclass
class Item:
    id: str
    spec: session_spec.SessionSpec
    submitted: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    ended: str | None = None  # "done", "aborted", "SIGTERM", "fault: ...", "failed: ..."
    run: str | None = None  # the run directory

    def to_json(self) -> dict:
        return {"id": self.id, "name": self.spec.name, "plan": self.spec.plan, "session": self.spec.to_json(),
                "submitted": self.submitted, "started": self.started, "finished": self.finished,
                "ended": self.ended, "run": self.run}


def spec_of(body: dict) -> session_spec.SessionSpec:
    """A session from a request: {"preset": NAME} or {"toml": TEXT} or {"session": {...}}."""
    given = [k for k in ("preset", "toml", "session") if k in body]
    if len(given) != 1 or set(body) - {"preset", "toml", "session"}:
        raise ConfigError('give exactly one of "preset" (a name), "toml" (a session file\'s text) or "session" '
                          '(its keys as a JSON object)')
    key = given[0]
    value = body[key]
    if key == "preset":
        if not isinstance(value, str) or value not in session_spec.presets():
            raise ConfigError(f"preset {value!r}: no such preset; presets: {', '.join(sorted(session_spec.presets()))}")
        return session_spec.load(value)
    if key == "toml":
        if not isinstance(value, str):
            raise ConfigError('"toml" must be the text of a session file')
        try:
            data = tomllib.loads(value)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"session TOML: not valid TOML ({exc})") from None
        except RecursionError:
            raise ConfigError("session TOML: nested too deep") from None
        return session_spec.from_dict(data, "session")
    if not isinstance(value, dict):
        raise ConfigError('"session" must be a JSON object of session keys')
    return session_spec.from_dict(value, "session")


class SessionQueue:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.items: list[Item] = []
        self.history: list[Item] = []
        self.running: Item | None = None
        self.uid = uuid.uuid4().hex
        self._ids = itertools.count(1)

    def _touch(self) -> None:
        self.uid = uuid.uuid4().hex
        self.changed.notify_all()

    def add(self, spec: session_spec.SessionSpec, position: int | None = None) -> Item:
        with self.lock:
            item = Item(f"q{next(self._ids)}", spec)
            self.items.insert(len(self.items) if position is None else position, item)
            self._touch()
            return item

    def _find(self, item_id: str) -> Item:
        for item in self.items:
            if item.id == item_id:
                return item
        raise KeyError(item_id)

    def remove(self, item_id: str) -> Item:
        with self.lock:
            item = self._find(item_id)
            self.items.remove(item)
            self._touch()
            return item

    def move(self, item_id: str, position: int) -> Item:
        with self.lock:
            item = self._find(item_id)
            self.items.remove(item)
            self.items.insert(max(0, min(position, len(self.items))), item)
            self._touch()
            return item

    def clear(self) -> int:
        with self.lock:
            n = len(self.items)
            self.items.clear()
            self._touch()
            return n

    def take(self, when=lambda: True) -> Item | None:
        """The next item, now running (None: the queue is empty, or `when()`, asked under the
        queue's lock, is false)."""
        with self.lock:
            if not self.items or not when():
                return None
            self.running = self.items.pop(0)
            self.running.started = time.time()
            self._touch()
            return self.running

    def finish(self, item: Item, ended: str, run: str | None) -> None:
        with self.lock:
            item.finished, item.ended, item.run = time.time(), ended, run
            self.history.append(item)
            del self.history[:-HISTORY]
            self.running = None
            self._touch()

    def snapshot(self) -> dict:
        with self.lock:
            return {"uid": self.uid, "items": [i.to_json() for i in self.items],
                    "running": self.running.to_json() if self.running else None}
