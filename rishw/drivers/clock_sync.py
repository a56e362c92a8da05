"""Estimating a device clock against the host's CLOCK_MONOTONIC from timestamped round trips.

The device stamps a TIME request at the arrival of its last byte (PROTOCOL.md), so each sample
brackets that instant between the request's write plus its wire time (earliest) and the
reply's arrival less its wire time (latest). The earliest bound is the estimate: it is off only
by the host's write latency, which the tightest round trips minimise; the latest bound only
serves to rank the samples. A least-squares line through the kept samples gives offset and
drift, as NTP-like schemes do.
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


MIN_BASELINE_US = 2e6  # below this the drift is not estimated: sample noise would dominate it


def fit(samples: list[tuple[int, int, int]], keep: float = 0.4) -> ClockFit:
    """samples: (host_ns earliest, host_ns latest, device_us). Keeps the tightest `keep` fraction.

    Over less than MIN_BASELINE_US of host time only the offset is fitted (rate 1): 20 us of
    timestamp noise over 0.1 s would otherwise mean a 200 ppm error in the rate, worse than a
    crystal's own tolerance.
    """
    if len(samples) < 2:
        raise ValueError("a clock fit needs at least two samples")
    arr = np.array(samples, dtype=np.float64)
    width = arr[:, 1] - arr[:, 0]
    kept = arr[width <= np.quantile(width, keep)] if len(arr) >= 4 else arr
    host = kept[:, 0]
    ref = int(host[0])
    x = (host - ref) / 1000.0  # us
    y = kept[:, 2]
    if np.ptp(x) < MIN_BASELINE_US:
        rate, offset = 1.0, float(np.mean(y - x))
    else:
        rate, offset = np.polyfit(x, y, 1)
    residual = float(np.sqrt(np.mean((y - (offset + rate * x)) ** 2)))
    return ClockFit(ref, float(offset), float(rate), residual, len(kept))
