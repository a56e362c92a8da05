"""The session spec: what one measured run does. A TOML file, or a preset shipped in the package.

Every key is checked here with the others (a plan that needs steps, angles in order, a speed > 0):
an unknown key, a wrong type or a value out of range is one ConfigError naming the key, and
nothing moves. Soft limits and the controller's table shape are checked against the chamber
when the run is prepared.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, fields
from importlib import resources
from pathlib import Path

from rishw import plans
from rishw.drivers.clock_sync import MIN_BASELINE_US
from rishw.drivers.ris import CLOCK_WINDOW_S
from rishw.errors import ConfigError

MAX_CLOCK_HISTORY_S = CLOCK_WINDOW_S - 5.0
MIN_DEVICE_CLOCK_S = MIN_BASELINE_US / 1e6  # device timing: a shorter fit has no drift (40 ppm: 40 us a second)

SYNCS = ("angle", "time")
TIMINGS = ("device", "host")
MIN_MOVE_S, MAX_MOVE_S = 0.001, 3600.0  # what a plan can be built for (rishw.plans)
PLANS_USING = {"steps": ("row-by-row", "flip-budget"), "flips": ("flip-budget",), "switch_deg": ("direct",)}


@dataclass(frozen=True)
class SessionSpec:
    name: str = "session"
    plan: str = "row-by-row"
    from_deg: float = 0.0  # turntable angle where the plan starts (the terminal at from_deg)
    to_deg: float = 10.0
    speed_deg_s: float = 10.0
    steps: int = 16  # row-by-row and flip-budget
    flips: int = 16  # flip-budget: most elements flipped in one step
    switch_deg: float | None = None  # direct: the switch angle (default: the middle of the move)
    sync: str = "angle"
    timing: str | None = None  # device where the controller's INFO reports the timed latch queue, else host
    preroll_deg: float = 5.0  # run-up before from_deg, so the table is at constant velocity there
    postroll_deg: float = 1.0  # run-down past to_deg, still measured
    clock_history_s: float = 20.0  # device timing waits for this much clock fit history
    aperture_s: float = 0.5e-3  # power meter reading (FAST)

    def __post_init__(self) -> None:
        def number(key, lo=-math.inf, hi=math.inf, positive=False):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"session {key} = {value!r}: must be a number")
            if (positive and value <= 0) or not lo <= value <= hi:
                bound = "> 0" if positive else f"from {lo:g} to {hi:g}"
                raise ConfigError(f"session {key} = {value!r}: must be {bound}")

        name = self.name
        if not isinstance(name, str) or not name or any(c in "/\\" or not c.isprintable() for c in name):
            raise ConfigError(f"session name = {self.name!r}: give a name (in quotes) of printable characters, "
                              f"without slashes (it names the run's folder)")
        if self.plan not in plans.NAMES:
            raise ConfigError(f"session plan = {self.plan!r}: must be one of {', '.join(plans.NAMES)}")
        if self.sync not in SYNCS:
            raise ConfigError(f"session sync = {self.sync!r}: must be one of {', '.join(SYNCS)}")
        if self.timing is not None and self.timing not in TIMINGS:
            raise ConfigError(f"session timing = {self.timing!r}: must be one of {', '.join(TIMINGS)}")
        for key in ("from_deg", "to_deg"):
            number(key, -360, 360)
        number("speed_deg_s", positive=True)
        number("preroll_deg", 0, 90)
        if self.preroll_deg == 0:
            raise ConfigError("session preroll_deg = 0: give a run-up (> 0 deg, default 5), so the table turns at "
                              "constant speed when it reaches from_deg")
        number("postroll_deg", 0, 90)
        number("clock_history_s", 0, MAX_CLOCK_HISTORY_S)  # the fit keeps 60 s: more is never reached
        if self.timing == "device" and self.clock_history_s < MIN_DEVICE_CLOCK_S:  # booked in the device's clock
            raise ConfigError(f"session clock_history_s = {self.clock_history_s:g}: device timing books in the "
                              f"controller's clock, whose fit needs {MIN_DEVICE_CLOCK_S:g} s of history at least "
                              f"to know its drift (the default 20 s for the 50 us target); give more, or timing = "
                              f"\"host\"; nothing moved")
        number("aperture_s", 1e-4, 1.0)
        for key in ("steps", "flips"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 10_000:
                raise ConfigError(f"session {key} = {value!r}: must be a whole number from 1 to 10000")
        if self.to_deg <= self.from_deg:
            raise ConfigError(f"session to_deg = {self.to_deg!r}: must be above from_deg = {self.from_deg!r} "
                              f"(the table turns toward positive angles)")
        if not MIN_MOVE_S <= self.duration_s <= MAX_MOVE_S:
            raise ConfigError(f"session speed_deg_s = {self.speed_deg_s!r}: the move from {self.from_deg:g} to "
                              f"{self.to_deg:g} deg would take {self.duration_s:.3g} s; give a speed for "
                              f"{MIN_MOVE_S:g} to {MAX_MOVE_S:g} s")
        if self.switch_deg is not None:
            number("switch_deg", self.from_deg, self.to_deg)
            if self.plan != "direct":
                raise ConfigError("session switch_deg: only the direct plan has one switch; "
                                  "remove it or use plan = \"direct\"")

    @property
    def duration_s(self) -> float:
        return (self.to_deg - self.from_deg) / self.speed_deg_s

    def check_motion(self, min_deg: float, max_deg: float, max_speed_deg_s: float) -> None:
        """The whole rotation, run-up and run-down included, within a turntable's soft limits."""
        start, end = self.from_deg - self.preroll_deg, self.to_deg + self.postroll_deg
        for what, angle in (("from_deg - preroll_deg", start), ("to_deg + postroll_deg", end)):
            if not min_deg <= angle <= max_deg:
                raise ConfigError(f"session {what} = {angle:g} deg is outside the turntable's soft limits "
                                  f"{min_deg:g} .. {max_deg:g} deg; nothing moved")
        if self.speed_deg_s > max_speed_deg_s:
            raise ConfigError(f"session speed_deg_s = {self.speed_deg_s:g} is above the turntable's "
                              f"max_speed_deg_s = {max_speed_deg_s:g}; nothing moved")

    def build_plan(self, surface) -> plans.Plan:
        move = plans.Move(self.from_deg, self.to_deg, self.duration_s)
        return plans.build(self.plan, surface, move, steps=self.steps, flips=self.flips, at_deg=self.switch_deg)

    def to_json(self) -> dict:
        """What the run uses: not the keys its plan has none of (read back, they would be refused)."""
        return {k: v for k, v in asdict(self).items() if self.plan in PLANS_USING.get(k, (self.plan,))}

    def to_toml(self) -> str:
        return "".join(f"{k} = {_toml_value(v)}\n" for k, v in self.to_json().items() if v is not None)


