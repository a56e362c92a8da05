"""The emulated chamber's physical world: one truth shared by every emulated instrument.

The RIS controller changes the surface, the turntable turns it, the power meter (later) measures what eq. 2 and the link budget give for the true surface, transients
included, at the instant of each measurement. Times are host CLOCK_MONOTONIC nanoseconds.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from rishw.emulators.motion import Axis, MotionLimits
from rishw.model import Link, Surface, direction
from rishw.model.transients import SurfaceState, TransientModel


LONG_ANGLES = 60_000  # 10 minutes of turntable angles at 100 per second, for the backdoor
REACH_NS = 20_000_000_000  # how far back a measurement may ask: the angle history's span too
MAX_SWITCHES = 50_000  # kept besides, whatever their age: the memory bound at any latch rate
LATCH_LOG = 50_000  # the backdoor's log of the latest changes of the true surface
SWITCH_WAIT_S = 0.05  # the longest a measurement waits for a switch due before its instants
SWITCH_AFTER_SEEN_NS = 1000  # a switch moved past what was seen goes this much later: the surface's
                             # times are float seconds, which cannot tell 1 ns apart after 52 days


class World:
    def __init__(self, surface: Surface | None = None, link: Link | None = None,
                 transient: TransientModel | None = None, limits: MotionLimits | None = None) -> None:
        self.surface = surface or Surface()
        self.link = link or Link()
        self.transient = transient or TransientModel()
        self.lock = threading.RLock()
        self._state = SurfaceState(self.surface.feed, self.surface.geometry.bits,
                                   np.zeros(self.surface.geometry.shape, dtype=np.uint8), self.transient)
        self.latches: deque = deque(maxlen=LATCH_LOG)  # the latest changes of the true surface
        self.latch_count = 0  # every change ever: the backdoor's index into `latches`
        self.axis = Axis(limits)  # the turntable the surface stands on
        self.terminal_offset_deg = 0.0  # terminal azimuth seen from the surface at turntable angle 0
        self.terminal_el_deg = 0.0
        self._angles: deque = deque(maxlen=20_000)  # (host_ns, axis position): 20 s at 1 kHz
        self._long_angles: deque = deque(maxlen=LONG_ANGLES)  # every 10th of them: the backdoor's 10 min
        self._steps = 0
        self.observed_ns = 0  # the latest instant a measurement has taken the surface at
        # the RIS controller's next timed latch (host ns), announced by its front-end: a measurement
        # of the instants after it waits for it to run (a real timer never misses its instant;
        # this emulator's thread can be late, and must not have its latch pushed by a reading)
        self._switch_due_ns: int | None = None
        self._switches = threading.Condition()
        # and whether bytes from the host wait unread (a frame that may latch, its arrival past)
        self.input_waiting: Callable[[], bool] = lambda: False

    def step_axis(self, host_ns: int | None = None) -> None:
        """Advance the turntable and remember where it was, for measurements of the recent past."""
        host_ns = time.monotonic_ns() if host_ns is None else host_ns
        self.axis.step(host_ns)
        with self.axis.lock:
            self._angles.append((host_ns, self.axis.position))
            self._steps += 1
            if self._steps % 10 == 0:
                self._long_angles.append((host_ns, self.axis.position))

    def announce_switch(self, host_ns: int | None) -> None:
        with self._switches:
            self._switch_due_ns = host_ns
            self._switches.notify_all()

    def taking_input(self) -> threading.Condition:
        """Held by a front-end while it takes bytes from the host and announces what they ask, so a
        measurement waiting meanwhile sees them either waiting or announced, never neither."""
        return self._switches

    def _wait_for_switches(self, until_ns: int) -> None:
        with self._switches:
            self._switches.wait_for(lambda: (self._switch_due_ns is None or self._switch_due_ns > until_ns)
                                    and not self.input_waiting(), SWITCH_WAIT_S)

    def levels_db(self, times_ns) -> np.ndarray:
        """Level toward the terminal at each instant (transients included), relative to the
        broadside peak: steady instants in one vectorised field per table, the rest with the
        weights of each instant."""
        times_ns = np.asarray(times_ns, dtype=np.int64)
        if len(times_ns):
            self._wait_for_switches(int(times_ns.max()))
        with self.axis.lock:
            history = self._history(int(times_ns.min())) if len(self._angles) >= 2 and len(times_ns) else None
            now_position = self.axis.position
        if history is None:
            az = np.full(times_ns.shape, now_position)
        else:
            az = np.interp(times_ns.astype(float), history[:, 0], history[:, 1])
        u = direction(az + self.terminal_offset_deg, self.terminal_el_deg).reshape(-1, 3)
        power = np.empty(len(times_ns))
        with self.lock:
            if len(times_ns):
                self.observed_ns = max(self.observed_ns, int(times_ns.max()))
            groups, unsettled = self._state.steady_groups(times_ns / 1e9)
            for table, mask in groups:
                power[mask] = np.abs(self.surface.field(table, u[mask])) ** 2
            for block in np.array_split(unsettled, -(-len(unsettled) // 2048)) if len(unsettled) else []:
                weights = self._state.weights_many(times_ns[block] / 1e9)
                power[block] = np.abs(self.surface.field_pairs(weights, u[block])) ** 2
        return 10 * np.log10(np.maximum(power, 1e-300) / self.surface.reference_power)

    def _history(self, since_ns: int) -> np.ndarray:
        """The angle history from its last point at or before since_ns on (all of it if none is):
        a reading asks about the last milliseconds, so converting the whole 20 s of it each time
        would make the cost of a reading grow with the emulator's uptime. Hold axis.lock."""
        rows = []
        for row in reversed(self._angles):
            rows.append(row)
            if row[0] <= since_ns:
                break
        return np.array(rows[::-1], dtype=float)

    def unsettled_instants(self, start_ns: int, end_ns: int, step_ns: int) -> np.ndarray:
        """A grid step_ns fine over where the surface is unsettled from start_ns to end_ns, one
        point beyond each end of each stretch, and each switch and 1 ns before it, settled or not
        (the level steps at its instant: without transients, a switch is nothing but that step):
        where a measurement must look closely."""
        self._wait_for_switches(end_ns)
        with self.lock:
            horizon_ns = round(self._state.horizon_s * 1e9)
            switches = np.round(self._state.switches_near(start_ns / 1e9, end_ns / 1e9)[1] * 1e9).astype(np.int64)
            grid = np.unique(np.concatenate([np.arange(a, b, step_ns) for a, b in
                                             _merged(switches, horizon_ns, start_ns, end_ns)] + [switches - 1]))
            unsettled = ~self._state.settled_many(grid / 1e9)
        near = unsettled | np.roll(unsettled, 1) | np.roll(unsettled, -1)
        edges = np.concatenate([switches - 1, switches])
        return np.union1d(grid[near], edges[(edges >= start_ns) & (edges <= end_ns)])

    def angles_at(self, times_ns) -> list[float | None]:
        """The true angle at each instant within the kept history (None outside it): the last
        20 s at the axis's own steps, the 10 minutes before at every tenth of them."""
        with self.axis.lock:
            recent = np.array(self._angles, dtype=float)
            older = np.array(self._long_angles, dtype=float)
        t = np.asarray(times_ns, dtype=float)
        out = np.full(len(t), np.nan)
        for history in (older, recent):  # the finer one wins where both hold the instant
            if len(history) >= 2:
                inside = (t >= history[0, 0]) & (t <= history[-1, 0])
                out[inside] = np.interp(t[inside], history[:, 0], history[:, 1])
        return [float(v) if np.isfinite(v) else None for v in out]

    @property
    def terminal_az_deg(self) -> float:
        """The turntable turns the surface under a fixed terminal: a positive turn moves the
        terminal toward positive azimuth in the surface's frame (the paper's 0 -> 10 deg)."""
        with self.axis.lock:
            return self.terminal_offset_deg + self.axis.position

    def earliest_switch_ns(self, host_ns: int) -> int:
        """host_ns, or later if a measurement or an earlier switch has already taken the surface
        past it: what has been observed is never rewritten (hold the lock from this to apply)."""
        with self.lock:
            if host_ns <= self.observed_ns:
                host_ns = self.observed_ns + SWITCH_AFTER_SEEN_NS
            return max(host_ns, self.latches[-1]["host_ns"] if self.latches else 0)

    def apply(self, table: np.ndarray, host_ns: int, source: str = "", **info) -> None:
        """The surface takes `table` at host_ns (see earliest_switch_ns)."""
        with self.lock:
            flips = self._state.switch(host_ns / 1e9, table)
            self.latches.append({"host_ns": host_ns, "flips": flips, "source": source, **info})
            self.latch_count += 1
            if self.latch_count % 1024 == 0:  # bounded memory, pruned in batches
                self._state.forget_before((host_ns - REACH_NS) / 1e9)
                if len(self._state) > MAX_SWITCHES:
                    self._state.forget_before(self._state.time_of(-MAX_SWITCHES) + self._state.horizon_s)

    def latches_since(self, since: int) -> tuple[list[dict], int]:
        """The backdoor's view: the changes from number `since` on that the log still holds, and
        the total so far."""
        with self.lock:
            first = self.latch_count - len(self.latches)
            return list(self.latches)[max(0, since - first):], self.latch_count

    def table(self) -> np.ndarray:
        with self.lock:
            return self._state.table_at(float("inf")).copy()

    def level_db(self, host_ns: int | None = None) -> float:
        """Level toward the terminal at host_ns (now by default), transients included."""
        return float(self.levels_db([time.monotonic_ns() if host_ns is None else host_ns])[0])


def _merged(starts_ns: np.ndarray, length_ns: int, lo_ns: int, hi_ns: int) -> list[tuple[int, int]]:
    """The union of [start, start + length) over the starts, within [lo, hi)."""
    out: list[list[int]] = []
    for a in starts_ns:
        a, b = max(int(a), lo_ns), min(int(a) + length_ns, hi_ns)
        if a >= b:
            continue
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]
