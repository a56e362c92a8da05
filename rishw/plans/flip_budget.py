"""Flip-budget tracking (beyond the paper): at every step re-aim the beam at where the terminal
will be in the middle of that step, changing at most K elements from the table before.

Each step is a small optimisation: starting from the previous table, pick element changes one
at a time, always the one that raises the level toward the aim point the most, until K are
used or no change helps (greedy); then try swapping each chosen change for an unchosen one
while that improves the level (a 1-exchange local search). A row of 16 elements switched at
once stays far below the count that disturbs the surface (see rishw.model.transients).
"""

from __future__ import annotations

import numpy as np

from rishw.errors import ConfigError
from rishw.model import Surface, direction
from rishw.model.synthesis import step_rad
from rishw.plans.plan import Move, Plan


def improve_table(steering: np.ndarray, table: np.ndarray, bits: int, budget: int) -> np.ndarray:
    """At most `budget` element changes to `table` that maximise |sum steering * exp(j phase)|."""
    levels = 1 << bits
    step = step_rad(bits)
    c = steering.ravel()
    states = table.ravel().astype(np.int64)
    phasors = np.exp(1j * step * np.arange(levels))  # (L,)
    # delta[e, s]: change of the field if element e takes state s.
    delta = c[:, None] * (phasors[None, :] - phasors[states][:, None])
    field = np.sum(c * phasors[states])
    chosen: dict[int, int] = {}
    for _ in range(budget):
        gain = np.abs(field + delta) ** 2
        gain[list(chosen)] = -np.inf
        e, s = np.unravel_index(int(np.argmax(gain)), gain.shape)
        if gain[e, s] <= abs(field) ** 2 * (1 + 1e-12):
            break
        chosen[int(e)] = int(s)
        field += delta[e, s]
    improved = True
    while improved and chosen:  # 1-exchange: replace one chosen change by a better unchosen one
        improved = False
        for e in list(chosen):
            without = field - delta[e, chosen[e]]
            gain = np.abs(without + delta) ** 2
            gain[[x for x in chosen if x != e]] = -np.inf
            gain[e, states[e]] = abs(without) ** 2  # undoing the change is allowed too
            e2, s2 = np.unravel_index(int(np.argmax(gain)), gain.shape)
            if gain[e2, s2] > abs(field) ** 2 * (1 + 1e-9) and (e2, s2) != (e, chosen[e]):
                del chosen[e]
                if s2 != states[e2]:
                    chosen[int(e2)] = int(s2)
                field = without + delta[e2, s2]
                improved = True
    out = states.copy()
    for e, s in chosen.items():
        out[e] = s
    return out.reshape(table.shape).astype(np.uint8)


def build(surface: Surface, move: Move, steps: int = 16, flips: int = 16, max_simultaneous: int | None = None,
          stagger_s: float = 0.012) -> Plan:
    """Steps at i T / steps (i = 0 .. steps-1); step i aims at the terminal at (i + 1/2) T / steps.

    max_simultaneous: if a step changes more elements than this, its changes are applied in
    groups of at most that many, `stagger_s` apart (row-major order), so that the bias rail
    recovers between groups (see rishw.model.transients); the plan then has more steps.
    """
    if not 1 <= steps <= 100_000:
        raise ConfigError(f"steps={steps}: flip-budget takes 1 to 100000 steps")
    if not 1 <= flips <= surface.geometry.rows * surface.geometry.cols:
        raise ConfigError(f"flips={flips}: the flip budget K must be from 1 to the number of elements")
    bits = surface.geometry.bits
    start, _ = surface.synthesize(move.from_deg, move.el_deg)
    times = np.arange(steps) * move.duration_s / steps
    aims = move.az_at(times + move.duration_s / steps / 2)
    if max_simultaneous is not None and not 1 <= max_simultaneous:
        raise ConfigError(f"max_simultaneous={max_simultaneous}: must be at least 1")
    group = max_simultaneous or flips
    interval = move.duration_s / steps
    out_times, tables, labels, table = [], [], [], start
    for t, az in zip(times, aims):
        target = improve_table(surface.steering(direction(az, move.el_deg)), table, bits, flips)
        changed = np.argwhere(target != table)
        chunks = [changed[i:i + group] for i in range(0, len(changed), group)] or [changed]
        if (len(chunks) - 1) * stagger_s >= interval:
            raise ConfigError(f"{len(chunks)} groups of {group} flips {stagger_s:g} s apart do not fit in a step "
                              f"of {interval:g} s; raise max_simultaneous or shorten the stagger")
        for j, chunk in enumerate(chunks):
            table = table.copy()
            table[tuple(chunk.T)] = target[tuple(chunk.T)]
            out_times.append(t + j * stagger_s)
            tables.append(table)
            labels.append(f"aim {az:.3f} deg" + (f" part {j + 1}/{len(chunks)}" if len(chunks) > 1 else ""))
    return Plan.from_tables("flip-budget", start, out_times, tables, bits, move, labels,
                            {"flips": flips, "max_simultaneous": max_simultaneous})
