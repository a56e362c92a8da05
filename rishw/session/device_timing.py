"""Device timing: the switch instants go to the controller's queue of timed latches ahead of
time, in its own clock, so host jitter never reaches the switch (Klipper's way: book the event
in device ticks, learn what happened from the device's report).

Each step's instant is predicted from the turntable's position stream (sync = "angle": the
crossing of theta_k; sync = "time": t0 + t_k, t0 the crossing of the start angle) and booked
when it comes within HORIZON_S. A booked step whose prediction then moves by more than
RESCHEDULE_US is booked again: CANCEL_SCHEDULE clears the queue, so every pending step is
booked again, at a moment when none is due sooner than REBOOK_LEAD_S (the soonest booking and a
cancel's round trip). Between two steps 62.5 ms apart that is two thirds of each interval; a
plan whose steps are closer than REBOOK_LEAD_S never rebooks, and is kept right by booking no
further ahead than HORIZON_S. A step predicted in the past is still booked, as soon as
possible, and counted late; when several are (the bookings fell behind), they go in one
booking, so the run rejoins the plan. LATCHED reports say when each latch ran; a booking whose
instant has passed has left the device's queue before its report is read, and one whose report
never came (lost on the line: it is not repeated) is learnt from STATUS and TABLE_CRC.
"""

from __future__ import annotations

import time

import structlog

import firmware_protocol as fp
from rishw import interrupts
from rishw.drivers.ris import RisError
from rishw.session.angle_fit import AngleFit

log = structlog.get_logger("rishw.session")

HORIZON_S = 0.3  # book a step this long before its instant: fresh predictions, a short queue
MIN_LEAD_S = 0.03  # the soonest a booking can be for (the frame's way there, a retransmission)
RESCHEDULE_US = 300.0  # a prediction that moved more than this rebooks what is pending
REBOOK_LEAD_S = MIN_LEAD_S + 0.01  # and a CANCEL_SCHEDULE's round trip (3.8 ms median at 115200 baud)
SLOT_FREED_NS = 2_000_000  # a booking this far past its instant has left the device's queue, reported or not
UNREPORTED_S = 0.1  # a booking this far past its instant with no LATCHED report: STATUS is asked (a report lost)
LOOP_S = 0.002
WINDOW = 8  # bookings sent before their replies are read: a round trip for eight (PROTOCOL.md: up to 16)
BOOKING_GAP_NS = 2_000  # between two bookings' instants at least: never one device microsecond for two
T0_SAMPLES = 50  # sync = "time": t0 fixed from a line through this many positions (0.5 s at 100 Hz) ...
T0_LAST_S = 3 * MIN_LEAD_S  # ... or this long before the first step at the latest (then booked at once)


def soonest_booking_ns() -> int:
    """The earliest instant a booking made now can be for."""
    return time.monotonic_ns() + int(MIN_LEAD_S * 1e9)


class TimedSteps:
    """What both timings share: predictions, and the window of steps still to handle (from the
    first not yet latched to the first beyond the horizon; never the whole plan per loop)."""

    def __init__(self, run, fit: AngleFit) -> None:
        self.run, self.fit = run, fit
        self.ris = run.inst.ris
        self.lock = run.inst.keeper.port_lock
        self.steps = run.steps
        self.first = 0  # steps before it have latched
        self.t0_ns: int | None = None  # sync = "time": the predicted crossing of the start angle, once fixed

    def predict(self, line, step) -> int:
        if self.run.spec.sync == "angle":
            return line.time_at(step.angle_deg)
        return self.origin_ns(line) + int(step.plan_t_s * 1e9)

    def origin_ns(self, line) -> int:
        """t0 for sync = "time": the predicted crossing of the start angle, fixed before anything
        is booked or handed over (`window` holds the steps until then), so every deadline is
        t0 + t_k from one origin and a time-synchronised run does not follow the angle. Fixed
        once the first step is within HORIZON_S and the line holds T0_SAMPLES positions, or at
        the latest T0_LAST_S before that step: a line of the default run-up is some 15
        positions old at the horizon. (Refined until the table had crossed, it left the first
        steps booked from origins up to 0.1 ms apart on a loaded host.)"""
        if self.t0_ns is not None:
            return self.t0_ns
        t0 = line.time_at(self.run.spec.from_deg)
        due_ns = t0 + int(self.steps[0].plan_t_s * 1e9) - time.monotonic_ns()
        if due_ns <= HORIZON_S * 1e9 and (line.samples >= T0_SAMPLES or due_ns <= T0_LAST_S * 1e9):
            self.t0_ns = t0
            log.info("time origin fixed", from_deg=self.run.spec.from_deg, fit_samples=line.samples,
                     first_step_in_ms=round(due_ns / 1e6, 1))
        return t0

    def done(self) -> bool:
        while self.first < len(self.steps) and self.steps[self.first].latched_us is not None:
            self.first += 1
        return self.first == len(self.steps)

    def check_deadline(self, deadline_s: float, what: str) -> None:
        if time.monotonic() > deadline_s:
            missing = [s.index for s in self.steps[self.first:] if s.latched_us is None]
            raise RisError(f"steps {missing[:10]}{' ...' if len(missing) > 10 else ''} {what}; check the RIS link")

    def window(self, line, now: int) -> list:
        """The steps not latched up to the horizon, each with its newest prediction (none while
        a time-synchronised run's origin is not fixed)."""
        out = []
        for step in self.steps[self.first:]:
            if step.latched_us is None:
                step.planned_ns = self.predict(line, step)
                if step.planned_ns - now > HORIZON_S * 1e9:
                    break
                out.append(step)
        return out if self.run.spec.sync == "angle" or self.t0_ns is not None else []


