"""A device's free-running microsecond clock, as a crystal keeps it: offset and drift against
the host's CLOCK_MONOTONIC, which the emulator shares with the host."""

from __future__ import annotations

import math
import time


NUDGE_MAX = 10_000
FAR_NS = 2**53  # 104 days after the clock's start: no booking that far is ever due here


class DeviceClock:
    def __init__(self, offset_us: float = 0.0, drift_ppm: float = 0.0) -> None:
        self.drift_ppm = float(drift_ppm)
        self.restart(time.monotonic_ns(), offset_us)  # the reading when the emulator starts

    def restart(self, host_ns: int, from_us: float = 0.0) -> None:
        """Power-on or reset at host_ns: the clock counts from from_us (0 after a reset or a
        brown-out, as PROTOCOL.md has it)."""
        self.epoch_ns = host_ns
        self.offset_us = float(from_us)

    @property
    def rate(self) -> float:
        return 1.0 + self.drift_ppm * 1e-6

    def device_us(self, host_ns: int | None = None) -> int:
        host_ns = time.monotonic_ns() if host_ns is None else host_ns
        return int(self.offset_us + (host_ns - self.epoch_ns) * self.rate / 1000.0)

    def host_ns(self, device_us: float) -> int:
        """The first host instant at which the device clock reads device_us (the float inverse can
        be a nanosecond off either way, so it is nudged until device_us reads exactly right)."""
        host_ns = math.ceil(self.epoch_ns + (device_us - self.offset_us) * 1000.0 / self.rate)
        if host_ns - self.epoch_ns > FAR_NS:  # t_us = 2**63: never due in an emulator's life
            return host_ns
        for _ in range(NUDGE_MAX):  # bounded
            if self.device_us(host_ns) >= device_us:
                break
            host_ns += 1
        for _ in range(NUDGE_MAX):
            if self.device_us(host_ns - 1) < device_us:
                break
            host_ns -= 1
        return host_ns
