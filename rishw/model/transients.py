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
    for the weights at the instant a measurement is made. Queries may come in any order.
    """

    def __init__(self, feed, bits: int, table: np.ndarray, model: TransientModel | None = None,
                 t0_s: float = float("-inf")) -> None:
        self.feed = feed
        self.bits = bits
        self.model = model or TransientModel()
        self._margins, self._unbiased_phase = self.model.element_draws(table.shape)
        self._times: list[float] = [t0_s]
        self._tables: list[np.ndarray] = [np.array(table, dtype=np.uint8)]

    def switch(self, t_s: float, table: np.ndarray) -> int:
        """Record that `table` was applied at t_s (not before the last switch); returns the flips."""
        if t_s < self._times[-1]:
            raise ValueError(f"switch at {t_s} s is before the last one at {self._times[-1]} s")
        table = np.array(table, dtype=np.uint8)
        flips = int(np.count_nonzero(table != self._tables[-1]))
        self._times.append(float(t_s))
        self._tables.append(table)
        return flips

    def table_at(self, t_s: float) -> np.ndarray:
        return self._tables[max(0, int(np.searchsorted(self._times, t_s, side="right")) - 1)]

    def steady_groups(self, times_s: np.ndarray):
        """For many instants: (table, mask) of the settled ones per table in force, and the
        indices of the unsettled ones, so that steady fields can be computed in one go."""
        times_s = np.asarray(times_s, dtype=float)
        index = np.maximum(np.searchsorted(self._times, times_s, side="right") - 1, 0)
        settled = self.settled_many(times_s)
        groups = [(self._tables[k], settled & (index == k)) for k in np.unique(index[settled])]
        return groups, np.flatnonzero(~settled)

    def steady_weights(self, table: np.ndarray) -> np.ndarray:
        return self.feed.weights * np.exp(1j * state_phase(table, self.bits))

    def _recent(self, t_s: float):
        """Index of the table in force, the rail droop, and the switches still in transition."""
        i = max(0, int(np.searchsorted(self._times, t_s, side="right")) - 1)
        m = self.model
        droop, moving = 0.0, []
        if m.enabled:
            for j in range(i, 0, -1):
                age = t_s - self._times[j]
                if age > 20 * m.recovery_s and age > m.switch_time_s:
                    break  # older switches have no effect left
                changed = self._tables[j - 1] != self._tables[j]
                droop += np.count_nonzero(changed) * m.droop_per_flip * np.exp(-age / m.recovery_s)
                if age < m.switch_time_s and changed.any():
                    moving.append((j, changed, age / m.switch_time_s))
        return i, droop, moving

    def weights(self, t_s: float) -> np.ndarray:
        """Complex reflection of every element at t_s, transients included."""
        i, droop, moving = self._recent(t_s)
        w = self.steady_weights(self._tables[i])
        for j, changed, s in reversed(moving):
            mix = (1 - s) * self.steady_weights(self._tables[j - 1]) + s * self.steady_weights(self._tables[j])
            w = np.where(changed, mix, w)
        under = self._margins < droop
        if under.any():
            phase = self.feed.phase_rad + self._unbiased_phase
            w = np.where(under, self.feed.amplitude * self.model.unbiased_amplitude * np.exp(1j * phase), w)
        return w

    def settled_many(self, times_s: np.ndarray) -> np.ndarray:
        """settled() for many instants at once (the power meter asks thousands a second)."""
        times_s = np.asarray(times_s, dtype=float)
        out = np.ones(times_s.shape, dtype=bool)
        m = self.model
        if not m.enabled or not len(times_s) or len(self._times) < 2:
            return out
        horizon = max(20 * m.recovery_s, m.switch_time_s)
        first = max(1, int(np.searchsorted(self._times, times_s.min() - horizon)))
        droop = np.zeros(times_s.shape)
        for j in range(first, len(self._times)):
            age = times_s - self._times[j]
            after = age >= 0
            flips = np.count_nonzero(self._tables[j - 1] != self._tables[j])
            droop += np.where(after, flips * m.droop_per_flip * np.exp(-np.clip(age, 0, None) / m.recovery_s), 0.0)
            out &= ~(after & (age < m.switch_time_s) & (flips > 0))
        return out & ~(droop > self._margins.min())

    def settled(self, t_s: float) -> bool:
        """True when no switch still disturbs the surface at t_s."""
        return bool(self.settled_many(np.array([t_s]))[0])
