"""The emulated chamber's physical world: one truth shared by every emulated instrument.

The RIS controller changes the surface, the turntable turns it, the power meter (later) measures what eq. 2 and the link budget give for the true surface, transients
included, at the instant of each measurement. Times are host CLOCK_MONOTONIC nanoseconds.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

from rishw.emulators.motion import Axis, MotionLimits
from rishw.model import Link, Surface, direction
from rishw.model.transients import SurfaceState, TransientModel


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
        self.latches: list[dict] = []  # every change of the true surface, for the backdoor
        self.axis = Axis(limits)  # the turntable the surface stands on
        self.terminal_offset_deg = 0.0  # terminal azimuth seen from the surface at turntable angle 0
        self.terminal_el_deg = 0.0
        self._angles: deque = deque(maxlen=20_000)  # (host_ns, axis position): 20 s at 1 kHz
        self.observed_ns = 0  # the latest instant a measurement has taken the surface at
        # the RIS controller's next timed latch (host ns), announced by its front-end: a measurement
        # of the instants after it waits for it to run (a real timer never misses its instant;
        # this emulator's thread can be late, and must not have its latch pushed by a reading)
        self._switch_due_ns: int | None = None
        self._switches = threading.Condition()

    def step_axis(self, host_ns: int | None = None) -> None:
        """Advance the turntable and remember where it was, for measurements of the recent past."""
        host_ns = time.monotonic_ns() if host_ns is None else host_ns
        self.axis.step(host_ns)
        with self.axis.lock:
            self._angles.append((host_ns, self.axis.position))

    def announce_switch(self, host_ns: int | None) -> None:
        with self._switches:
            self._switch_due_ns = host_ns
            self._switches.notify_all()

    def _wait_for_switches(self, until_ns: int, timeout_s: float = 0.05) -> None:
        with self._switches:
            self._switches.wait_for(lambda: self._switch_due_ns is None or self._switch_due_ns > until_ns, timeout_s)

    def levels_db(self, times_ns) -> np.ndarray:
        """Level toward the terminal at each instant (transients included), relative to the
        broadside peak: steady instants in one vectorised field per table, the rest one by one."""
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
            for i in unsettled:
                power[i] = np.abs(self.surface.field_of_weights(self._state.weights(times_ns[i] / 1e9), u[i:i + 1])[0]) ** 2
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

    def angles_at(self, times_ns) -> list[float | None]:
        """The true angle at each instant within the kept history (None outside it)."""
        with self.axis.lock:
            history = np.array(self._angles, dtype=float)
        t = np.asarray(times_ns, dtype=float)
        inside = (t >= history[0, 0]) & (t <= history[-1, 0])
        values = np.interp(t, history[:, 0], history[:, 1])
        return [float(v) if ok else None for v, ok in zip(values, inside)]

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

    def table(self) -> np.ndarray:
        with self.lock:
            return self._state.table_at(float("inf")).copy()

    def level_db(self, host_ns: int | None = None) -> float:
        """Level toward the terminal at host_ns (now by default), transients included."""
        return float(self.levels_db([time.monotonic_ns() if host_ns is None else host_ns])[0])
