"""The turntable's mechanics: what a servo axis does with a command, step by step.

Trapezoidal profiles under acceleration, deceleration and speed limits; an encoder of finite
resolution; a configurable speed ripple (cogging, a belt); soft limits (the controller refuses
to go past) and hard limits (limit switches: the axis stops and faults); a following error
when the axis cannot keep up with its profile (a jam, injected through the backdoor); a drag
over a sector of the turn (a cable or a bearing the servo does not fully make up for, also
injected through the backdoor).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

from rishw.errors import ConfigError


@dataclass(frozen=True)
class MotionLimits:
    max_speed_deg_s: float = 30.0
    accel_deg_s2: float = 60.0
    decel_deg_s2: float = 60.0
    quick_stop_decel_deg_s2: float = 300.0
    counts_per_deg: int = 10_000  # encoder counts per degree at the table (gear ratio included)
    ripple: float = 0.002  # relative speed ripple amplitude
    ripple_hz: float = 3.0
    soft_min_deg: float = -180.0
    soft_max_deg: float = 180.0
    hard_min_deg: float = -185.0
    hard_max_deg: float = 185.0
    following_window_deg: float = 0.5

    def __post_init__(self) -> None:
        for name in ("max_speed_deg_s", "accel_deg_s2", "decel_deg_s2", "quick_stop_decel_deg_s2",
                     "following_window_deg"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}={getattr(self, name)!r}: must be > 0")
        if not self.hard_min_deg <= self.soft_min_deg < self.soft_max_deg <= self.hard_max_deg:
            raise ConfigError("limits: need hard_min_deg <= soft_min_deg < soft_max_deg <= hard_max_deg")
        if not (isinstance(self.counts_per_deg, int) and self.counts_per_deg > 0):
            raise ConfigError(f"counts_per_deg={self.counts_per_deg!r}: must be a whole number > 0")


class Axis:
    """One rotary axis. `step(now)` advances it; every other method is a command. Thread-safe."""

    def __init__(self, limits: MotionLimits | None = None) -> None:
        self.limits = limits or MotionLimits()
        self.lock = threading.RLock()
        self.position = 0.0  # true angle, deg
        self.velocity = 0.0  # deg/s, as the encoder sees it
        self.velocity_cmd = 0.0  # the profile's velocity
        self.offset = 0.0  # added to the encoder reading (relabelling, zeroing)
        self.mode = "idle"  # idle | position | velocity
        self.target = 0.0
        self.speed = 0.0  # profile speed (position mode) or target velocity (velocity mode)
        self.decel = self.limits.decel_deg_s2
        self.fault: str | None = None
        self.jammed = False
        self.drag: tuple[float, float, float] | None = None  # (speed factor, from deg, to deg), true angles
        self._profile_pos = 0.0  # where the profile says the axis should be (following error)
        self.soft_min_deg = self.limits.soft_min_deg  # the controller may narrow these (CiA 402 0x607D)
        self.soft_max_deg = self.limits.soft_max_deg
        self._t = time.monotonic_ns()
        self.last_stop: dict | None = None

    # ------------------------------------------------------------------ readings
    def encoder_deg(self) -> float:
        """The reading: quantised to the encoder, relabelled by the offset."""
        c = self.limits.counts_per_deg
        with self.lock:
            return math.floor(self.position * c + 0.5) / c + self.offset

    def encoder_deg_at(self, host_ns: int) -> float:
        """The reading at host_ns, a moment ago (a drive samples on SYNC's arrival, before the
        emulator gets to it): the position then, from the last step's position and velocity."""
        c = self.limits.counts_per_deg
        with self.lock:
            back_s = max(0.0, (self._t - host_ns) / 1e9)
            return math.floor((self.position - self.velocity * back_s) * c + 0.5) / c + self.offset

    def moving(self) -> bool:
        with self.lock:
            return abs(self.velocity_cmd) > 1e-9 or (self.mode == "position" and abs(self.target - self.position) > 1e-9
                                                     and self.fault is None)

    # ------------------------------------------------------------------ commands
    def seek(self, target_reading: float, speed: float | None = None) -> None:
        with self.lock:
            target = target_reading - self.offset
            if not self.soft_min_deg <= target <= self.soft_max_deg:
                raise ValueError(f"target {target_reading:g} deg is beyond the soft limits")
            self.mode, self.target = "position", target
            # None: the axis' maximum; 0 is a profile that does not advance, never "the maximum"
            self.speed = self.limits.max_speed_deg_s if speed is None else min(abs(speed), self.limits.max_speed_deg_s)
            self.decel = self.limits.decel_deg_s2

    def run(self, velocity: float) -> None:
        with self.lock:
            self.mode = "velocity"
            self.speed = max(-self.limits.max_speed_deg_s, min(self.limits.max_speed_deg_s, velocity))
            self.decel = self.limits.decel_deg_s2

    def stop(self, quick: bool = False) -> None:
        with self.lock:
            self.last_stop = {"host_ns": time.monotonic_ns(), "quick": quick}  # the truth of when it began to stop
            self.mode, self.speed = "velocity", 0.0
            self.decel = self.limits.quick_stop_decel_deg_s2 if quick else self.limits.decel_deg_s2

    def relabel(self, reading: float) -> None:
        with self.lock:
            self.offset = reading - self.position

    def set_fault(self, reason: str) -> None:
        with self.lock:
            if self.fault is None:
                self.fault = reason
            self.stop(quick=True)

    def clear_fault(self) -> None:
        with self.lock:
            self.fault = None
            self.jammed = False

    # ------------------------------------------------------------------ physics
    def step(self, now_ns: int | None = None) -> None:
        with self.lock:  # the time is read under the lock: three threads step this axis
            now_ns = time.monotonic_ns() if now_ns is None else now_ns
            dt = max(0.0, (now_ns - self._t) / 1e9)
            self._t = max(self._t, now_ns)
            if dt == 0:
                return
            lim = self.limits
            v = self.velocity_cmd
            if self.mode == "position":
                remaining = self.target - self.position
                want = math.copysign(min(self.speed, math.sqrt(2 * self.decel * abs(remaining))), remaining)
            else:
                want = self.speed
                room = (self.soft_max_deg - self.position) if want > 0 else (self.position - self.soft_min_deg)
                if want and room <= 0 and want * v >= 0:
                    want = self.speed = 0.0  # at or past the soft limit: no step further out
            rate = lim.accel_deg_s2 if abs(want) > abs(v) and want * v >= 0 else self.decel
            v += max(-rate * dt, min(rate * dt, want - v))
            ripple = 1.0 + lim.ripple * math.sin(2 * math.pi * lim.ripple_hz * now_ns / 1e9)
            step = 0.0 if self.jammed else v * ripple * dt
            if self.drag is not None and self.drag[1] <= self.position <= self.drag[2]:
                step *= self.drag[0]
            arrived = self.mode == "position" and abs(self.target - self.position) <= abs(step) + 1e-9
            if arrived:
                step, v = self.target - self.position, 0.0
            self.position += step
            # the profile arrives with the axis (a long step must not read as a following error)
            self._profile_pos = self.position if arrived else self._profile_pos + v * dt
            self.velocity_cmd = v
            self.velocity = step / dt
            if abs(self._profile_pos - self.position) > lim.following_window_deg:
                self._halt("following error")
            if not lim.hard_min_deg <= self.position <= lim.hard_max_deg:
                self.position = max(lim.hard_min_deg, min(lim.hard_max_deg, self.position))
                self._halt("hard limit switch")
            if self.mode == "velocity" and self.speed:
                room = (self.soft_max_deg - self.position) if self.speed > 0 else (self.position - self.soft_min_deg)
                if v * v / (2 * self.decel) >= room:
                    self.speed = 0.0  # the controller's soft limit: brake so as to stop at it
            if self.mode == "position" and not self.moving():
                self._profile_pos = self.position

    def _halt(self, reason: str) -> None:
        self.fault = self.fault or reason
        self.mode, self.speed, self.velocity, self.velocity_cmd = "velocity", 0.0, 0.0, 0.0
        self._profile_pos = self.position
