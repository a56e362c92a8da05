"""When will the turntable cross an angle? A straight line through its recent positions.

At constant velocity, angle against CLOCK_MONOTONIC is a line; a least-squares fit over the
last `window_s` of the timestamped stream averages the encoder's steps and the drive's ripple,
and is refitted with every sample, so each prediction uses the newest motion. A change of
speed under the window (a load, friction) is told from noise and late stamps by the newest
tenth of a second leaving the line on a line of their own that meets it; the window then
starts again where the two lines meet.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
import structlog

from rishw.drivers.turntable.base import PositionSample

log = structlog.get_logger("rishw.session")

CHANGE_S = 0.1  # the newest positions, which must agree with the line through the window
CHANGE_SAMPLES = 5  # at least this many of them (10 ms SYNC: half of them)
CHANGE_BEFORE_S = 0.5  # and the line before them this long (a shorter one follows the drive's ripple)
CHANGE_SHARE = 0.8  # this share of them further off the line through the ones before than
CHANGE_SIGMAS = 5.0  # this many of its rms, and
CHANGE_MIN_DEG = 0.002  # this (a count is 0.1 mdeg; the emulated 0.2% ripple 1 mdeg at 10 deg/s),
CHANGE_FIT = 0.2  # on a line of their own within this share of it (a jump among them: a quarter)


@dataclass(frozen=True)
class Line:
    ref_ns: int
    angle_deg: float  # at ref_ns
    velocity_deg_s: float
    rms_deg: float
    samples: int

    def time_at(self, angle_deg: float) -> int:
        """CLOCK_MONOTONIC ns at which the line reaches angle_deg."""
        return self.ref_ns + int(round((angle_deg - self.angle_deg) / self.velocity_deg_s * 1e9))

    def angle_at(self, t_ns: int) -> float:
        return self.angle_deg + self.velocity_deg_s * (t_ns - self.ref_ns) / 1e9


class AngleFit:
    """Fed by the turntable driver's receive thread (`add`), asked by one step loop (`line`)."""

    def __init__(self, speed_deg_s: float, window_s: float = 1.0, min_samples: int = 10,
                 tolerance: float = 0.02, velocity_noise_deg_s: float = 0.0) -> None:
        self.speed_deg_s = speed_deg_s
        self.window_ns = int(window_s * 1e9)
        self.min_samples = min_samples
        # the band of velocity readings taken as the run's speed: `tolerance` of it, or more where
        # the turntable's own readings stray more (a 2090's 0.1 deg readings over 0.25 s: 0.4 deg/s)
        self.band_deg_s = max(tolerance * speed_deg_s, 1.5 * velocity_noise_deg_s)
        self._samples: deque[tuple[int, float]] = deque()
        self._lock = threading.Lock()
        self.restarts = 0  # how often the speed changed under the window
        self._added = 0  # samples added or cleared: the step loops ask every 2 ms, samples come every 10
        self._cached: tuple[int, Line | None] = (-1, None)

    def add(self, sample: PositionSample) -> None:
        """A turntable listener: keep it short (the driver's receive thread calls it). Only
        samples at the run's speed count (within `band_deg_s`): the run-up would bend the line."""
        v = sample.velocity_deg_s
        if v is None or abs(v - self.speed_deg_s) > self.band_deg_s:
            with self._lock:
                self._samples.clear()  # not at speed (yet, or any more): no line through it
                self._added += 1
            return
        with self._lock:
            self._added += 1
            self._samples.append((sample.t_ns, sample.angle_deg))
            while self._samples and self._samples[0][0] < sample.t_ns - self.window_ns:
                self._samples.popleft()

    def line(self) -> Line | None:
        """The fit over the window, or None while it holds too few samples or no motion; fitted
        once per new sample."""
        with self._lock:
            if self._cached[0] == self._added:
                return self._cached[1]
            added = self._added
            samples = list(self._samples) if len(self._samples) >= self.min_samples else None
        line = None if samples is None else self._fit(np.array([s[0] for s in samples], dtype=np.int64),
                                                      np.array([s[1] for s in samples], dtype=float))
        self._cached = (added, line)
        return line

    def _fit(self, t: np.ndarray, a: np.ndarray) -> Line | None:
        """When the newest positions leave the line together, on a line of their own that meets
        it, the table's speed changed (a load, a drag): the window then starts again where the
        two lines meet, so the line follows in a tenth of a second, not in a whole window."""
        since = self._changed(t, a)
        if since is None:
            return robust_line(t, a)
        with self._lock:
            while self._samples and self._samples[0][0] < since:
                self._samples.popleft()
        self.restarts += 1
        line = robust_line(t[t >= since], a[t >= since])
        log.info("the table's speed changed: the angle fit starts again", since_ms=round(float(t[-1] - since) / 1e6, 1),
                 now_deg_s=None if line is None else round(line.velocity_deg_s, 4))
        return line

    def _changed(self, t: np.ndarray, a: np.ndarray) -> int | None:
        """The instant the speed changed, if it did: most of the newest positions are off the
        line through the ones before them, they lie on a line of their own, and that line meets
        the old one within a tenth of a second before them. Stamps that came late under load
        are not a change: a few of them leave the newest positions off any one line, a run of
        them lies on a line beside the old one that never meets it."""
        recent = t >= t[-1] - CHANGE_S * 1e9
        if recent.sum() < CHANGE_SAMPLES or t[-1] - t[0] < (CHANGE_S + CHANGE_BEFORE_S) * 1e9:
            return None
        before = robust_line(t[~recent], a[~recent])
        if before is None:
            return None
        tr, ar = t[recent], a[recent]
        offsets = ar - (before.angle_deg + before.velocity_deg_s * (tr - before.ref_ns) / 1e9)
        bound = max(CHANGE_SIGMAS * before.rms_deg, CHANGE_MIN_DEG)
        if max(np.sum(offsets > bound), np.sum(offsets < -bound)) < CHANGE_SHARE * len(offsets):
            return None
        x = (tr - tr[0]) / 1e9
        slope, gap = _least_squares(x, offsets)  # the newest positions' own line, against the old
        if np.sqrt(np.mean((offsets - slope * x - gap) ** 2)) > CHANGE_FIT * bound or slope == 0:
            return None
        meet_s = -gap / slope  # where it meets the old line, from the first of them
        if not -CHANGE_S <= meet_s <= x[-1]:
            return None
        return int(tr[0] + meet_s * 1e9)


