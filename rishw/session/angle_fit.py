"""When will the turntable cross an angle? A straight line through its recent positions.

At constant velocity, angle against CLOCK_MONOTONIC is a line; a least-squares fit over the
last `window_s` of the timestamped stream averages the encoder's steps and the drive's ripple,
and is refitted with every sample, so each prediction uses the newest motion.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from rishw.drivers.turntable.base import PositionSample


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
    def __init__(self, speed_deg_s: float, window_s: float = 1.0, min_samples: int = 10,
                 tolerance: float = 0.02) -> None:
        self.speed_deg_s = speed_deg_s
        self.window_ns = int(window_s * 1e9)
        self.min_samples = min_samples
        self.tolerance = tolerance
        self._samples: deque[tuple[int, float]] = deque()
        self._lock = threading.Lock()

    def add(self, sample: PositionSample) -> None:
        """A turntable listener: keep it short (the driver's receive thread calls it). Only
        samples at the run's speed count (within `tolerance`): the run-up would bend the line."""
        v = sample.velocity_deg_s
        if v is None or abs(v - self.speed_deg_s) > self.tolerance * self.speed_deg_s:
            with self._lock:
                self._samples.clear()  # not at speed (yet, or any more): no line through it
            return
        with self._lock:
            self._samples.append((sample.t_ns, sample.angle_deg))
            while self._samples and self._samples[0][0] < sample.t_ns - self.window_ns:
                self._samples.popleft()

    def line(self) -> Line | None:
        """The fit over the window, or None while it holds too few samples or no motion."""
        with self._lock:
            if len(self._samples) < self.min_samples:
                return None
            data = np.array(self._samples, dtype=float)
        return robust_line(data[:, 0], data[:, 1])


def robust_line(t_ns: np.ndarray, angle_deg: np.ndarray, ref_ns: int | None = None) -> Line | None:
    """Least squares, then again without the samples far off the first line: a sample stamped
    with the wrong instant (a reply that came late under load) must not bend the line."""
    ref_ns = int(t_ns[-1]) if ref_ns is None else ref_ns
    t = (np.asarray(t_ns, dtype=float) - ref_ns) / 1e9
    a = np.asarray(angle_deg, dtype=float)
    keep = np.ones(len(t), dtype=bool)
    for _ in range(2):
        if keep.sum() < 3:
            return None
        slope, intercept = np.polyfit(t[keep], a[keep], 1)
        residual = a - (slope * t + intercept)
        spread = 1.4826 * np.median(np.abs(residual[keep] - np.median(residual[keep])))
        keep = np.abs(residual) <= max(3 * spread, 1e-3)
    if abs(slope) < 1e-6:
        return None
    rms = float(np.sqrt(np.mean(residual[keep] ** 2))) if keep.any() else float("nan")
    return Line(ref_ns, float(intercept), float(slope), rms, int(keep.sum()))
