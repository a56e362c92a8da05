"""A plan is data: a start table and an ordered list of steps, each with its time and full table.

Plans are what the timing layer executes and what the simulator evaluates; they serialise to
JSON (plan.json) and load back, and are validated on the way in.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rishw.errors import ConfigError


@dataclass(frozen=True)
class Move:
    """The terminal's track relative to the surface: linear in azimuth (the turntable at constant rate)."""

    from_deg: float = 0.0
    to_deg: float = 10.0
    duration_s: float = 1.0
    el_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("from_deg", "to_deg", "el_deg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and abs(value) <= 80):
                raise ConfigError(f"{name}={value!r}: must be an angle in degrees from -80 to 80")
        if not (isinstance(self.duration_s, (int, float)) and 1e-3 <= self.duration_s <= 3600):
            raise ConfigError(f"duration_s={self.duration_s!r}: must be from 0.001 to 3600 seconds")

    def az_at(self, t_s):
        """Terminal azimuth at time t (held at the ends outside the move)."""
        frac = np.clip(np.asarray(t_s, dtype=float) / self.duration_s, 0.0, 1.0)
        return self.from_deg + (self.to_deg - self.from_deg) * frac

    def to_json(self) -> dict:
        return {"from_deg": self.from_deg, "to_deg": self.to_deg, "duration_s": self.duration_s, "el_deg": self.el_deg}


@dataclass
class Step:
    t_s: float
    table: np.ndarray
    flips: np.ndarray  # (F, 2) int: (m, n) of each element whose state changes at this step
    label: str = ""
    angle_deg: float | None = None  # terminal azimuth (turntable angle) at the step

    @property
    def noop(self) -> bool:
        return len(self.flips) == 0


def flips_between(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    return np.argwhere(before != after).astype(np.int64).reshape(-1, 2)


@dataclass
class Plan:
    name: str
    start_table: np.ndarray
    steps: list[Step]
    bits: int = 1
    move: Move | None = None
    meta: dict = field(default_factory=dict)

    @classmethod
    def from_tables(cls, name: str, start_table: np.ndarray, times, tables, bits: int = 1,
                    move: Move | None = None, labels=None, meta: dict | None = None) -> "Plan":
        steps, prev = [], start_table
        for i, (t, table) in enumerate(zip(times, tables)):
            table = np.asarray(table, dtype=np.uint8)
            angle = float(move.az_at(t)) if move is not None else None
            steps.append(Step(float(t), table, flips_between(prev, table), labels[i] if labels else "", angle))
            prev = table
        plan = cls(name, np.asarray(start_table, dtype=np.uint8), steps, bits, move, dict(meta or {}))
        plan.validate()
        return plan

    # --- queries --------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.start_table.shape

    @property
    def times(self) -> np.ndarray:
        return np.array([s.t_s for s in self.steps])

    def flips_per_step(self) -> list[int]:
        return [len(s.flips) for s in self.steps]

    def tables(self) -> np.ndarray:
        """(steps + 1, rows, cols): the start table, then the table after each step."""
        return np.stack([self.start_table] + [s.table for s in self.steps])

    def step_index(self, t_s) -> np.ndarray:
        """Index of the last step applied at time t (a step applies from its own time on); -1 before."""
        return np.searchsorted(self.times, np.asarray(t_s, dtype=float), side="right") - 1

    def final_table(self) -> np.ndarray:
        return self.steps[-1].table if self.steps else self.start_table

    # --- checks ---------------------------------------------------------------------------
    def validate(self, shape: tuple[int, int] | None = None) -> "Plan":
        """Shapes agree, states in range, times strictly increasing, flips match the tables."""
        where = f"plan {self.name!r}"
        if self.bits not in (1, 2, 3):
            raise ConfigError(f"{where}: bits={self.bits!r}: must be 1, 2 or 3")
        levels = 1 << self.bits
        shape = shape or self.start_table.shape
        tables = [("start_table", self.start_table)] + [(f"step {i}", s.table) for i, s in enumerate(self.steps)]
        for what, table in tables:
            if table.shape != tuple(shape):
                raise ConfigError(f"{where}: {what} has shape {table.shape}, expected {tuple(shape)}")
            if table.size and int(table.max()) >= levels:
                raise ConfigError(f"{where}: {what} holds a state above {levels - 1} ({self.bits} bit(s))")
        times = self.times
        if len(times) and (not np.all(np.isfinite(times)) or times[0] < 0 or np.any(np.diff(times) <= 0)):
            raise ConfigError(f"{where}: step times must be finite, >= 0 and strictly increasing")
        prev = self.start_table
        for i, s in enumerate(self.steps):
            expected = flips_between(prev, s.table)
            if not np.array_equal(np.asarray(s.flips).reshape(-1, 2), expected):
                raise ConfigError(f"{where}: step {i} lists flips that do not match its table "
                                  f"({len(s.flips)} listed, {len(expected)} differ from the step before)")
            prev = s.table
        return self

    # --- JSON -----------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "plan": self.name,
            "rows": int(self.shape[0]), "cols": int(self.shape[1]), "bits": self.bits,
            "move": self.move.to_json() if self.move else None,
            "flips_per_step": self.flips_per_step(),
            **({"meta": self.meta} if self.meta else {}),
            "start_table": self.start_table.astype(int).tolist(),
            "steps": [{"t_s": s.t_s, "angle_deg": s.angle_deg, "label": s.label, "noop": s.noop,
                       "table": s.table.astype(int).tolist(), "flips": s.flips.astype(int).tolist()}
                      for s in self.steps],
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json()) + "\n")

    @classmethod
    def from_json(cls, data: dict, source: str = "plan") -> "Plan":
        try:
            start = _table(data["start_table"])
            move = Move(**data["move"]) if data.get("move") else None
            steps = [Step(float(s["t_s"]), _table(s["table"]), np.array(s.get("flips", []), dtype=np.int64).reshape(-1, 2),
                          str(s.get("label", "")), s.get("angle_deg")) for s in data["steps"]]
            plan = cls(str(data.get("plan", "custom")), start, steps, int(data.get("bits", 1)), move,
                       dict(data.get("meta", {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: is not a plan ({type(exc).__name__}: {exc}); it needs "
                              f"\"start_table\" and \"steps\" with \"t_s\" and \"table\"") from None
        return plan.validate()

    @classmethod
    def load(cls, path: str | Path) -> "Plan":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"plan file {path}: cannot be read as JSON ({exc})") from None
        return cls.from_json(data, f"plan file {path}")


def _table(rows) -> np.ndarray:
    table = np.array(rows)
    if table.ndim != 2 or not np.issubdtype(table.dtype, np.integer) or (table.size and table.min() < 0):
        raise ValueError("a table must be a rectangular list of rows of non-negative whole numbers")
    return table.astype(np.uint8)
