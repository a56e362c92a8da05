"""A plan of many short steps for timing tests and the benchmark: each flips one row."""

from __future__ import annotations

import numpy as np

from rishw import plans


def toggling_plan(surface, steps: int, period_s: float, speed: float, start_deg: float) -> plans.Plan:
    """STEPS steps, each flipping one row (row k % rows) between two tables, PERIOD apart."""
    a, _ = surface.synthesize(0.0)
    b = 1 - a
    duration = steps * period_s
    move = plans.Move(start_deg, start_deg + speed * duration, duration)
    tables, table = [], a.copy()
    for k in range(steps):
        m = k % a.shape[0]
        table = table.copy()
        table[m] = b[m] if np.array_equal(table[m], a[m]) else a[m]
        tables.append(table)
    return plans.Plan.from_tables("toggle", a, (np.arange(steps) + 0.5) * period_s, tables, 1, move)
