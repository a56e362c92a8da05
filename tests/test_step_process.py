"""The step processes of host timing, on their own: two of them, one port (a pipe here, read
back), each step written once. The port's bytes are the truth: what was written, and in what
order."""

from __future__ import annotations

import json
import mmap
import os
import select
import signal
import subprocess
import sys
import time

import pytest

from rishw.drivers.port_write import write_bounded
from rishw.errors import ConfigError
from rishw.realtime import step_process
from rishw.session.host_timing import step_cpus

STEPS = 40
PERIOD_NS = 3_000_000


def frame(k: int) -> bytes:
    return b"step%04d" % k


class StepProcesses:
    """Step processes writing to one pipe, as host timing starts them on the RIS port."""

    def __init__(self, cpus: list[int], claimed: tuple[int, ...] = ()) -> None:
        """`claimed`: steps claimed as by a twin that then never ran."""
        self.port_r, port_w = os.pipe()
        rep_r, rep_w = os.pipe()
        claims = os.memfd_create("test-shared")
        os.ftruncate(claims, 8 + STEPS)  # step_process.Shared: next, then a claim byte per step
        with mmap.mmap(claims, 0) as state:
            for k in claimed:
                state[8 + k] = 1
        self.procs, self.commands = [], []
        for cpu in cpus:
            cmd_r, cmd_w = os.pipe()
            self.procs.append(subprocess.Popen(
                [sys.executable, "-m", "rishw.realtime.step_process", str(port_w), str(cmd_r), str(rep_w),
                 str(claims), str(cpu)], pass_fds=(port_w, cmd_r, rep_w, claims)))
            os.close(cmd_r)
            self.commands.append(cmd_w)
        for fd in (port_w, rep_w, claims):
            os.close(fd)
        self.replies = os.fdopen(rep_r, "rb", buffering=0)  # unbuffered: select sees every line
        for _ in cpus:
            assert select.select([self.replies], [], [], 10.0)[0], "a step process did not start"
            assert json.loads(self.replies.readline())["ready"]

    def send_steps(self, period_ns: int = PERIOD_NS, ahead_ns: int = 100_000_000) -> None:
        t0 = time.monotonic_ns() + ahead_ns
        lines = b"".join(json.dumps({"k": k, "deadline_ns": t0 + k * period_ns, "frame": frame(k).hex()}).encode()
                         + b"\n" for k in range(STEPS)) + b'{"end": true}\n'
        for fd in self.commands:
            os.write(fd, lines)

    def finish(self) -> tuple[bytes, list[dict]]:
        """What reached the port, and the replies, once every process has ended."""
        for proc in self.procs:
            proc.wait(timeout=20)
        for fd in self.commands:
            os.close(fd)
        written = b""
        while chunk := os.read(self.port_r, 65536):
            written += chunk
        os.close(self.port_r)
        replies = [json.loads(line) for line in self.replies.read().splitlines()]
        self.replies.close()
        return written, replies


def cpus(n: int) -> list[int]:
    allowed = sorted(os.sched_getaffinity(0))
    return (allowed * n)[-n:]  # on a one-CPU host both on it: the claims still decide


def test_two_step_processes_write_each_step_once_and_in_order():
    procs = StepProcesses(cpus(2))
    procs.send_steps()
    written, replies = procs.finish()
    assert written == b"".join(frame(k) for k in range(STEPS))
    assert sorted(r["k"] for r in replies) == list(range(STEPS)), "one reply per step, from its writer"


def test_a_step_its_twin_claimed_and_never_wrote_is_taken_over():
    """Step 7 claimed as by a twin that woke and was then not run: the other writes it, once,
    when the claimer should long have written it, and says so."""
    procs = StepProcesses(cpus(1), claimed=(7,))
    procs.send_steps()
    written, replies = procs.finish()
    assert written == b"".join(frame(k) for k in range(STEPS))
    by_k = {r["k"]: r for r in replies}
    assert by_k[7]["took_over"] and by_k[7]["late_ns"] >= step_process.TAKEOVER_NS
    assert not any(r["took_over"] for k, r in by_k.items() if k != 7)


