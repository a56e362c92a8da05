"""A run's steps: what each must change on the surface, when it was planned, what happened."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import asdict, dataclass, field

import numpy as np

from rishw.session.analysis import angles_at_switches

SWITCH_WINDOW_S = 0.1  # the angle at a switch: a robust line through the positions this close to it
KEEP_S = 1.0  # positions kept before a latch: its report may come late (a stall), its window must not


@dataclass
class StepRecord:
    index: int
    plan_index: int  # the plan's step (plan.tables()[plan_index + 1] is the table after it)
    angle_deg: float  # theta_k: the turntable angle at which step k should switch (sync = "angle")
    plan_t_s: float  # its time in the plan, from the start angle (sync = "time")
    rows: dict = field(repr=False)  # row -> states: what the step changes
    crc: int = 0  # TABLE_CRC of the whole table after the step
    flips: int = 0
    planned_ns: int | None = None  # the switch instant (CLOCK_MONOTONIC), as last predicted
    scheduled_ns: int | None = None  # the instant sent to the device (device timing)
    scheduled_us: int | None = None  # the same, in the device's clock
    seq: int | None = None
    write_ns: int | None = None  # host timing: when the frame was written
    write_late_ns: int | None = None  # and how late against its write deadline (the instant less the lead)
    handover_lead_ns: int | None = None  # how long before its write deadline the step process had it
    woke_late_ns: int | None = None  # how much later the step process woke than it asked to (the host's doing)
    cpu_lost_ns: int | None = None  # the time the step process was not running, from its wake-up to the write
    stolen_ns: int | None = None  # the hypervisor's steal on its CPU from its last sleep to the write (10 ms ticks)
    write_cpu: int | None = None  # the CPU of the step process that wrote it
    took_over: bool | None = None  # written by the other step process: its claimer was not run in time
    latched_us: int | None = None  # LATCHED: the device's own latch instant
    latched_ns: int | None = None  # that, in host time through the clock fit
    reported: bool | None = None  # device timing: False where LATCHED was lost (latched_us: the booking's, by STATUS)
    angle_at_switch_deg: float | None = None  # from the position stream, at latched_ns
    late: bool = False  # scheduled or written after its planned instant
    booked_with: int | None = None  # device timing: overdue, booked together with the steps up to this one
    reschedules: int = 0
    crc_ok: bool | None = None

    def to_json(self) -> dict:
        data = {k: v for k, v in asdict(self).items() if k != "rows"}
        data["rows"] = sorted(int(m) for m in self.rows)
        if self.latched_ns is not None and self.scheduled_ns is not None:
            # the latch (LATCHED or the ACK, in host time) against the instant booked or handed over
            data["latch_error_us"] = (self.latched_ns - self.scheduled_ns) / 1e3
        if self.angle_at_switch_deg is not None:
            data["angle_error_deg"] = self.angle_at_switch_deg - self.angle_deg
        if self.write_late_ns is not None:
            data["lateness_us"] = self.write_late_ns / 1e3
            data["handover_lead_us"] = self.handover_lead_ns / 1e3
            data["woke_late_us"] = self.woke_late_ns / 1e3
            data["cpu_lost_us"] = self.cpu_lost_ns / 1e3
            data["stolen_us"] = self.stolen_ns / 1e3
        return data


def step_records(plan, crc_of) -> list[StepRecord]:
    """One record per step that changes something (a step that changes nothing is no switch)."""
    records, table = [], plan.start_table
    for i, step in enumerate(plan.steps):
        changed = np.flatnonzero((step.table != table).any(axis=1))
        if len(changed):
            records.append(StepRecord(len(records), i, float(step.angle_deg), float(step.t_s),
                                      {int(m): step.table[m].copy() for m in changed}, crc_of(step.table),
                                      int(len(step.flips))))
        table = step.table
    return records


class SwitchLog:
    """Writes each latched step to the run's steps stream once the position stream covers the
    window its angle at the switch is fitted in, so each record goes to disk once and complete
    (the angle at the switch and its error), a fraction of a second after its latch; at the end
    the rest, latched or not, with the positions there are."""

    def __init__(self, append) -> None:
        self.append = append  # (stream, record)
        self.lock = threading.Lock()
        self.recent: deque = deque()  # position records from KEEP_S before the oldest waiting latch (or now)
        self.waiting: deque = deque()  # latched, not yet written (the session's thread only)
        self.written: set[int] = set()

    def on_position(self, record: dict) -> None:  # the driver's thread
        with self.lock:
            self.recent.append(record)
            keep_from = self.waiting[0].latched_ns if self.waiting else record["t_ns"]
            while self.recent and self.recent[0]["t_ns"] < keep_from - KEEP_S * 1e9:
                self.recent.popleft()

    def on_latched(self, step: StepRecord) -> None:
        with self.lock:
            self.waiting.append(step)

    def write_ready(self) -> None:
        """The waiting steps whose window the stream now covers, to disk."""
        window_ns = SWITCH_WINDOW_S * 1e9
        with self.lock:
            if not self.waiting or not self.recent or self.waiting[0].latched_ns + window_ns >= self.recent[-1]["t_ns"]:
                return
            position = list(self.recent)
        while self.waiting and self.waiting[0].latched_ns + window_ns < position[-1]["t_ns"]:
            with self.lock:
                step = self.waiting.popleft()
            self._write(step, position)

    def write_rest(self, steps: list[StepRecord], position: list[dict]) -> None:
        for step in steps:
            if step.index not in self.written:
                self._write(step, position)
        self.waiting.clear()

    def _write(self, step: StepRecord, position: list[dict]) -> None:
        if step.latched_ns is not None:
            step.angle_at_switch_deg = angles_at_switches([step.latched_ns], position, SWITCH_WINDOW_S)[0]
        self.written.add(step.index)  # first: a signal between the two must not write it twice
        self.append("steps", step.to_json())
