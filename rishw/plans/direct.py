"""Direct switching: the whole table at once, as beam trackers usually do."""

from __future__ import annotations

from rishw.errors import ConfigError
from rishw.model import Surface
from rishw.plans.plan import Move, Plan


def build(surface: Surface, move: Move, at_s: float | None = None, at_deg: float | None = None) -> Plan:
    """One step from the table for the start to the table for the end, at the midpoint of the
    move unless a time (at_s) or a terminal angle (at_deg) is given."""
    if at_deg is not None:
        lo, hi = sorted((move.from_deg, move.to_deg))
        if not lo <= at_deg <= hi or move.to_deg == move.from_deg:
            raise ConfigError(f"switch angle {at_deg} deg: must lie within the move, {lo:g} to {hi:g} deg")
        at_s = (at_deg - move.from_deg) / (move.to_deg - move.from_deg) * move.duration_s
    if at_s is None:
        at_s = move.duration_s / 2
    if not 0 <= at_s <= move.duration_s:
        raise ConfigError(f"switch time {at_s} s: must lie within the move, 0 to {move.duration_s:g} s")
    start, _ = surface.synthesize(move.from_deg, move.el_deg)
    target, _ = surface.synthesize(move.to_deg, move.el_deg)
    return Plan.from_tables("direct", start, [at_s], [target], surface.geometry.bits, move, ["whole table"])