def robust_line(t_ns: np.ndarray, angle_deg: np.ndarray, ref_ns: int | None = None) -> Line | None:
    """Least squares over the samples near a robust first line: a sample stamped with the wrong
    instant (a reply that came late under load) must not bend the line. The first line is the
    median slope between samples half the span apart and the median offset from it (a first
    least-squares line was bent by one such sample enough to throw out good ones)."""
    ref_ns = int(t_ns[-1]) if ref_ns is None else ref_ns
    t = (np.asarray(t_ns, dtype=np.int64) - ref_ns) / 1e9  # in whole ns first: exact after 104 days up
    a = np.asarray(angle_deg, dtype=float)
    half = len(t) // 2
    if half < 2:
        return None
    apart = t[half:] - t[:-half]
    if not (apart > 0).any():
        return None
    slope = float(np.median((a[half:] - a[:-half])[apart > 0] / apart[apart > 0]))
    intercept = float(np.median(a - slope * t))
    for _ in range(2):
        residual = a - (slope * t + intercept)
        spread = 1.4826 * np.median(np.abs(residual - np.median(residual)))
        keep = np.abs(residual) <= max(3 * spread, 1e-3)
        if keep.sum() < 3:
            return None
        slope, intercept = _least_squares(t[keep], a[keep])
    if abs(slope) < 1e-6:
        return None
    residual = a[keep] - (slope * t[keep] + intercept)
    return Line(ref_ns, intercept, slope, float(np.sqrt(np.mean(residual ** 2))), int(keep.sum()))


def _least_squares(t: np.ndarray, a: np.ndarray) -> tuple[float, float]:
    """Slope and intercept, in closed form: np.polyfit's SVD costs ten times more, and the step
    loops refit every 2 ms."""
    t_mean, a_mean = t.mean(), a.mean()
    dt = t - t_mean
    slope = float(np.dot(dt, a - a_mean) / np.dot(dt, dt))
    return slope, float(a_mean - slope * t_mean)