class DeviceTimedSteps(TimedSteps):
    def __init__(self, run, fit: AngleFit) -> None:
        super().__init__(run, fit)
        self.by_seq: dict[int, list] = {}  # a booking's seq -> its steps
        self.last_booked_ns = 0
        self.refused = 0  # QUEUE_FULL refusals in a row
        self.next_status_ns = 0  # the next STATUS for reports not come, not before then
        self.latest_reported_us = -1  # the device instant of the latest latch reported
        self.unconfirmed: set[int] = set()  # bookings sent whose ACK was never read (a window cut short)

    def execute(self, deadline_s: float) -> None:
        """Until every step has latched; an error if one has not by deadline_s (monotonic)."""
        queue_room = max(1, self.ris.info.queue_depth - 1)
        while not self.done():
            self.check_deadline(deadline_s, "never latched (no LATCHED report)")
            self.run.check()  # the link, a fresh sample, no fault, the meter measuring, the table turning
            line = self.fit.line()
            if line is not None:
                now = time.monotonic_ns()
                self._book(self.window(line, now), now, queue_room)
            self._collect()
            self.settle_unreported()
            time.sleep(LOOP_S)

    def _pending(self) -> list:
        """The steps booked and not latched: bookings go in order, so they follow the first step
        not latched."""
        out = []
        for step in self.steps[self.first:]:
            if step.seq is None:
                break
            if step.latched_us is None:
                out.append(step)
        return out

    def _book(self, window: list, now: int, queue_room: int) -> None:
        pending = self._pending()
        # a late step's booked instant is not its prediction by design: not a move
        moved = [s for s in pending if not s.late and abs(s.planned_ns - s.scheduled_ns) > RESCHEDULE_US * 1e3]
        soonest = min((min(s.scheduled_ns, s.planned_ns) for s in pending), default=None)
        if moved and soonest - now > REBOOK_LEAD_S * 1e9:
            self._cancel()
            log.info("steps rebooked: the predicted instants moved", steps=[s.index for s in pending],
                     by_us=round(max(abs(s.planned_ns - s.scheduled_ns) for s in moved) / 1e3, 1))
            pending = []
        # the device's queue holds what is still to latch: a booking of several steps takes one
        # place, and one whose instant has passed none, though its LATCHED report is not read yet
        # (a loop busy booking reads none: up to 35 steps latched and unread in the 5 ms benchmark)
        slots = len({s.seq for s in pending if s.scheduled_ns > now - SLOT_FREED_NS})
        todo = [s for s in window if s.seq is None and s.latched_us is None]
        while todo and slots < queue_room:  # in order: a later step never goes before an earlier one
            bookings, wire_ns = [], 0
            while todo and len(bookings) < min(WINDOW, queue_room - slots):
                batch, rows = self._overdue(todo, slots + len(bookings), wire_ns)
                todo = todo[len(batch):]
                wire = int(self.ris.schedule_wire_s(rows) * 1e9)
                bookings.append((batch, rows, wire))
                wire_ns += wire
            if not self._book_window(bookings):
                break
            slots += len(bookings)

    def _cancel(self) -> None:
        """CANCEL_SCHEDULE: every step booked and not latched is to be booked again (also one
        booked after a step not booked: a refusal)."""
        with self.lock:
            self.ris.cancel_schedule()
            self.collect_locked()  # a latch reported just before the cancel stays latched
        for s in self.steps[self.first:]:
            if s.seq is not None and s.latched_us is None:
                s.seq, s.reschedules = None, s.reschedules + 1
        self.last_booked_ns = 0

    def _overdue(self, todo: list, queued: int, after_wire_ns: int) -> tuple[list, dict]:
        """The next booking: one step, or, when the bookings fell behind (a stall), every step that
        can no longer be booked for its instant, together, so the run rejoins the plan at once
        instead of trailing it by the stall to the end (one SCHEDULE, one latch: the surface then
        shows what their latches one after another would have left). Also the rows they change.
        after_wire_ns: the wire time of the frames before it in its window (its soonest is later)."""
        soonest = soonest_booking_ns() + after_wire_ns
        batch, rows = [todo[0]], dict(todo[0].rows)
        for step in todo[1:]:
            if step.planned_ns >= soonest or len(self.ris.chunks(sorted({**rows, **step.rows}))) > 1:
                break
            batch.append(step)
            rows.update(step.rows)
        if len(batch) > 1:
            log.warning("steps overdue: booked together, at the soonest instant",
                        steps=[batch[0].index, batch[-1].index],
                        late_ms=round((soonest - batch[0].planned_ns) / 1e6, 1), queued=queued)
        return batch, rows

    def _book_window(self, bookings: list, not_before_ns: int = 0) -> bool:
        """Bookings (steps, rows, wire ns) sent in one window, each for its instant or the soonest possible,
        and later than the one before it (the device orders equal instants by arrival, and in a
        window a frame lost on the way arrives after the ones behind it); whether all were taken.
        A device whose queue is still full takes them at the next turn; ones booked too late for
        it (TIME_PAST: a retransmission, a stall) are booked again further ahead and counted late,
        never dropped. A refusal followed by a booking taken would latch out of order: then every
        pending step is booked again."""
        with self.lock:  # the instants are taken with the port held: waiting for it makes no step late
            floor, last, at_ns = max(soonest_booking_ns(), not_before_ns), self.last_booked_ns, []
            for batch, _, wire_ns in bookings:
                last = max(batch[0].planned_ns, floor, last + BOOKING_GAP_NS if last else 0)
                at_ns.append(last)
                floor += wire_ns  # the frames after it wait for it on the wire
            requests = [(round(self.ris.clock.device_us(t)), rows) for t, (_, rows, _) in zip(at_ns, bookings)]
            try:
                replies = self.ris.schedule_window(requests)
                with interrupts.held():  # what the device took is recorded before a signal raises
                    for (batch, _, _), t, (t_us, _), reply in zip(bookings, at_ns, requests, replies):
                        if isinstance(reply, fp.Ack):
                            self._booked(batch, reply.seq, t, t_us)
            except (KeyboardInterrupt, RisError):  # cut short: what may latch before the cancel is recorded
                for (batch, _, _), t, (t_us, _), seq in zip(bookings, at_ns, requests, self.ris.window):
                    if seq is not None:
                        self._booked(batch, seq, t, t_us)
                        self.unconfirmed.add(seq)  # sent, its reply not read: STATUS cannot say it ran
                raise
        taken = [isinstance(r, fp.Ack) for r in replies]
        if all(taken):
            self.refused = 0
            return True
        first = taken.index(False)
        reply, batch = replies[first], bookings[first][0]
        if any(taken[first:]):
            log.warning("a booking refused before others taken: every pending step booked again",
                        step=batch[0].index, refused=reply.meaning)
            self._cancel()
            return False
        if reply.code == fp.NakCode.QUEUE_FULL:
            if not self.refused:
                log.warning("the device's queue of timed latches is full: booking again at the next turn; "
                            "is the clock fit off by more than 2 ms?")
            self.refused += 1
            return False
        if reply.code != fp.NakCode.TIME_PAST or not_before_ns:
            raise self.ris.refused("SCHEDULE", reply)
        log.warning("steps booked too late for the device; booked again",
                    steps=[b[0].index for b, _, _ in bookings[first:]])
        return self._book_window(bookings[first:], time.monotonic_ns() + int(3 * MIN_LEAD_S * 1e9))

    def _booked(self, batch: list, seq: int, at_ns: int, t_us: int) -> None:
        """A booking taken: at_ns, and t_us as sent (the clock fit may have moved since)."""
        self.last_booked_ns = at_ns  # the next booking is not for an earlier instant
        for step in batch:
            step.late = step.late or at_ns > step.planned_ns
            step.seq, step.scheduled_ns, step.scheduled_us = seq, at_ns, t_us
            step.booked_with = batch[-1].index if len(batch) > 1 else None
        self.by_seq[seq] = batch

    def _collect(self) -> None:
        with self.lock:
            self.collect_locked()

    def collect_locked(self) -> None:
        """The LATCHED reports read so far, each to its steps (the port lock held: also after the
        run's final cancel, whose ACK comes after every latch before it), all taken and recorded
        together: a signal is raised after (interrupts.held; a Ctrl-C between the two lost one)."""
        with interrupts.held():
            events = self.ris.read_events()
            while events:
                self._latched(events.popleft())

    def settle_unreported(self, ending: bool = False) -> None:
        """LATCHED is sent once (PROTOCOL.md 5): a report lost on the way (a CRC error) left its
        step waiting, and the run failed at its end though the surface had switched. A booking
        UNREPORTED_S past its instant with no report (`ending`: any, after the final cancel) is
        asked of STATUS: at or before its last_latch_us, it ran (the queue runs in time order).
        Its latch instant is its booking's (a timer compare strobes it), and TABLE_CRC, read after
        the STATUS, checks its table where it was the latest latch and none came between. The
        driver's table takes its rows (mid-run; after the cancel it has forgotten the bookings),
        or is forgotten where it differs from the CRC. A booking whose ACK was never read may
        have been dropped or refused: it is not inferred."""
        now = time.monotonic_ns()
        if now < self.next_status_ns and not ending:
            return
        lost = [s for s in self._pending() if ending or s.scheduled_ns < now - UNREPORTED_S * 1e9]
        if not lost:
            return
        self.next_status_ns = now + int(UNREPORTED_S * 1e9)
        with self.lock:
            last_us = self.ris.status().last_latch_us
            crc = self.ris.table_crc()
            self.collect_locked()  # the reports that came before the replies: what latched up to the CRC
        if last_us == fp.NO_TIME:
            return
        ran = {s.seq: s.scheduled_us for s in lost
               if s.latched_us is None and s.scheduled_us <= last_us and s.seq not in self.unconfirmed}
        ran = sorted(ran.items(), key=lambda item: item[1])
        for seq, t_us in ran:
            latest = t_us == last_us and self.latest_reported_us < last_us  # and nothing latched since
            event = fp.Latched(seq=seq, t_us=t_us, crc=crc, queue_len=0)
            log.warning("a LATCHED report never came: the step latched, by STATUS",
                        steps=[s.index for s in self.by_seq[seq]], crc_checked=latest)
            self.ris.on_latched(event)
            self._latched(event, reported=False, crc_known=latest)
        if ran and self.ris.table is not None and self.ris.crc_of(self.ris.table) != crc:
            self.ris.table = None  # applied out of order: read it to know

    def _latched(self, event, reported: bool = True, crc_known: bool = True) -> None:
        batch = self.by_seq.get(event.seq, [])
        for step in batch:
            if step.latched_us is None and step.seq == event.seq:
                step.latched_us = event.t_us
                step.latched_ns = self.ris.clock.host_ns(event.t_us)
                step.reported = reported
                if reported:
                    self.latest_reported_us = max(self.latest_reported_us, event.t_us)
                # the table after the booking's last step; unknown for a step latched by STATUS
                # whose latch a later one's overwrote
                step.crc_ok = event.crc == batch[-1].crc if crc_known else None
                if step.crc_ok is False:
                    log.error("step latched, but the surface does not hold the plan's table after it",
                              step=step.index, crc=f"0x{event.crc:04x}", wanted=f"0x{batch[-1].crc:04x}")
                self.run.on_latched(step)
