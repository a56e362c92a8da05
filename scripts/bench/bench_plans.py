"""Benchmark of the flip-budget planner (issue 3, section 5).

The planner updates the field incrementally: one pick costs O(elements x states). The baseline,
timed in the same run, is the same greedy written plainly, recomputing the whole field sum for
every candidate flip (O(elements^2) a pick); it is timed on the first step(s) only and scaled to
all steps. Run: python scripts/bench/bench_plans.py
"""

from __future__ import annotations

import time

import numpy as np

from rishw import plans
from rishw.model import Geometry, Surface, direction
from rishw.plans import Move


def naive_step(surface: Surface, table: np.ndarray, az: float, budget: int) -> np.ndarray:
    steering = surface.steering(direction(az, 0.0)).ravel()
    states = table.ravel().copy()
    for _ in range(budget):
        current = abs(np.sum(steering * np.exp(1j * np.pi * states)))
        best, best_e = current, None
        for e in range(states.size):
            states[e] ^= 1
            level = abs(np.sum(steering * np.exp(1j * np.pi * states)))
            states[e] ^= 1
            if level > best:
                best, best_e = level, e
        if best_e is None:
            break
        states[best_e] ^= 1
    return states.reshape(table.shape)


def main() -> None:
    print(f"{'case':34s} {'planner':>10s} {'target':>8s} {'baseline (est.)':>16s} {'speed-up':>9s}")
    for rows, steps, flips, target in ((16, 16, 16, 0.1), (64, 64, 64, 5.0)):
        surface = Surface(Geometry(rows=rows, cols=rows))
        _ = surface.reference_power
        move = Move(0.0, 10.0, 1.0)
        t0 = time.perf_counter()
        plans.build("flip-budget", surface, move, steps=steps, flips=flips)
        fast = time.perf_counter() - t0
        start = surface.synthesize(0.0)[0]
        sample_steps = 2 if rows <= 16 else 1
        budget = flips if rows <= 16 else 4  # the baseline's cost per pick is the same for every pick
        t0 = time.perf_counter()
        table = start
        for i in range(sample_steps):
            table = naive_step(surface, table, float(move.az_at((i + 0.5) / steps)), budget)
        naive = (time.perf_counter() - t0) / sample_steps * steps * flips / budget
        verdict = "ok" if fast <= target else "SLOW"
        print(f"{rows} x {rows}, {steps} steps, K = {flips:<3d}        {fast * 1e3:8.1f}ms {target * 1e3:6.0f}ms "
              f"{naive:15.1f}s {naive / fast:8.0f}x  {verdict}")


if __name__ == "__main__":
    main()
