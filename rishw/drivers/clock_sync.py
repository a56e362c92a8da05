"""Estimating a device clock against the host's CLOCK_MONOTONIC from timestamped round trips.

The device stamps a TIME request at the arrival of its last byte (PROTOCOL.md). The host knows
a hard lower bound for that instant: the moment it started the write plus the request's wire
time. The true instant is later by the link's one-way delay, which is never below a floor and
often far above it (OS scheduling, USB or pty buffering). So the points (earliest host bound,
device reading) all lie on or above the true line shifted by that floor, and the line that
runs under all of them, as close as it can, estimates it: the lower-envelope fit of Moon,
Skelly and Towsley (1999), a linear program whose optimum is the edge of the points' lower
convex hull above their mean. Least squares over the points, or over the tightest round trips,
follows the delays instead and was tried first (docs/ris.md has the figures).

What the host cannot observe is the floor itself, the shortest write-to-stamp delay of the
link; every estimate is late by it (about 10 us through a pty).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClockFit:
    """device_us = offset_us + rate * (host_ns - ref_ns) / 1000."""

    ref_ns: int
    offset_us: float
    rate: float
    delay_us: float  # mean of the samples' delays above the fitted floor: how noisy the link is
    samples: int

    @property
    def drift_ppm(self) -> float:
        return (self.rate - 1.0) * 1e6

    def device_us(self, host_ns: int) -> float:
        return self.offset_us + self.rate * (host_ns - self.ref_ns) / 1000.0

    def host_ns(self, device_us: float) -> int:
        return int(self.ref_ns + (device_us - self.offset_us) * 1000.0 / self.rate)


MIN_BASELINE_US = 2e6  # below this the drift is not estimated: the delay floor's jitter would dominate it
MAX_DRIFT = 1e-3  # no crystal is off by more (typical: 20-100 ppm)


def consistent(a: tuple, b: tuple) -> bool:
    """Could one running clock have read sample a and then sample b? Each reading was taken
    between its request's sending and its reply's reading, whatever the link's speed, so the
    device time between them is bounded from both sides."""
    elapsed_us = b[2] - a[2]
    return ((b[0] - a[1]) / 1000.0 * (1 - MAX_DRIFT) - 1 <= elapsed_us
            <= (b[1] - a[0]) / 1000.0 * (1 + MAX_DRIFT) + 1)


def lower_envelope(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) of the line under all points (x, y) with the least summed gap to them."""
    order = np.lexsort((y, x))  # by x, the lowest first among equal x
    hull: list[tuple[float, float]] = []
    for px, py in zip(x[order], y[order]):  # lower hull, Andrew's monotone chain
        while len(hull) >= 2:
            (ax, ay), (bx, by) = hull[-2], hull[-1]
            if (bx - ax) * (py - ay) - (by - ay) * (px - ax) > 0:
                break
            hull.pop()
        hull.append((px, py))
    x_mean = float(np.mean(x))
    for (ax, ay), (bx, by) in zip(hull, hull[1:]):
        if ax <= x_mean <= bx and bx > ax:
            slope = (by - ay) / (bx - ax)
            return slope, ay - slope * ax
    raise ValueError("a lower envelope needs samples at two or more host instants")


def fit(samples: list[tuple[int, int, int]], lead_ns: float = 0.0) -> ClockFit:
    """samples: (host_ns the request was sent, host_ns its reply was read, device_us read); the
    reading was taken no earlier than sending plus lead_ns (the request's wire time). Only that
    earliest bound enters the fit.

    Over less than MIN_BASELINE_US of host time only the offset is fitted (rate 1): a few us of
    jitter over 0.1 s would otherwise mean tens of ppm of error in the rate, worse than a
    crystal's own tolerance.
    """
    if len(samples) < 2:
        raise ValueError("a clock fit needs at least two samples")
    arr = np.array(samples, dtype=np.float64)
    arr[:, 0] += lead_ns
    ref = int(arr[:, 0].min())
    x = (arr[:, 0] - ref) / 1000.0  # us
    y = arr[:, 2]
    if np.ptp(x) < MIN_BASELINE_US:
        rate, offset = 1.0, float(np.min(y - x))
    else:
        rate, offset = lower_envelope(x, y)
    delay = float(np.mean(y - (offset + rate * x)))
    return ClockFit(ref, float(offset), float(rate), delay, len(arr))


class ClockHistory:
    """The round trips of one running device clock (as for fit()) over the last window_s.

    One wrong reading would pull the fit's line under it, so a reading that no running clock
    could have given after the last one is held back: dropped if the next reading agrees with
    the history, and the start of a new history if the next agrees with it instead (the device
    restarted its clock: a reset, a brown-out).
    """

    def __init__(self, window_s: float = 60.0) -> None:
        self.window_ns = window_s * 1e9
        self.samples: deque[tuple[float, float, int]] = deque()
        self.held: tuple | None = None
        self.restarts = 0  # the new histories begun: a run that sees one knows the device lost its state

    def add(self, sample: tuple[float, float, int]) -> str:
        """Returns what became of it: "added", "held" or "restarted"."""
        if not self.samples or consistent(self.samples[-1], sample):
            outcome = "added"
            self.samples.append(sample)
        elif self.held is not None and consistent(self.held, sample):
            outcome = "restarted"
            self.samples = deque([self.held, sample])
            self.restarts += 1
        else:
            self.held = sample
            return "held"
        self.held = None
        return outcome

    def fit(self, now_ns: float, lead_ns: float = 0.0) -> ClockFit:
        """Forgets what is older than the window at now_ns and fits the rest."""
        while self.samples and self.samples[0][0] < now_ns - self.window_ns:
            self.samples.popleft()
        return fit(list(self.samples), lead_ns)