def test_two_watching_one_unwritten_step_write_it_once():
    procs = StepProcesses(cpus(2), claimed=(7,))
    procs.send_steps()
    written, replies = procs.finish()
    assert written == b"".join(frame(k) for k in range(STEPS))
    assert [r["took_over"] for r in replies if r["k"] == 7] == [True]


def test_an_unwritten_earlier_step_is_written_before_the_next():
    """1 ms apart, step 8's claimer wakes before step 7's takeover is due: it writes 7 first."""
    procs = StepProcesses(cpus(1), claimed=(7,))
    procs.send_steps(period_ns=1_000_000)
    written, replies = procs.finish()
    assert written == b"".join(frame(k) for k in range(STEPS))
    assert {r["k"] for r in replies if r["took_over"]} == {7}


def test_a_twin_stopped_mid_run_and_resumed_writes_nothing_twice():
    procs = StepProcesses(cpus(2))
    procs.send_steps()
    time.sleep(0.1 + STEPS * PERIOD_NS / 2e9)  # halfway: it may be spinning for a step it claimed
    procs.procs[0].send_signal(signal.SIGSTOP)
    time.sleep(0.02)  # a few steps: the twin writes them, and the stopped one's claimed step
    procs.procs[0].send_signal(signal.SIGCONT)
    written, replies = procs.finish()
    assert written == b"".join(frame(k) for k in range(STEPS))
    assert sorted(r["k"] for r in replies) == list(range(STEPS))


def test_a_write_late_because_the_process_was_not_run_says_so_and_a_late_hand_over_does_not():
    """woke_late_ns (with cpu_lost_ns) accounts for a process stopped 50 ms mid-run, the steps
    overdue after it too; steps handed over after their instants are late by the hand-over, not
    by a late wake-up."""
    procs = StepProcesses(cpus(1))
    procs.send_steps(ahead_ns=-100_000_000)  # the first 33 steps already 100 ms or less overdue
    written, replies = procs.finish()
    assert written == b"".join(frame(k) for k in range(STEPS))
    late_handover = [r for r in replies if r["received_ns"] > r["write_ns"] - r["late_ns"]]
    assert len(late_handover) >= 30
    for r in late_handover:
        assert r["late_ns"] - r["woke_late_ns"] >= r["received_ns"] - (r["write_ns"] - r["late_ns"]), r

    procs = StepProcesses(cpus(1))
    procs.send_steps(period_ns=10_000_000)  # 0.4 s: a busy test host still stops it mid-run
    time.sleep(0.1 + STEPS * 0.01 / 2)  # halfway
    procs.procs[0].send_signal(signal.SIGSTOP)
    time.sleep(0.05)
    procs.procs[0].send_signal(signal.SIGCONT)
    written, replies = procs.finish()
    assert written == b"".join(frame(k) for k in range(STEPS))
    assert max(r["late_ns"] for r in replies) >= 30_000_000, "the stop made steps late"
    unexplained = [(r["k"], r["late_ns"], r["woke_late_ns"], r["cpu_lost_ns"]) for r in replies
                   if r["late_ns"] - (r["woke_late_ns"] + r["cpu_lost_ns"]) > 1_000_000]
    assert not unexplained, unexplained


def test_a_port_that_drains_nothing_ends_the_write_in_bounded_time():
    """A full output buffer that never empties (a port gone deaf) was waited on for ever, the
    lock held: the write gives up after its timeout and says why (the process then ends)."""
    read_end, full = os.pipe()
    os.set_blocking(full, False)
    try:
        while True:
            os.write(full, b"x" * 65536)
    except BlockingIOError:
        pass
    t0 = time.monotonic()
    assert write_bounded(lambda: full, frame(0), 0.05, 0.05) == "the port took nothing for 0.05 s"
    assert time.monotonic() - t0 < 1.0
    os.close(read_end)
    os.close(full)


def test_step_cpus_by_default_and_as_given_and_refused():
    allowed = sorted(os.sched_getaffinity(0))
    assert step_cpus({}) == allowed[-2:]
    assert step_cpus({"step_cpus": [allowed[0]]}) == [allowed[0]]
    for bad in ([], [allowed[0], allowed[0]], [max(allowed) + 1], "0", [True], [0.5]):
        with pytest.raises(ConfigError, match=r"^\[ris\] step_cpus = .*CPUs this process may run on"):
            step_cpus({"step_cpus": bad})
