"""Host timing, for controllers without a timed latch queue: the step process
(rishw.realtime.step_process) writes each step's prepared WRITE_ROWS-and-latch frame at its
deadline; this side predicts the deadlines, hands them over ahead, and reads and checks every
acknowledgement (its t_us is the latch instant, in the device clock).

While the steps run, the step process is the port's only writer: the session holds the port
lock (the clock keeper pauses; its fit carries the ~2 s of a run) and only reads.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time

import structlog

from rishw.drivers.ris import RisError
from rishw.session.device_timing import LOOP_S, MIN_LEAD_S, RESCHEDULE_US, TimedSteps

log = structlog.get_logger("rishw.session")

READY_TIMEOUT_S = 10.0
LATE_WRITE_NS = 50_000  # a write this long after its deadline is a late step (the target: 99 % within it)


class HostTimedSteps(TimedSteps):
    def __init__(self, run, fit, processing_delay_s: float = 0.0) -> None:
        super().__init__(run, fit)
        self.processing_ns = int(processing_delay_s * 1e9)
        self.prepared = {}
        self.sent_ns: dict[int, int] = {}  # k -> the deadline last handed over
        self.written: dict[int, object] = {}  # seq -> step, written and not yet acknowledged
        self._proc: subprocess.Popen | None = None

    def start(self) -> None:
        """Every frame encoded and the step process started, before the rotation: on a busy host
        each takes hundreds of ms (encoding 2000 steps: 0.40 s measured beside two CPU hogs; in
        the run, the first 67 steps were late), and at 10 deg/s the pre-roll is half a second."""
        with self.lock:
            prepared = self.ris.prepare(self.run.plan).steps
        if len(prepared) != len(self.steps):
            raise RisError("the prepared frames do not match the plan's steps")
        for step, frame in zip(self.steps, prepared):
            step.seq = frame.seq
            self.prepared[step.index] = frame
        self._proc, self._commands, self._replies = self._start()

    def execute(self, deadline_s: float) -> None:
        with self.lock:
            try:
                self._steps(self._commands, self._replies, deadline_s)
                self._commands.write(json.dumps({"end": True}) + "\n")
                self._commands.flush()
                self._proc.wait(timeout=2.0)
            finally:
                self.close()

    def close(self) -> None:
        """The step process ended, on every path (the run's end calls it too)."""
        proc = self._proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        self._commands.close()
        self._replies.close()
        self._proc = None

    def _start(self):
        cmd_r, cmd_w = os.pipe()
        rep_r, rep_w = os.pipe()
        fd = self.ris.port_fd()
        env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
        proc = subprocess.Popen([sys.executable, "-m", "rishw.realtime.step_process", str(fd), str(cmd_r),
                                 str(rep_w)], pass_fds=(fd, cmd_r, rep_w), env=env)
        os.close(cmd_r)
        os.close(rep_w)
        commands, replies = os.fdopen(cmd_w, "w"), os.fdopen(rep_r, "rb", buffering=0)
        ready = self._line(replies, READY_TIMEOUT_S)
        if ready is None or not ready.get("ready"):
            proc.kill()
            raise RisError(f"the step process did not start within {READY_TIMEOUT_S:g} s")
        if ready["missing"]:
            log.warning("step process without " + ", ".join(ready["missing"]) + "; a busy host may delay steps "
                        "(needs CAP_SYS_NICE / CAP_IPC_LOCK)")
        self._buffer = b""
        return proc, commands, replies

    def _line(self, replies, timeout_s: float):
        if not select.select([replies], [], [], timeout_s)[0]:
            return None
        return json.loads(replies.readline() or b"null")

    def _steps(self, commands, replies, deadline_s: float) -> None:
        wire_ns = {k: int(len(f.frame) * 10e9 / self.ris.baudrate) for k, f in self.prepared.items()}
        while not self.done():
            self.check_deadline(deadline_s, "not acknowledged")
            self.run.check()
            line = self.fit.line()
            if line is not None:
                now = time.monotonic_ns()
                self._hand_over(self.window(line, now), now, commands, wire_ns)
            self._collect(replies)
            time.sleep(LOOP_S)

    def _hand_over(self, window: list, now: int, commands, wire_ns: dict) -> None:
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
            commands.write(json.dumps({"k": step.index, "deadline_ns": step.planned_ns, "lead_ns": lead,
                                       "frame": self.prepared[step.index].frame.hex()}) + "\n")
            commands.flush()
            self.sent_ns[step.index] = step.scheduled_ns = step.planned_ns

    def _collect(self, replies) -> None:
        while select.select([replies], [], [], 0)[0]:
            chunk = replies.read(65536)
            if not chunk:
                raise RisError("the step process ended before the steps were written")
            self._buffer += chunk
            *lines, self._buffer = self._buffer.split(b"\n")
            for raw in lines:
                msg = json.loads(raw)
                step = self.steps[msg["k"]]
                step.write_ns, step.write_late_ns = msg["write_ns"], msg["late_ns"]
                step.handover_lead_ns = msg["write_ns"] - msg["late_ns"] - msg["received_ns"]
                step.cpu_lost_ns, step.stolen_ns = msg["cpu_lost_ns"], msg["stolen_ns"]
                step.late = step.late or msg["late_ns"] > LATE_WRITE_NS
                self.written[step.seq] = step
        for seq, reply in self.ris.poll_replies(self.written).items():
            step = self.written.pop(seq)
            if not hasattr(reply, "t_us"):
                raise RisError(f"step {step.index}: the controller refused its frame ({reply})")
            step.latched_us = reply.t_us
            step.latched_ns = self.ris.clock.host_ns(reply.t_us)
            self.ris.table = self.run.plan.steps[step.plan_index].table  # acknowledged: the surface shows it
            self.run.on_latched(step)
