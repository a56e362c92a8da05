"""Switching transients: what the surface really reflects while its diodes change state.

Two physical effects, both seeded and configured in [transient]:

1. Each element whose state changes passes through a mismatched state: over `switch_time_s`
   its reflection moves from the old state's to the new one's (for 1 bit the two are opposite,
   so half-way the element reflects almost nothing).
2. The PIN bias rail sags when many diodes switch together: each switching diode draws a charge
   from the rail's bulk capacitor, so the rail droops by `droop_per_flip` (a fraction of the
   bias headroom) per simultaneous flip and recovers exponentially with `recovery_s` (the
   regulator and capacitor). Every element has a bias margin (its diode's spread, uniform in
   [margin_min, margin_max], drawn from `seed`); while the droop exceeds an element's margin its
   diode sits between its states, whatever state it was set to, and reflects with amplitude
   `unbiased_amplitude` at a phase of its own (also drawn from `seed`).

With the defaults a whole-table switch (100 flips or more) droops the rail by 2 or more, far
past every margin, and the level toward the terminal falls about 20 dB for 3-4 ms; one row (16
flips) droops it by 0.32, below every margin, so only the 16 switching elements move.
The dip is never written down: it comes out of eq. 2 applied to these weights.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from rishw.errors import ConfigError
from rishw.model.synthesis import state_phase


@dataclass(frozen=True)
class TransientModel:
    switch_time_s: float = 50e-6
    droop_per_flip: float = 0.02
    recovery_s: float = 4e-3
    margin_min: float = 0.35
    margin_max: float = 1.0
    unbiased_amplitude: float = 0.35
    seed: int = 0
    enabled: bool = True

    def __post_init__(self) -> None:
        for name, lo, hi in (("switch_time_s", 0, 1), ("droop_per_flip", 0, 10), ("recovery_s", 1e-9, 10),
                             ("margin_min", 0, 100), ("margin_max", 0, 100), ("unbiased_amplitude", 0, 1)):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and lo <= value <= hi):
                raise ConfigError(f"{name}={value!r}: must be a number from {lo:g} to {hi:g}")
        if self.margin_max < self.margin_min:
            raise ConfigError(f"margin_max={self.margin_max!r}: must be >= margin_min ({self.margin_min!r})")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"seed={self.seed!r}: must be a whole number >= 0")

    def element_draws(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(bias margin, under-biased phase) of each element, fixed by the seed."""
        rng = np.random.default_rng(self.seed)
        return rng.uniform(self.margin_min, self.margin_max, shape), rng.uniform(0, 2 * np.pi, shape)


