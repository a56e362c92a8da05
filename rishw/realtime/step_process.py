"""A step process: writes prepared frames to the RIS port at their deadlines, nothing else.

A process of its own (a thread of the session's would wait for the GIL), SCHED_FIFO, pinned to
its CPU and with its memory locked where permitted (a warning where not). The session runs one
on each of two CPUs (docs/session.md: in a VM the hypervisor now and then takes a CPU for
milliseconds, seldom both at once); both get every step. The first awake for a step claims it
(`Claims`: a byte per step in a file they share) and writes it; the other watches, and writes it
itself if it is not written TAKEOVER_NS after its instant (its claimer woke and then was not
run). Each receives the steps ahead over a pipe as JSON lines `{"k", "deadline_ns", "frame"}` (a
step sent again replaces its deadline; `{"end": true}` ends it), sleeps to each deadline less
SPIN_S, spins the rest (bounded: never more than SPIN_S under SCHED_FIFO), and writes the frame
with one os.write, `lead_ns` early (the frame's wire time and the device's processing, so the
latch, not the write, lands on the deadline). It answers `{"k", "write_ns", "late_ns",
"received_ns", "cpu_lost_ns", "stolen_ns", "cpu", "took_over"}` for each write, in one write to
the shared reply pipe (a line is under PIPE_BUF: the two never interleave). A late write says
why: `received_ns` is when its last command arrived (the session handed it over late);
`cpu_lost_ns` the time between the wake-up and the write that this process, spinning, did not
run (its CPU time against the wall: the CPU was taken, in a VM by the hypervisor, whose steal
the kernel keeps out of a task's CPU time); `stolen_ns` the hypervisor's steal on this process's
CPU from its last sleep to the write (/proc/stat, in whole ticks of 10 ms: a late wake-up no
process can prevent). A step already late is still written, at once, and its lateness reported.
Deadlines are absolute CLOCK_MONOTONIC instants from the session's one origin: nothing
accumulates.

    python -m rishw.realtime.step_process PORT_FD COMMAND_FD REPLY_FD CLAIMS_FD CPU
"""

from __future__ import annotations

import ctypes
import fcntl
import json
import mmap
import os
import select
import sys
import time

SPIN_S = 0.001
TAKEOVER_NS = 100_000  # the twin's claimed step not written this long after its instant: taken over


def _realtime(cpu: int) -> list[str]:
    """What could not be had, for the session's log."""
    missing = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(30))
    except (AttributeError, OSError):
        missing.append("SCHED_FIFO")
    try:
        os.sched_setaffinity(0, {cpu})
    except (AttributeError, OSError):
        missing.append("CPU pinning")
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(3) != 0:  # MCL_CURRENT | MCL_FUTURE
            missing.append("mlockall")
    except (OSError, AttributeError):
        missing.append("mlockall")
    return missing


class StealClock:
    """The hypervisor's steal on this process's CPU, in ns; always 0 if it is not pinned to one
    (the steal of other CPUs says nothing of its own)."""

    def __init__(self) -> None:
        cpus = os.sched_getaffinity(0)
        self.prefix = f"cpu{min(cpus)} ".encode()
        self.tick_ns = 1_000_000_000 // os.sysconf("SC_CLK_TCK")
        try:
            self.fd = os.open("/proc/stat", os.O_RDONLY) if len(cpus) == 1 else None
        except OSError:
            self.fd = None

    def now_ns(self) -> int:
        if self.fd is None:
            return 0
        stat = os.pread(self.fd, 1 << 16, 0)
        start = stat.find(self.prefix)
        fields = stat[start:stat.find(b"\n", start)].split()
        return int(fields[8]) * self.tick_ns if start >= 0 and len(fields) > 8 else 0


FREE, CLAIMED, WRITTEN = 0, 1, 2


