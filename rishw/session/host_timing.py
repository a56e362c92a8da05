"""Host timing, for controllers without a timed latch queue: the step processes
(rishw.realtime.step_process, one on each of two CPUs, either writing a step) write
each step's prepared WRITE_ROWS-and-latch frame at its deadline; this side predicts the
deadlines, hands them over ahead, and reads and checks every acknowledgement (its t_us is the
latch instant, in the device clock).

While the steps run, the step processes are the port's only writers: the session holds the port
lock (the clock keeper pauses; its fit carries the ~2 s of a run) and only reads.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import subprocess
import sys
import time

import structlog

from rishw import interrupts
from rishw.drivers.ris import RisError
from rishw.errors import ConfigError
from rishw.session.device_timing import LOOP_S, MIN_LEAD_S, RESCHEDULE_US, TimedSteps

log = structlog.get_logger("rishw.session")

READY_TIMEOUT_S = 10.0
LATE_WRITE_NS = 50_000  # a write this long after its deadline is a late step (the target: 99 % within it)
LAST_ACKS_S = 0.5  # at the end, the ACKs of the last writes are waited for this long (beside the stop)
ACK_WAIT_S = 0.5  # a write unacknowledged this long after its reply was due: its frame or its ACK was lost


def step_cpus(settings: dict) -> list[int]:
    """`[ris] step_cpus`, checked: the CPUs of the step processes (an isolated CPU of a chamber
    host, say); by default the last two this process may run on, or its one."""
    allowed = sorted(os.sched_getaffinity(0))
    cpus = settings.get("step_cpus")
    if cpus is None:
        return allowed[-2:]
    if (not isinstance(cpus, list) or not cpus or not all(type(c) is int for c in cpus)
            or len(set(cpus)) != len(cpus) or any(c not in allowed for c in cpus)):
        raise ConfigError(f"[ris] step_cpus = {cpus!r}: give a list of distinct CPUs this process may run on "
                          f"(of {allowed}); nothing moved")
    return cpus


class HostTimedSteps(TimedSteps):
    def __init__(self, run, fit, processing_delay_s: float = 0.0, cpus: list[int] | None = None) -> None:
        super().__init__(run, fit)
        self.processing_ns = int(processing_delay_s * 1e9)
        self.cpus = cpus or step_cpus({})
        self.prepared = {}
        self.sent_ns: dict[int, int] = {}  # k -> the deadline last handed over
        self.write_at_ns: dict[int, int] = {}  # k -> the write instant last handed over (the deadline less the lead)
        self.ended_ns: int | None = None  # when the step processes were ended
        self.handed: dict[int, object] = {}  # seq -> step, handed over and not yet acknowledged
        self.written: dict[int, object] = {}  # seq -> step, reported written and not yet acknowledged
        self.latest_ack_us = -1  # the device clock of the latest ACK or TIME: an ACK before it is a restart
        self.restart: str | None = None  # how the restart was seen
        self.latest_acked = -1  # the latest step acknowledged: the ones before it not acknowledged were lost
        self._procs: list[subprocess.Popen] = []
        self._commands: list[int] = []  # each step process's command pipe
        self._replies = None
        self.obtained: list[dict] = []  # per step process: its CPU and what of SCHED_FIFO, pinning, mlockall it lacks

    def start(self) -> None:
        """Every frame encoded and the step processes started, before the rotation: on a busy host
        each takes hundreds of ms (encoding 2000 steps: 0.40 s measured beside two CPU hogs; in
        the run, the first 67 steps were late), and at 10 deg/s the pre-roll is half a second."""
        with self.lock:
            prepared = self.ris.prepare(self.run.plan).steps
        if len(prepared) != len(self.steps):
            raise RisError("the prepared frames do not match the plan's steps")
        for step, frame in zip(self.steps, prepared):
            step.seq = frame.seq
            self.prepared[step.index] = frame
        self.ris.foreign = {frame.seq for frame in prepared}  # their ACKs outlive the clock keeper's TIME
        self._start()

    def execute(self, deadline_s: float) -> None:
        with self.lock:
            # the clock keeper pauses from here: an ACK earlier than its last reading is a restart
            samples = self.ris.clock_history.samples
            self.latest_ack_us = samples[-1][2] if samples else -1
            try:
                self._steps(deadline_s)
                self._send({"end": True})
                for cpu, proc in zip(self.cpus, self._procs):
                    try:
                        proc.wait(timeout=2.0)
                    except subprocess.TimeoutExpired:
                        raise RisError(f"the step process on CPU {cpu} did not end after the steps") from None
            finally:
                self.stop_processes()  # at once: what they wrote is read by close(), beside the table's stop

    def stop_processes(self) -> None:
        if self.ended_ns is None and self._procs:
            self.ended_ns = time.monotonic_ns()
        for proc in self._procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        """The step processes ended, on every path (the run's end calls it, with the port lock,
        beside the turntable's stop); what they wrote before is still recorded, with its ACK (an
        abort right after a write left a switch the surface made unrecorded)."""
        self.stop_processes()
        if self._replies is not None and self.sent_ns:
            deadline = time.monotonic() + LAST_ACKS_S
            try:
                self._collect(ended=True)
                while (self.written or self._maybe_written()) and time.monotonic() < deadline:
                    time.sleep(LOOP_S)
                    self._collect(ended=True)
                if self.written:
                    log.warning("steps written and not acknowledged: what the surface shows is not known",
                                steps=sorted(s.index for s in self.written.values()))
                unreported = [s.index for s in self.steps if s.latched_us is not None and s.write_ns is None]
                if unreported:
                    log.warning("steps acknowledged whose writes were never reported (a step process ended "
                                "between its write and its report): switched, the write instants not known",
                                steps=unreported)
            except Exception as exc:  # noqa: BLE001 - the run is ending: said, never hiding why
                log.warning("the step processes' last writes not all recorded", error=str(exc))
        for fd in self._commands:
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._replies is not None:
            self._replies.close()
        self._procs, self._commands, self._replies = [], [], None
        self.ris.foreign = set()

    def _start(self) -> None:
        """A step process on each CPU, all writing to the port and answering on one pipe, and the
        state they share (step_process.Shared: 8 bytes and a byte per step, in a memfd)."""
        rep_r, rep_w = os.pipe()
        self._replies, self._buffer = os.fdopen(rep_r, "rb", buffering=0), b""
        fd = self.ris.port_fd()
        env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
        shared = -1
        try:
            shared = os.memfd_create("rishw-steps")
            os.ftruncate(shared, 8 + len(self.steps))
            for cpu in self.cpus:
                cmd_r, cmd_w = os.pipe()
                self._commands.append(cmd_w)
                os.set_blocking(cmd_w, False)  # a step process that stops reading is a fault, not a hang
                try:
                    self._procs.append(subprocess.Popen(
                        [sys.executable, "-m", "rishw.realtime.step_process", str(fd), str(cmd_r), str(rep_w),
                         str(shared), str(cpu)], pass_fds=(fd, cmd_r, rep_w, shared), env=env,
                        process_group=0))  # a terminal's Ctrl-C is the session's to handle
                finally:
                    os.close(cmd_r)
        finally:
            os.close(rep_w)
            if shared >= 0:
                os.close(shared)
        for _ in self.cpus:
            ready = self._line(READY_TIMEOUT_S)
            if ready is None or not ready.get("ready"):
                ended = [f"CPU {c}: exit status {p.returncode}" for c, p in zip(self.cpus, self._procs)
                         if p.poll() is not None]
                self.close()
                raise RisError(f"the step processes did not start within {READY_TIMEOUT_S:g} s"
                               + (f" ({', '.join(ended)})" if ended else ""))
            self.obtained.append({"cpu": ready["cpu"], "missing": ready["missing"]})
            if ready["missing"]:
                log.warning("step process without " + ", ".join(ready["missing"]) + "; a busy host may delay "
                            "steps (needs CAP_SYS_NICE / CAP_IPC_LOCK)", cpu=ready["cpu"])

    def _send(self, msg: dict) -> None:
        line = (json.dumps(msg) + "\n").encode()  # under PIPE_BUF: written whole or not at all
        for cpu, fd in zip(self.cpus, self._commands):
            try:
                os.write(fd, line)
            except BlockingIOError:
                raise RisError(f"the step process on CPU {cpu} is not reading its steps") from None
            except BrokenPipeError:
                raise RisError(f"the step process on CPU {cpu} ended before the steps were written") from None

    def _line(self, timeout_s: float):
        if not select.select([self._replies], [], [], timeout_s)[0]:
            return None
        return json.loads(self._replies.readline() or b"null")

    def _steps(self, deadline_s: float) -> None:
        wire_ns = {k: int(len(f.frame) * 10e9 / self.ris.baudrate) for k, f in self.prepared.items()}
        while not self.done():
            self.check_deadline(deadline_s, "not acknowledged")
            self.run.check()
            for cpu, proc in zip(self.cpus, self._procs):  # its twin would write on, but it is a fault
                if proc.poll() is not None:
                    self._collect()  # what it said before it ended, if anything
                    raise RisError(f"the step process on CPU {cpu} ended (exit status {proc.returncode}) before "
                                   "the steps were written")
            line = self.fit.line()
            if line is not None:
                now = time.monotonic_ns()
                self._hand_over(self.window(line, now), now, wire_ns)
            read_ns = time.monotonic_ns()  # before the read: an ACK that came meanwhile is read below
            self._collect()
            self._check_acknowledged(read_ns)
            time.sleep(LOOP_S)

    def _check_acknowledged(self, read_ns: int) -> None:
        """A frame lost on the line (the controller drops one with a CRC error unanswered) or its
        ACK lost: the step's switch is not known, and the steps after it write their rows on a
        table that may not be the plan's. The run ends at once, saying so (it went on to the
        table's end before, and failed there): when a later step is acknowledged (the step
        processes write in order, the controller answers in order), or, for the last ones written,
        ACK_WAIT_S after the reply was due. read_ns: when the port was last read empty."""
        skipped = sorted(s.index for s in self.handed.values() if s.index < self.latest_acked)
        if skipped:
            raise RisError(f"steps {skipped} not acknowledged though step {self.latest_acked} after them was: a "
                           f"frame or its reply lost on the line; what the surface shows is not known, check the "
                           f"RIS link")
        lost = sorted(s.index for s in self.written.values()
                      if read_ns - s.write_ns > (ACK_WAIT_S + self.ris.timeout_for(self.prepared[s.index].frame)) * 1e9)
        if lost:
            raise RisError(f"steps {lost} written and not acknowledged {ACK_WAIT_S:g} s after their replies were "
                           f"due: a frame or its reply lost on the line; what the surface shows is not known, "
                           f"check the RIS link")

    def _hand_over(self, window: list, now: int, wire_ns: dict) -> None:
        for step in window:
            if step.write_ns is not None:
                continue
            sent = self.sent_ns.get(step.index)
            if sent is not None and (abs(step.planned_ns - sent) <= RESCHEDULE_US * 1e3
                                     or sent - now < 2 * MIN_LEAD_S * 1e9):
                continue  # handed over and still right, or too close to touch
            if sent is not None:
                step.reschedules += 1
            lead = wire_ns[step.index] + self.processing_ns
            self._send({"k": step.index, "deadline_ns": step.planned_ns, "lead_ns": lead,
                        "frame": self.prepared[step.index].frame.hex()})
            self.sent_ns[step.index] = step.scheduled_ns = step.planned_ns
            self.write_at_ns[step.index] = step.planned_ns - lead
            self.handed[step.seq] = step

    def _collect(self, ended: bool = False) -> None:
        """What the step processes wrote, and the controller's ACKs of it (`ended`: they were
        ended, so the end of their pipe is expected). The ACK is the switch: one may be read
        before its write's report (a step process not run between the two), or without one (a
        step process ended between them). All taken and recorded together: a signal is raised
        after (interrupts.held)."""
        with interrupts.held():
            while select.select([self._replies], [], [], 0)[0]:
                chunk = self._replies.read(65536)
                if not chunk:
                    if ended:
                        break
                    raise RisError("the step processes ended before the steps were written")
                self._buffer += chunk
                *lines, self._buffer = self._buffer.split(b"\n")
                for raw in lines:
                    self._reported(json.loads(raw))
            replies = self.ris.poll_replies(self.handed)
            try:
                for seq in list(replies):
                    self._acknowledged(self.handed.pop(seq), replies.pop(seq))
            finally:
                self.ris.unread(replies.values())  # a refusal mid-way: the rest is read again at the end

    def _acknowledged(self, step, reply) -> None:
        self.written.pop(step.seq, None)
        if not hasattr(reply, "t_us"):
            raise RisError(f"step {step.index}: the controller refused its frame ({reply})")
        if self.restart is not None:
            return  # latched on a restarted device, at an instant of a clock the fit does not know
        if reply.t_us < self.latest_ack_us:  # the clock keeper pauses: the ACKs tell
            self.ris.table = None
            self.restart = (f"step {step.index} acknowledged at {reply.t_us} us of its clock, an earlier step at "
                            f"{self.latest_ack_us} us")
            raise self.ris.restarted(self.restart)
        self.latest_ack_us = reply.t_us
        self.latest_acked = max(self.latest_acked, step.index)
        step.latched_us = reply.t_us
        step.latched_ns = self.ris.clock.host_ns(reply.t_us)
        self.ris.table = self.run.plan.steps[step.plan_index].table  # acknowledged: the surface shows it
        self.run.on_latched(step)

    def _reported(self, msg: dict) -> None:
        """A step process's report of a write (or of why it stopped)."""
        if "error" in msg:
            raise RisError(f"a step process stopped: {msg['error']}")
        step = self.steps[msg["k"]]
        if step.write_ns is not None:  # the shared `next` rules it out: a bug, said loudly
            raise RisError(f"step {step.index} was written twice")
        step.write_ns, step.write_late_ns = msg["write_ns"], msg["late_ns"]
        step.handover_lead_ns = msg["write_ns"] - msg["late_ns"] - msg["received_ns"]
        step.woke_late_ns, step.cpu_lost_ns = msg["woke_late_ns"], msg["cpu_lost_ns"]
        step.stolen_ns = msg["stolen_ns"]
        step.write_cpu, step.took_over = msg["cpu"], msg["took_over"]
        step.late = step.late or msg["late_ns"] > LATE_WRITE_NS
        if step.latched_us is None:
            self.written[step.seq] = step

    def _maybe_written(self) -> bool:
        """Whether a step was due before the step processes ended and neither reported nor
        acknowledged: it may have been written (its ACK is waited for, up to LAST_ACKS_S)."""
        return self.ended_ns is not None and any(self.write_at_ns[s.index] <= self.ended_ns and s.write_ns is None
                                                 for s in self.handed.values())
