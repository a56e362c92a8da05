"""The step process: writes prepared frames to the RIS port at their deadlines, nothing else.

A process of its own (a thread of the session's would wait for the GIL), SCHED_FIFO, pinned to
one CPU and with its memory locked where permitted (a warning where not). It receives steps
ahead over a pipe as JSON lines `{"k", "deadline_ns", "frame"}` (a step sent again replaces
its deadline; `{"end": true}` ends it), sleeps to each deadline less SPIN_S, spins the rest
(bounded: never more than SPIN_S under SCHED_FIFO), and writes the frame with one os.write,
`lead_ns` early (the frame's wire time and the device's processing, so the latch, not the
write, lands on the deadline). It answers `{"k", "write_ns", "late_ns"}` for each write. A
step already late is still written, at once, and its lateness reported. Deadlines are absolute
CLOCK_MONOTONIC instants from the session's one origin: nothing accumulates.

    python -m rishw.realtime.step_process PORT_FD COMMAND_FD REPLY_FD
"""

from __future__ import annotations

import ctypes
import json
import os
import select
import sys
import time

SPIN_S = 0.001


def _realtime() -> list[str]:
    """What could not be had, for the session's log."""
    missing = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(30))
    except (AttributeError, OSError):
        missing.append("SCHED_FIFO")
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
    except (AttributeError, OSError):
        missing.append("CPU pinning")
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(3) != 0:  # MCL_CURRENT | MCL_FUTURE
            missing.append("mlockall")
    except (OSError, AttributeError):
        missing.append("mlockall")
    return missing


def run(port_fd: int, command_fd: int, reply_fd: int) -> None:
    reply = os.fdopen(reply_fd, "w", buffering=1)
    reply.write(json.dumps({"ready": True, "missing": _realtime()}) + "\n")
    pending: dict[int, tuple[int, bytes]] = {}  # k -> (write_at_ns, frame)
    buffer = b""
    ended = False
    while not (ended and not pending):
        soonest = min(pending.items(), key=lambda kv: kv[1][0]) if pending else None
        wait_s = 0.1 if soonest is None else max(0.0, (soonest[1][0] - time.monotonic_ns()) / 1e9 - SPIN_S)
        readable, _, _ = select.select([command_fd], [], [], wait_s)
        if readable:
            chunk = os.read(command_fd, 65536)
            if not chunk:
                return  # the session is gone: write nothing more
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                msg = json.loads(line)
                if msg.get("end"):
                    ended = True
                else:
                    pending[msg["k"]] = (msg["deadline_ns"] - msg.get("lead_ns", 0), bytes.fromhex(msg["frame"]))
            continue  # the soonest may have changed
        if soonest is None:
            continue
        k, (at_ns, frame) = soonest
        while time.monotonic_ns() < at_ns:  # at most SPIN_S: the sleep above ended SPIN_S before
            pass
        write_ns = time.monotonic_ns()
        while frame:  # one write; a full output buffer (never, for one frame) takes more
            try:
                frame = frame[os.write(port_fd, frame):]
            except BlockingIOError:
                select.select([], [port_fd], [], 0.01)
        del pending[k]
        reply.write(json.dumps({"k": k, "write_ns": write_ns, "late_ns": write_ns - at_ns}) + "\n")


if __name__ == "__main__":
    run(*(int(a) for a in sys.argv[1:4]))
