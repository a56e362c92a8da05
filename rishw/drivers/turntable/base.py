"""One interface for every turntable: move, run, stop, a stream of timestamped positions.

Implementations: `cia402.Cia402Turntable` (a servo drive on CANopen) and
`ascii_positioner.AsciiPositioner` (an ETS-Lindgren-style controller on RS-232). Every
position carries the CLOCK_MONOTONIC instant at which it was measured, not when it arrived.
"""

from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

import structlog

from rishw.errors import RishwError

log = structlog.get_logger("rishw.drivers.turntable")
STOPPED = "turntable stopped"  # what a run, a command and the daemon say of the table after a stop
UNCONFIRMED = "turntable NOT confirmed stopped: check it"
STILL_CHECK_S = 3.0  # after a failed stop: how long fresh readings may take to show the table standing still


class TurntableError(RishwError):
    pass


class TurntableLimitError(TurntableError):
    pass


class TurntableFault(TurntableError):
    pass


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(value)


@dataclass(frozen=True)
class PositionSample:
    t_ns: int  # CLOCK_MONOTONIC instant of the measurement
    angle_deg: float
    velocity_deg_s: float | None = None
    received_ns: int = 0  # when the host had it


@dataclass(frozen=True)
class TurntableStatus:
    angle_deg: float
    velocity_deg_s: float
    moving: bool
    fault: str | None
    state: str

    def to_json(self) -> dict:
        return dict(self.__dict__)


