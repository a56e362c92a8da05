"""A frame written to a non-blocking port, in bounded time: the RIS step process's writes and
the slcan adapter's. A blocking write to a port that drains nothing (an adapter stalled, a
bridge gone) waits for ever, and a thread or process that must stop the turntable then
never does; a non-blocking one only has to be retried, within limits. Standard library only:
the step process imports it and nothing heavy.
"""

from __future__ import annotations

import os
import select
import time


def ready(fd: int, event: int, timeout_s: float | None) -> bool:
    """poll, not select: a descriptor numbered 1024 or more is valid here too."""
    poller = select.poll()
    poller.register(fd, event)
    return bool(poller.poll(None if timeout_s is None else timeout_s * 1000))


def write_bounded(fd_of, data: bytes, stall_s: float, whole_s: float) -> str | None:
    """Write all of data to the descriptor fd_of() gives, asked before each try (a port closed
    meanwhile, its number reused, is not written; None: closed). None once written, else why
    not: a port that takes no byte for stall_s, or not the whole frame within whole_s, is
    stalled (a thread that merely woke late after a write is not). OSError other than a full
    buffer is raised."""
    data, size = memoryview(data), len(data)
    began = time.monotonic()
    while data:
        fd = fd_of()
        if fd is None:
            return "the port is closed"
        try:
            data = data[os.write(fd, data):]
            continue
        except BlockingIOError:
            pass
        left = whole_s - (time.monotonic() - began)
        if left <= 0 or not ready(fd, select.POLLOUT, min(stall_s, left)):
            if left > stall_s or len(data) == size:
                return f"the port took nothing for {min(stall_s, whole_s):g} s"
            return f"the port took the frame a byte at a time, not whole within {whole_s:g} s"
    return None
