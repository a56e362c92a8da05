"""A step process: writes prepared frames to the RIS port at their deadlines, nothing else.

A process of its own (a thread of the session's would wait for the GIL), SCHED_FIFO, pinned to
its CPU and with its memory locked where permitted (a warning where not). The session runs one
on each of two CPUs (docs/session.md: in a VM the hypervisor now and then takes a CPU for
milliseconds, seldom both at once); both get every step. The first awake for a step claims it,
spins to its instant and writes it; the other wakes TAKEOVER_NS after the instant and writes it
if it is still unwritten (its claimer woke and then was not run). Every write happens under one
lock and moves the shared `next` on (`Shared`), so each step is written once and in order, by
whichever process: one that finds earlier steps unwritten writes them first. A claimer stopped
while it holds the lock cannot be covered, so it takes it only LOCK_AHEAD_NS before the write,
and keeps the kernel's lock path warm while it spins, so that the lock is cheap when taken.
Each receives the steps ahead over a pipe as JSON lines `{"k", "deadline_ns", "frame"}` (a step sent again
replaces its deadline; `{"end": true}` ends it), sleeps to each deadline less SPIN_S, spins the
rest (bounded: never more than SPIN_S under SCHED_FIFO), and writes the frame with one
os.write, `lead_ns` early (the frame's wire time and the device's processing, so the latch, not
the write, lands on the deadline). Its writer answers `{"k", "write_ns", "late_ns",
"received_ns", "woke_late_ns", "cpu_lost_ns", "stolen_ns", "cpu", "took_over"}` for each step,
in one write to the shared reply pipe (a line is under PIPE_BUF: the two never interleave). A
late write says why: `received_ns` is when its last command arrived (the session handed it over
late); `woke_late_ns` how long after its wake-up for the step was due (or it had the step, if
later) its writer got to it, which under SCHED_FIFO only the host makes, the commands read
meanwhile taking microseconds (a pause, and the steps overdue after it; the twin did not write
them first: neither ran, the whole VM paused, as traced here; docs/session.md); `cpu_lost_ns`
the time between the wake-up and the write that this process, spinning, did not run (its CPU
time against the wall: the CPU was taken, in a VM by the hypervisor, whose steal the kernel
keeps out of a task's CPU time); `stolen_ns` the hypervisor's steal on this process's CPU from
its last sleep to the write (/proc/stat, in whole ticks of 10 ms: a late wake-up no process can
prevent). A step already late is still written, at once, and its lateness reported.
Deadlines are absolute CLOCK_MONOTONIC instants from the session's one origin: nothing
accumulates.

    python -m rishw.realtime.step_process PORT_FD COMMAND_FD REPLY_FD SHARED_FD CPU
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import mmap
import os
import select
import sys
import time
from dataclasses import dataclass

from rishw.drivers.port_write import write_bounded

SPIN_S = 0.001
LOCK_AHEAD_NS = 30_000  # the claimer takes the lock this long before its write
WARM_STOP_NS = 200_000  # and keeps the lock's path warm until this long before that (Shared.warm)
TAKEOVER_NS = 40_000  # a step still unwritten this long after its instant: the twin writes it
WRITE_TIMEOUT_S = 1.0  # a port that takes no byte of a frame this long: said, and the process ends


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


@dataclass
class Step:
    at_ns: int  # the write instant: the deadline less the lead
    frame: bytes
    received_ns: int
    mine: bool | None = None  # claimed by this process at its wake-up for it (None: not yet asked)


class Shared:
    """What the step processes share, in a memfd, read and changed only under a POSIX lock on it
    (released when a process ends, so a dead twin never holds it): the next step to write, and a
    claim byte per step. Every write happens under the lock and moves `next` on, so each step is
    written once and in order whoever writes it; a claim only says who wakes to spin for it."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.mem = mmap.mmap(fd, 0)
        self.warm_byte = 1 + os.getpid()  # a byte of its own: the twin never holds it

    @contextlib.contextmanager
    def locked(self):
        fcntl.lockf(self.fd, fcntl.LOCK_EX, 1)  # byte 0: the lock
        try:
            yield
        finally:
            fcntl.lockf(self.fd, fcntl.LOCK_UN, 1)

    def warm(self) -> None:
        """Lock and unlock a byte no other process locks: the kernel's lock path, cold after a
        sleep (20-25 us median here after 60 ms idle), then takes 3-5 us when the lock is taken.
        Now and then a call takes 50-150 us, so the warming stops WARM_STOP_NS before the lock."""
        with contextlib.suppress(OSError):
            fcntl.lockf(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB, 1, self.warm_byte)
            fcntl.lockf(self.fd, fcntl.LOCK_UN, 1, self.warm_byte)

    @property
    def next(self) -> int:  # under the lock
        return int.from_bytes(self.mem[:8], "little")

    @next.setter
    def next(self, k: int) -> None:
        self.mem[:8] = k.to_bytes(8, "little")

    def claim(self, k: int) -> tuple[bool, int]:
        """Whether step k is this process's to spin for, and the next step to write."""
        with self.locked():
            mine = not self.mem[8 + k]
            self.mem[8 + k] = 1
            return mine, self.next


