"""Switching plans: how a code table gets from one beam to the next while the terminal moves."""

from rishw.plans import direct, flip_budget, row_by_row
from rishw.plans.plan import Move, Plan, Step, flips_between

NAMES = ("direct", "direct-tracking", "row-by-row", "flip-budget")


def build(name: str, surface, move: Move, steps: int | None = None, flips: int = 16, order="top-down",
          at_s: float | None = None, at_deg: float | None = None, max_simultaneous: int | None = None) -> Plan:
    """Build a plan by name (the simulator's and the daemon's entry point)."""
    if name == "direct":
        return direct.build(surface, move, at_s=at_s, at_deg=at_deg)
    if name == "direct-tracking":
        return direct.build_tracking(surface, move)
    if name == "row-by-row":
        return row_by_row.build(surface, move, steps, order)
    if name == "flip-budget":
        return flip_budget.build(surface, move, 16 if steps is None else steps, flips, max_simultaneous)
    from rishw.errors import ConfigError

    raise ConfigError(f"plan {name!r}: must be one of {', '.join(NAMES)}")


__all__ = ["Move", "NAMES", "Plan", "Step", "build", "flips_between"]
