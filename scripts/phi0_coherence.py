"""How much the target table's phi0 matters for row-by-row switching (docs/plans.md).

Runs the 0 -> 10 deg row-by-row move with the coherent phi0 and with every fixed phi0 on a grid,
and prints the worst steady level along the move for each.
Run: python scripts/phi0_coherence.py
"""

import numpy as np

from rishw import plans, simulate
from rishw.model import Surface
from rishw.model.transients import TransientModel
from rishw.plans import Move, Plan


def worst(surface, plan):
    return float(simulate.run(surface, plan, 1e-3, TransientModel(enabled=False)).steady_db.min())


def main() -> None:
    surface = Surface()
    move = Move(0.0, 10.0, 1.0)
    coherent = plans.build("row-by-row", surface, move)
    print(f"coherent phi0:          worst level {worst(surface, coherent):7.2f} dB")
    print(f"phi0 best for 10 deg:   worst level "
          f"{worst(surface, with_target(coherent, surface.synthesize(10.0)[0])):7.2f} dB")
    levels = []
    for phi0 in np.linspace(0, 2 * np.pi, 36, endpoint=False):
        levels.append(worst(surface, with_target(coherent, surface.synthesize(10.0, phi0=phi0)[0])))
    print(f"fixed phi0 (36 values): worst level from {min(levels):7.2f} to {max(levels):6.2f} dB, "
          f"median {np.median(levels):6.2f} dB")


def with_target(plan: Plan, target: np.ndarray) -> Plan:
    """The same row order and times, toward another target table."""
    tables, table = [], plan.start_table.copy()
    for step in plan.steps:
        rows = sorted({int(r) for r in step.label.removeprefix("row ").split(",")})
        table = table.copy()
        table[rows] = target[rows]
        tables.append(table)
    return Plan.from_tables(plan.name, plan.start_table, plan.times, tables, plan.bits, plan.move)


if __name__ == "__main__":
    main()
