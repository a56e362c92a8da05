"""Estimating a device clock against the host's CLOCK_MONOTONIC from timestamped round trips.

Each sample brackets the device's reading between the earliest host instant it can have been
taken (request sent + its wire time) and the latest (reply received - its wire time); the
midpoint is the estimate. A least-squares line through the samples gives offset and drift, as
NTP-like and PTP-like schemes do; samples with the longest round trips are discarded first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClockFit:
    """device_us = offset_us + rate * (host_ns - ref_ns) / 1000."""

    ref_ns: int
    offset_us: float
    rate: float
    residual_us: float  # rms misfit of the kept samples
    samples: int

    @property
    def drift_ppm(self) -> float:
        return (self.rate - 1.0) * 1e6

    def device_us(self, host_ns: int) -> float:
        return self.offset_us + self.rate * (host_ns - self.ref_ns) / 1000.0

    def host_ns(self, device_us: float) -> int:
        return int(self.ref_ns + (device_us - self.offset_us) * 1000.0 / self.rate)


def fit(samples: list[tuple[int, int, int]], keep: float = 0.7) -> ClockFit:
    """samples: (host_ns earliest, host_ns latest, device_us). Keeps the tightest `keep` fraction."""
    if len(samples) < 2:
        raise ValueError("a clock fit needs at least two samples")
    arr = np.array(samples, dtype=np.float64)
    width = arr[:, 1] - arr[:, 0]
    kept = arr[width <= np.quantile(width, keep)] if len(arr) >= 4 else arr
    host = (kept[:, 0] + kept[:, 1]) / 2
    ref = int(host[0])
    x = (host - ref) / 1000.0  # us
    y = kept[:, 2]
    if np.ptp(x) < 1.0:
        rate, offset = 1.0, float(np.mean(y - x))
    else:
        rate, offset = np.polyfit(x, y, 1)
    residual = float(np.sqrt(np.mean((y - (offset + rate * x)) ** 2)))
    return ClockFit(ref, float(offset), float(rate), residual, len(kept))
