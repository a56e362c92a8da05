"""The daemon's live events (steps, levels, angles, state changes): published from threads,
streamed to every subscriber of the API's Server-Sent Events. A slow subscriber loses its
oldest events (its queue is bounded), never blocks a publisher."""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from collections import deque

SUBSCRIBER_QUEUE = 1000
RECENT = 200  # kept for a new subscriber's first look


class EventHub:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscribers: list[tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = []
        self.recent: deque = deque(maxlen=RECENT)
        self._ids = itertools.count(1)

    def publish(self, kind: str, **data) -> None:
        closed = []
        with self._lock:  # ids in the order every subscriber gets them
            event = {**data, "id": next(self._ids), "type": kind, "t": time.time()}  # the stream's own keys win
            self.recent.append(event)
            for loop, q in self._subscribers:
                try:
                    loop.call_soon_threadsafe(_put, q, event)
                except RuntimeError:  # that loop has closed
                    closed.append(q)
        for q in closed:
            self.unsubscribe(q)

    def subscribe(self) -> tuple[asyncio.Queue, list[dict]]:
        """A queue of the events from now on, and the recent ones before them (none in both)."""
        q: asyncio.Queue = asyncio.Queue(SUBSCRIBER_QUEUE)
        with self._lock:
            self._subscribers.append((asyncio.get_running_loop(), q))
            return q, list(self.recent)

    def unsubscribe(self, q: asyncio.Queue) -> None:
        with self._lock:
            self._subscribers = [(lp, s) for lp, s in self._subscribers if s is not q]

    def close(self) -> None:
        """Every stream ends (a None to each subscriber): a server shutting down does not wait on them."""
        with self._lock:
            subscribers, self._subscribers = self._subscribers, []
        for loop, q in subscribers:
            try:
                loop.call_soon_threadsafe(_put, q, None)
            except RuntimeError:
                pass


def _put(q: asyncio.Queue, event) -> None:
    if q.full():
        q.get_nowait()
    q.put_nowait(event)