class StepWriter:
    def __init__(self, port_fd: int, shared: Shared, reply, cpu: int) -> None:
        self.port_fd, self.shared, self.reply, self.cpu = port_fd, shared, reply, cpu
        self.steal = StealClock()  # after the pinning: the CPU it reads is this process's
        self.pending: dict[int, Step] = {}

    def due_ns(self, k: int) -> int:
        """When to wake for step k: SPIN_S before it if this process spins for it (or may), else
        TAKEOVER_NS after it, to write it if its claimer has not."""
        step = self.pending[k]
        return step.at_ns - int(SPIN_S * 1e9) if step.mine is not False else step.at_ns + TAKEOVER_NS

    def act(self, k: int, slept_steal_ns: int) -> None:
        """Woken for step k: claim it and spin, or write it if it is still unwritten."""
        woke_ns, woke_cpu_ns = time.monotonic_ns(), time.thread_time_ns()
        step = self.pending[k]
        woke_late_ns = max(0, woke_ns - max(self.due_ns(k), step.received_ns))
        if step.mine is None:
            step.mine, next_k = self.shared.claim(k)
            if next_k > k or not step.mine:
                self._forget(next_k)  # written already, or the twin's: watch it
                return
            while time.monotonic_ns() < step.at_ns - LOCK_AHEAD_NS - WARM_STOP_NS:  # at most SPIN_S
                self.shared.warm()
            while time.monotonic_ns() < step.at_ns - LOCK_AHEAD_NS:
                pass
        replies = []
        with self.shared.locked():  # taken LOCK_AHEAD_NS early: its cost stays off the write
            for j in range(self.shared.next, k + 1):  # the overdue ones the twin has not written first
                earlier = self.pending.get(j)
                if earlier is None:  # never, by the session's window: the order cannot be kept
                    self.reply({"error": f"step {j} was never handed over, step {k} is due"})
                    raise SystemExit(2)
                while time.monotonic_ns() < earlier.at_ns:
                    pass
                write_ns = time.monotonic_ns()
                why = write_bounded(lambda: self.port_fd, earlier.frame, WRITE_TIMEOUT_S, WRITE_TIMEOUT_S)
                if why is not None:
                    self.reply({"error": f"step {j} not written to the RIS port: {why}"})
                    raise SystemExit(2)
                self.shared.next = j + 1
                replies.append((j, earlier, write_ns, time.thread_time_ns()))  # CPU time after the write: off it
            next_k = self.shared.next
        for j, done, write_ns, cpu_ns in replies:
            self.reply({"k": j, "write_ns": write_ns, "late_ns": write_ns - done.at_ns, "received_ns": done.received_ns,
                        "woke_late_ns": woke_late_ns,
                        "cpu_lost_ns": max(0, (write_ns - woke_ns) - (cpu_ns - woke_cpu_ns)),
                        "stolen_ns": self.steal.now_ns() - slept_steal_ns, "cpu": self.cpu,
                        "took_over": not done.mine})
        self._forget(next_k)

    def _forget(self, next_k: int) -> None:
        for j in [j for j in self.pending if j < next_k]:
            del self.pending[j]


def run(port_fd: int, command_fd: int, reply_fd: int, shared_fd: int, cpu: int) -> None:
    def reply(msg: dict) -> None:
        os.write(reply_fd, (json.dumps(msg) + "\n").encode())

    reply({"ready": True, "missing": _realtime(cpu), "cpu": cpu})
    writer = StepWriter(port_fd, Shared(shared_fd), reply, cpu)
    pending = writer.pending
    buffer = b""
    ended = False
    while not (ended and not pending):
        soonest = min(pending, key=writer.due_ns) if pending else None
        slept_steal_ns = writer.steal.now_ns() if soonest is not None else 0
        wait_s = 0.1 if soonest is None else max(0.0, (writer.due_ns(soonest) - time.monotonic_ns()) / 1e9)
        if select.select([command_fd], [], [], wait_s)[0]:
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
                else:  # a step sent again (a new instant) keeps what this process knows of its claim
                    old = pending.get(msg["k"])
                    pending[msg["k"]] = Step(msg["deadline_ns"] - msg.get("lead_ns", 0), bytes.fromhex(msg["frame"]),
                                             received_ns, old.mine if old else None)
        elif soonest is not None:
            writer.act(soonest, slept_steal_ns)


if __name__ == "__main__":
    run(*(int(a) for a in sys.argv[1:6]))
