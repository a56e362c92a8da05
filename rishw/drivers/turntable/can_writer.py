"""One writer of the CAN bus: while the SYNC/heartbeat thread runs, every frame goes out from it.

canopen's `Network.send_message` holds one lock around `bus.send`. An SDO caller of normal
priority that a busy host preempted while holding that lock kept our SCHED_FIFO heartbeat
waiting for up to 381 ms (a priority inversion; the drive's heartbeat consumer then tripped).
Here other threads hand their frames to the writer thread and wait for it (bounded), so the
heartbeat never waits for a thread of lower priority. canopen documents `send_message` as the
method to override for this.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

import can
import canopen


@dataclass
class _Frame:
    can_id: int
    data: bytes
    remote: bool
    done: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None


class OneWriterNetwork(canopen.Network):
    HANDOFF_TIMEOUT_S = 1.0  # the writer sends within a few ms; longer means it is gone

    def __init__(self, bus=None) -> None:
        super().__init__(bus)
        self._outbox: queue.SimpleQueue[_Frame] = queue.SimpleQueue()
        self._handoff = threading.Lock()
        self._writer: int | None = None  # thread ident of the writer, while it runs

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        with self._handoff:
            handed = self._writer not in (None, threading.get_ident())
            if handed:
                frame = _Frame(can_id, bytes(data), remote)
                self._outbox.put(frame)
        if not handed:
            return super().send_message(can_id, data, remote)
        if not frame.done.wait(self.HANDOFF_TIMEOUT_S):
            raise can.CanOperationError(f"the CAN writer thread did not send within {self.HANDOFF_TIMEOUT_S:g} s")
        if frame.error is not None:
            raise frame.error

    def become_writer(self) -> None:
        """From now on frames of other threads are sent by the calling thread (`write_until`)."""
        with self._handoff:
            self._writer = threading.get_ident()

    def stop_writing(self) -> None:
        """Every thread sends its own frames again; those already handed over are sent now."""
        with self._handoff:
            self._writer = None
        while True:
            try:
                self._send(self._outbox.get_nowait())
            except queue.Empty:
                return

    def write_until(self, deadline_ns: int) -> None:
        """Send the frames handed over, as they come, until CLOCK_MONOTONIC reaches deadline_ns
        (the writer's sleep between its own frames). At the deadline it returns even if more
        are waiting: a stream of SDOs must not hold back SYNC and the heartbeat."""
        while (left_s := (deadline_ns - time.monotonic_ns()) / 1e9) > 0:
            try:
                frame = self._outbox.get(timeout=left_s)
            except queue.Empty:
                return
            self._send(frame)

    def _send(self, frame: _Frame) -> None:
        try:
            super().send_message(frame.can_id, frame.data, frame.remote)
        except Exception as exc:  # noqa: BLE001 - handed back to the thread that sent it
            frame.error = exc
        frame.done.set()