class Claims:
    """Which steps are taken: a byte per step in the file the step processes share. Claiming
    and taking over are decided under a POSIX lock on it (released when a process ends, so a
    dead twin never holds it; held for two memory accesses, so a wait for it is microseconds)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.state = mmap.mmap(fd, 0)

    def _move(self, k: int, old: int, new: int) -> bool:
        fcntl.lockf(self.fd, fcntl.LOCK_EX)
        try:
            if self.state[k] != old:
                return False
            self.state[k] = new
            return True
        finally:
            fcntl.lockf(self.fd, fcntl.LOCK_UN)

    def claim(self, k: int) -> bool:
        """Step k is this process's to write, claimed at its wake-up (not already the twin's)."""
        return self._move(k, FREE, CLAIMED)

    def take_over(self, k: int) -> bool:
        """The twin claimed step k and has not written it TAKEOVER_S after its instant: ours."""
        return self._move(k, CLAIMED, WRITTEN)

    def still_ours(self, k: int) -> bool:
        """After the spin, without the lock (a system call there costs microseconds of lateness):
        a twin taking over at the same instant writes the same frame, and the controller answers
        the second from its retransmission memory and does not execute it (PROTOCOL.md)."""
        if self.state[k] != CLAIMED:
            return False
        self.state[k] = WRITTEN
        return True


def run(port_fd: int, command_fd: int, reply_fd: int, claims_fd: int, cpu: int) -> None:
    def reply(msg: dict) -> None:
        os.write(reply_fd, (json.dumps(msg) + "\n").encode())

    reply({"ready": True, "missing": _realtime(cpu), "cpu": cpu})
    steal = StealClock()  # after the pinning: the CPU it reads is this process's
    claims = Claims(claims_fd)
    pending: dict[int, list] = {}  # k -> [write_at_ns, frame, received_ns, watching (the twin's claim)]
    buffer = b""
    ended = False
    while not (ended and not pending):
        soonest = min(pending.items(), key=lambda kv: _due(kv[1])) if pending else None
        slept_steal_ns = steal.now_ns() if soonest is not None else 0
        wait_s = 0.1 if soonest is None else max(0.0, (_due(soonest[1]) - time.monotonic_ns()) / 1e9
                                                      - (0 if soonest[1][3] else SPIN_S))
        readable, _, _ = select.select([command_fd], [], [], wait_s)
        if readable:
            chunk = os.read(command_fd, 65536)
            if not chunk:
                return  # the session is gone: write nothing more
            received_ns = time.monotonic_ns()
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                msg = json.loads(line)
                if msg.get("end"):
                    ended = True
                else:
                    pending[msg["k"]] = [msg["deadline_ns"] - msg.get("lead_ns", 0), bytes.fromhex(msg["frame"]),
                                         received_ns, False]
            continue  # the soonest may have changed
        if soonest is None:
            continue
        k, (at_ns, frame, received_ns, watching) = soonest
        woke_ns, woke_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        if watching:
            del pending[k]
            if not claims.take_over(k):
                continue  # written by the twin
        elif not claims.claim(k):  # at the wake-up: its few us (more after a spin) stay off the write
            pending[k][3] = True  # the twin's: watch that it writes it
            continue
        else:
            del pending[k]
            while time.monotonic_ns() < at_ns:  # at most SPIN_S: the sleep above ended SPIN_S before
                pass
            if not claims.still_ours(k):
                continue  # taken over by the twin while this process was not running
        write_ns = time.monotonic_ns()
        cpu_lost_ns = max(0, (write_ns - woke_ns) - (time.thread_time_ns() - woke_cpu_ns))
        _write(port_fd, frame)
        reply({"k": k, "write_ns": write_ns, "late_ns": write_ns - at_ns, "received_ns": received_ns,
               "cpu_lost_ns": cpu_lost_ns, "stolen_ns": steal.now_ns() - slept_steal_ns, "cpu": cpu,
               "took_over": watching})


def _due(step: list) -> int:
    """When to act on a pending step: at its write instant, or, watching the twin's claim, when
    the twin should have written it."""
    return step[0] + (TAKEOVER_NS if step[3] else 0)


def _write(port_fd: int, frame: bytes) -> None:
    while frame:  # one write; a full output buffer (never, for one frame) takes more
        try:
            frame = frame[os.write(port_fd, frame):]
        except BlockingIOError:
            select.select([], [port_fd], [], 0.01)


if __name__ == "__main__":
    run(*(int(a) for a in sys.argv[1:6]))