class SurfaceState:
    """The true state of the surface over time: its table and the transients of each switch.

    Used by the simulator and by the emulated chamber, which records every latch here and asks
    for the weights at the instant a measurement is made. Queries may come in any order; each
    finds its switches by bisection (O(log n)), and `forget_before` drops what no query of a
    later instant can reach, so an emulator that runs for hours stays as fast and as small.
    """

    def __init__(self, feed, bits: int, table: np.ndarray, model: TransientModel | None = None,
                 t0_s: float = float("-inf")) -> None:
        self.feed = feed
        self.bits = bits
        self.model = model or TransientModel()
        self._margins, self._unbiased_phase = self.model.element_draws(table.shape)
        self._times: list[float] = [t0_s]
        self._tables: list[np.ndarray] = [np.array(table, dtype=np.uint8)]
        self._flips: list[int] = [0]  # elements changed by each switch

    @property
    def horizon_s(self) -> float:
        """How long a switch can still disturb the surface (the rail's droop has died out)."""
        return max(20 * self.model.recovery_s, self.model.switch_time_s)

    def switch(self, t_s: float, table: np.ndarray) -> int:
        """Record that `table` was applied at t_s (not before the last switch); returns the flips."""
        if t_s < self._times[-1]:
            raise ValueError(f"switch at {t_s} s is before the last one at {self._times[-1]} s")
        table = np.array(table, dtype=np.uint8)
        flips = int(np.count_nonzero(table != self._tables[-1]))
        self._times.append(float(t_s))
        self._tables.append(table)
        self._flips.append(flips)
        return flips

    def forget_before(self, t_s: float) -> None:
        """Drop the switches no query at t_s or later can see: older than the horizon, except the
        table in force then (the one the next switch is compared with)."""
        keep = bisect.bisect_right(self._times, t_s - self.horizon_s) - 1
        if keep > 0:
            del self._times[:keep], self._tables[:keep], self._flips[:keep]

    def __len__(self) -> int:
        return len(self._times)

    def time_of(self, k: int) -> float:
        return self._times[k]

    def _index(self, t_s: float) -> int:
        return max(0, bisect.bisect_right(self._times, t_s) - 1)

    def _indices(self, times_s: np.ndarray) -> np.ndarray:
        """_index for many instants: a search in the window of switches between their extremes."""
        lo = self._index(float(times_s.min()))
        hi = bisect.bisect_right(self._times, float(times_s.max()))
        window = np.asarray(self._times[lo:max(hi, lo + 1)])
        return lo + np.maximum(np.searchsorted(window, times_s, side="right") - 1, 0)

    def table_at(self, t_s: float) -> np.ndarray:
        return self._tables[self._index(t_s)]

    def steady_groups(self, times_s: np.ndarray):
        """For many instants: (table, mask) of the settled ones per table in force, and the
        indices of the unsettled ones, so that steady fields can be computed in one go."""
        times_s = np.asarray(times_s, dtype=float)
        if not len(times_s):
            return [], np.zeros(0, dtype=int)
        index = self._indices(times_s)
        settled = self.settled_many(times_s)
        groups = [(self._tables[k], settled & (index == k)) for k in np.unique(index[settled])]
        return groups, np.flatnonzero(~settled)

    def steady_weights(self, table: np.ndarray) -> np.ndarray:
        return self.feed.weights * np.exp(1j * state_phase(table, self.bits))

    def weights(self, t_s: float) -> np.ndarray:
        """Complex reflection of every element at t_s, transients included."""
        return self.weights_many(np.array([t_s]))[0]

    def switches_near(self, t0_s: float, t1_s: float):
        """The switches that changed an element and can disturb t0_s .. t1_s: index, instant, flips."""
        lo = max(1, bisect.bisect_left(self._times, t0_s - self.horizon_s))
        js = [j for j in range(lo, bisect.bisect_right(self._times, t1_s)) if self._flips[j]]
        return (np.array(js, dtype=int), np.array([self._times[j] for j in js], dtype=float),
                np.array([self._flips[j] for j in js], dtype=float))

    def _disturbance(self, times_s: np.ndarray):
        """For many instants: the rail droop, and the switches in motion as (switch indices,
        instant indices, fraction done) groups, oldest first. The droop is a sum of decaying
        exponentials: a running sum over the switches in order, 100 recovery times at a time so
        the exponentials stay finite; the cost is instants plus switches, not their product."""
        m = self.model
        droop = np.zeros(times_s.shape)
        moving = []
        if not m.enabled or not len(times_s) or len(self._times) < 2:
            return droop, moving
        t_min = float(times_s.min())
        js, tj, fj = self.switches_near(t_min, float(times_s.max()))
        if not len(js):
            return droop, moving
        last = np.searchsorted(tj, times_s, side="right") - 1  # the newest switch at or before each
        span = 100 * m.recovery_s
        chunk = np.floor((times_s - t_min) / span)
        for c in np.unique(chunk):
            at = np.flatnonzero(chunk == c)
            ref = t_min + c * span
            first, end = np.searchsorted(tj, [ref - self.horizon_s, ref + span], side="right")
            terms = np.cumsum(fj[first:end] * np.exp((tj[first:end] - ref) / m.recovery_s))
            k = last[at] - first
            ok = k >= 0
            droop[at[ok]] = m.droop_per_flip * np.exp(-(times_s[at[ok]] - ref) / m.recovery_s) * terms[k[ok]]
        # a switch is in motion for switch_time_s: at most `lags` + 1 of them at once
        lags = int(np.max(np.arange(len(tj)) - np.searchsorted(tj, tj - m.switch_time_s, side="right")))
        for lag in range(lags, -1, -1):
            i = last - lag
            age = times_s - tj[np.maximum(i, 0)]
            ok = np.flatnonzero((i >= 0) & (age < m.switch_time_s))
            if len(ok):
                moving.append((js[i[ok]], ok, age[ok] / m.switch_time_s))
        return droop, moving

    def settled_many(self, times_s: np.ndarray) -> np.ndarray:
        """settled() for many instants at once (the power meter asks thousands a second)."""
        times_s = np.asarray(times_s, dtype=float)
        droop, moving = self._disturbance(times_s)
        out = ~(droop > self._margins.min())
        for _, which, _ in moving:
            out[which] = False
        return out

    def weights_many(self, times_s: np.ndarray) -> np.ndarray:
        """Complex reflection of every element at each instant, transients included: (K, M, N)."""
        times_s = np.asarray(times_s, dtype=float)
        if not len(times_s):
            return np.zeros((0,) + self._margins.shape, dtype=complex)
        index = self._indices(times_s)
        droop, moving = self._disturbance(times_s)
        # the steady weights of every table involved, once each
        needed = np.unique(np.concatenate([index] + [np.concatenate([j - 1, j]) for j, _, _ in moving]))
        stack = np.stack([self._tables[k] for k in needed])
        steady = self.feed.weights * np.exp(1j * state_phase(stack, self.bits))
        w = steady[np.searchsorted(needed, index)]
        for switches, which, done in moving:  # oldest first: a later switch's motion wins
            before = np.searchsorted(needed, switches - 1)
            after = np.searchsorted(needed, switches)
            s = done[:, None, None]
            changed = stack[before] != stack[after]
            w[which] = np.where(changed, (1 - s) * steady[before] + s * steady[after], w[which])
        under = self._margins[None] < droop[:, None, None]
        if under.any():
            unbiased = self.feed.amplitude * self.model.unbiased_amplitude * np.exp(
                1j * (self.feed.phase_rad + self._unbiased_phase))
            w = np.where(under, unbiased[None], w)
        return w

    def settled(self, t_s: float) -> bool:
        """True when no switch still disturbs the surface at t_s."""
        return bool(self.settled_many(np.array([t_s]))[0])