def _toml_value(value) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def presets() -> dict[str, Path]:
    folder = resources.files("rishw.session") / "presets"
    return {Path(p.name).stem: Path(str(p)) for p in folder.iterdir() if p.name.endswith(".toml")}


def from_dict(data: dict, source: str) -> SessionSpec:
    known = {f.name for f in fields(SessionSpec)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown key {unknown[0]!r}; allowed: {', '.join(sorted(known))}")
    plan = data.get("plan", SessionSpec.plan)
    for key in ("steps", "flips"):  # (switch_deg: __post_init__ says why)
        users = PLANS_USING[key]
        if key in data and plan in plans.NAMES and plan not in users:
            raise ConfigError(f"{source}: {key} = {data[key]!r}: the {plan} plan has none (only "
                              f"{' and '.join(users)}); remove it")
    try:
        return SessionSpec(**data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load(what: str) -> SessionSpec:
    """A TOML file's path, or a preset's name (`rishw run --list`)."""
    path = Path(what)
    if not path.exists():
        found = presets().get(what)
        if found is None:
            raise ConfigError(f"session {what!r}: no such file and no such preset; presets: "
                              f"{', '.join(sorted(presets()))}")
        path = found
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ConfigError(f"session file {path}: cannot read it ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ConfigError(f"session file {path}: not valid TOML ({exc or 'nested too deep'})") from None
    data.setdefault("name", path.stem)
    return from_dict(data, f"session file {path}")
