"""The paper's method: replace the code table one row at a time across the move."""

from __future__ import annotations

import numpy as np

from rishw.errors import ConfigError
from rishw.model import Surface
from rishw.plans.plan import Move, Plan

ORDERS = ("top-down", "bottom-up", "centre-out")


def row_order(rows: int, order) -> list[int]:
    """Row indices in switching order: a named order or an explicit list covering every row once."""
    if isinstance(order, str):
        if order == "top-down":
            return list(range(rows))
        if order == "bottom-up":
            return list(range(rows - 1, -1, -1))
        if order in ("centre-out", "center-out"):
            return sorted(range(rows), key=lambda m: (abs(m - (rows - 1) / 2), m))
        raise ConfigError(f"row order {order!r}: must be one of {', '.join(ORDERS)} or a list of row indices")
    order = [int(m) for m in order]
    if sorted(order) != list(range(rows)):
        raise ConfigError(f"row order {order}: must name every row 0..{rows - 1} exactly once")
    return order


def build(surface: Surface, move: Move, steps: int | None = None, order="top-down") -> Plan:
    """`steps` groups of rows (default one row per step), evenly spaced: step i at (i + 1/2) T / steps,
    so that after step i the fraction of rows switched matches the fraction of the move done.

    The target table's phi0 is chosen coherent with the start table toward the middle of the move,
    so the two parts of the surface add in phase at the terminal while both are present.
    Rows that do not change keep their time slot as no-op steps.
    """
    rows = surface.geometry.rows
    steps = rows if steps is None else steps
    if not 1 <= steps <= rows:
        raise ConfigError(f"steps={steps}: row-by-row takes 1 to {rows} steps (groups of rows)")
    el = move.el_deg
    start, _ = surface.synthesize(move.from_deg, el)
    mid = (float(move.az_at(move.duration_s / 2)), el)
    target, _ = surface.synthesize(move.to_deg, el, coherent_with=start, coherent_toward=mid)
    groups = np.array_split(np.array(row_order(rows, order)), steps)
    times = (np.arange(steps) + 0.5) * move.duration_s / steps
    tables, labels, table = [], [], start.copy()
    for group in groups:
        table = table.copy()
        table[group] = target[group]
        tables.append(table)
        labels.append("row " + ",".join(str(m) for m in group))
    return Plan.from_tables("row-by-row", start, times, tables, surface.geometry.bits, move, labels,
                            {"order": order if isinstance(order, str) else list(order)})