class Turntable(ABC):
    """Soft limits are checked here, before anything is sent; the controller has its own too.

    Every wait is bounded and checks the link and the age of the newest sample: a dead link or
    a stream that went quiet is an error within `stale_after_s`, never a wait on old news.
    """

    def __init__(self, min_deg: float = -180.0, max_deg: float = 180.0, max_speed_deg_s: float = 20.0,
                 history: int = 100_000, stale_after_s: float = 0.8, standstill_deg_s: float = 0.05) -> None:
        for name, value in (("min_deg", min_deg), ("max_deg", max_deg)):
            if not (_is_number(value) and math.isfinite(value)):
                raise TurntableError(f"{name}={value!r}: give a finite number of degrees")
        if not min_deg < max_deg:
            raise TurntableError(f"soft limits min {min_deg} >= max {max_deg}: give min_deg < max_deg")
        for name, value in (("max_speed_deg_s", max_speed_deg_s), ("stale_after_s", stale_after_s),
                            ("standstill_deg_s", standstill_deg_s)):
            if not (_is_number(value) and 0 < value < math.inf):
                raise TurntableError(f"{name}={value!r}: must be a number > 0")
        self.min_deg, self.max_deg, self.max_speed_deg_s = float(min_deg), float(max_deg), float(max_speed_deg_s)
        self.stale_after_s, self.standstill_deg_s = float(stale_after_s), float(standstill_deg_s)
        self.samples: deque[PositionSample] = deque(maxlen=history)
        self._listeners: list = []
        self._cond = threading.Condition()
        self.log = log

    # ------------------------------------------------------------------ stream
    def add_listener(self, fn) -> None:
        """fn(sample) for every position, on the driver's receiving thread: keep it short."""
        self._listeners.append(fn)

    def remove_listener(self, fn) -> None:
        if fn in self._listeners:
            self._listeners.remove(fn)

    def _publish(self, sample: PositionSample) -> None:
        with self._cond:
            self.samples.append(sample)
            self._cond.notify_all()
        for fn in list(self._listeners):
            fn(sample)

    def check_link(self) -> None:
        """Raise TurntableError if the link to the controller is known to be dead."""

    def latest(self, timeout: float = 1.0) -> PositionSample:
        """The newest sample, waiting up to `timeout` for the first; an error if the link is dead
        or the newest sample is older than `stale_after_s`."""
        self.check_link()
        with self._cond:
            if not self.samples and not self._cond.wait_for(lambda: bool(self.samples), timeout):
                self.check_link()
                raise TurntableError(f"{self.name}: no position received within {timeout:g} s; check the link")
            sample = self.samples[-1]
        age_s = (time.monotonic_ns() - sample.received_ns) / 1e9
        if age_s > self.stale_after_s:
            self.check_link()
            raise TurntableError(f"{self.name}: no position for {age_s * 1000:.0f} ms (the newest is stale); "
                                 f"check the link and the controller's power")
        return sample

    def wait_for(self, predicate, timeout: float) -> PositionSample:
        """Wait until predicate(latest sample) holds; TurntableError on timeout, fault or a dead link."""
        deadline = time.monotonic() + timeout
        while True:
            sample = self.latest(max(0.001, min(self.stale_after_s, deadline - time.monotonic())))
            if predicate(sample):
                return sample
            fault = self.fault()
            if fault:
                raise TurntableFault(f"{self.name}: drive fault: {fault}")
            if time.monotonic() >= deadline:
                raise TurntableError(f"{self.name}: condition not reached within {timeout:g} s "
                                     f"(at {sample.angle_deg:.3f} deg)")
            with self._cond:
                self._cond.wait(0.05)

    def wait_until_stopped(self, timeout: float = 60.0) -> TurntableStatus:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            status = self.status()
            if status.fault:
                raise TurntableFault(f"{self.name}: drive fault: {status.fault}")
            if not status.moving:
                return status
            time.sleep(0.02)
        raise TurntableError(f"{self.name}: still moving after {timeout:g} s")

    # ------------------------------------------------------------------ checks
    def check_angle(self, angle_deg: float) -> float:
        if not (_is_number(angle_deg) and self.min_deg <= angle_deg <= self.max_deg):
            raise TurntableLimitError(f"{self.name}: target {angle_deg} deg is outside the soft limits "
                                      f"{self.min_deg:g} .. {self.max_deg:g} deg; nothing was sent")
        return float(angle_deg)

    def check_speed(self, speed: float) -> float:
        """A speed for a move: > 0 and at most the limit (0 is not 'the default')."""
        if not (_is_number(speed) and 0 < speed <= self.max_speed_deg_s):
            raise TurntableLimitError(f"{self.name}: speed {speed} deg/s: give a speed > 0 and at most "
                                      f"{self.max_speed_deg_s:g} deg/s; nothing was sent")
        return float(speed)

    def check_velocity(self, velocity: float) -> float:
        """A velocity for a jog: not 0 (stop() stops) and at most the limit either way."""
        if not (_is_number(velocity) and 0 < abs(velocity) <= self.max_speed_deg_s):
            raise TurntableLimitError(f"{self.name}: velocity {velocity} deg/s: give a velocity other than 0 "
                                      f"and at most {self.max_speed_deg_s:g} deg/s either way (stop() stops); "
                                      f"nothing was sent")
        return float(velocity)

    # ------------------------------------------------------------------ interface
    name = "turntable"

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        """Whatever ended the block, the turntable is told to stop, and the log says so."""
        try:
            self.stopped_on_exit = self.stop_safely()
        finally:
            self.close()

    stopped_on_exit = False
    speed_presets: tuple[float, ...] | None = None  # the only speeds it turns at, if it has presets
    velocity_noise_deg_s = 0.0  # how far its velocity readings stray at a constant speed (a coarse encoder)

    @property
    def how_it_stands(self) -> str:
        """What a command or run ended by a signal says of the table, after the block's stop."""
        return STOPPED if self.stopped_on_exit else UNCONFIRMED

    def stop_safely(self) -> bool:
        """stop(), or quick_stop() if that fails; never raises. True if the table is known to stand
        still: stop() confirmed it, or, after a stop that failed, the table was seen standing still
        within STILL_CHECK_S (a drive that lost our heartbeat stops itself, and a link that comes
        back shows it: a host deaf for a second on a busy machine is not a table turning on)."""
        try:
            self.stop()
            return True
        except Exception as err:  # noqa: BLE001 - a failed stop must not hide why we are stopping
            try:  # first, then the log line (a console nobody reads can block it)
                self.quick_stop()
                quick_error = None
            except Exception as err2:  # noqa: BLE001
                quick_error = err2
            try:
                still = self.seen_standing_still(STILL_CHECK_S)
            except Exception as err3:  # noqa: BLE001 - never raises: not seen, then
                still, err = False, f"{err}; standstill not seen: {err3}"
            if still:
                self.log.warning("turntable stop not confirmed by the drive, but the table is seen standing still",
                                 drive=self.name, stop_error=str(err), fault=self._fault_or_none(),
                                 quick_stop="sent" if quick_error is None else f"failed: {quick_error}")
                return True
            if quick_error is not None:
                self.log.critical("turntable could not be stopped: stop it by hand", drive=self.name,
                                  error=str(quick_error), stop_error=str(err), protection=self.protection)
            else:
                self.log.error("turntable stop failed; quick stop sent", drive=self.name, error=str(err))
            return False

    def _fault_or_none(self) -> str | None:
        try:
            return self.fault()
        except Exception as exc:  # noqa: BLE001 - for a log line only
            return f"not known ({exc})"

    def seen_standing_still(self, timeout_s: float) -> bool:
        """Whether fresh readings show the table standing still within timeout_s, whatever the
        state of the link's supervision; False where the driver cannot see it apart from stop()."""
        return False

    #: what stops the table if this host dies; docs/turntable.md says the same
    protection = "none: the controller keeps its last command if the host dies"

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def move_to(self, angle_deg: float, speed_deg_s: float | None = None) -> None: ...

    @abstractmethod
    def run(self, velocity_deg_s: float) -> None: ...

    @abstractmethod
    def stop(self) -> None: ...

    @abstractmethod
    def quick_stop(self) -> None: ...

    @abstractmethod
    def set_position(self, angle_deg: float = 0.0) -> None:
        """Relabel (zero) the current position without moving."""

    @abstractmethod
    def status(self) -> TurntableStatus: ...

    @abstractmethod
    def fault(self) -> str | None: ...
