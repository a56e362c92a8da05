"""Benchmark of eq. 2 (issue 2, section 5): vectorised field against a per-element Python loop.

Prints each case's time, its target, and the speed-up over the plain loop measured in the
same run. The loop is timed on a subset of the directions (it is far too slow for the whole
case) and scaled linearly, which is exact for a loop whose cost is the same per direction.
Run: python scripts/bench/bench_model.py
"""

from __future__ import annotations

import resource
import time

import numpy as np

from rishw.model import Surface, direction


def loop_field(surface: Surface, table: np.ndarray, u: np.ndarray) -> complex:
    g = surface.geometry
    pos = g.positions().tolist()
    amp = surface.feed.amplitude.tolist()
    init = surface.feed.phase_rad.tolist()
    k = g.k
    total = 0j
    for m in range(g.rows):
        for n in range(g.cols):
            x, y, _ = pos[m][n]
            phase = init[m][n] + np.pi * int(table[m][n]) + k * (x * u[0] + y * u[1])
            total += amp[m][n] * complex(np.cos(phase), np.sin(phase))
    return total * max(u[2], 0.0) ** surface.element_q


def best_of(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    s = Surface()
    _ = s.reference_power
    rng = np.random.default_rng(0)
    cut = direction(np.linspace(-90, 90, 1801), 0.0)
    az, el = np.meshgrid(np.linspace(-90, 90, 361), np.linspace(-90, 90, 181), indexing="ij")
    grid = direction(az, el).reshape(-1, 3)
    traj = direction(np.linspace(0, 10, 1000), 0.0)
    tables17 = rng.integers(0, 2, size=(17, 16, 16))
    tables1000 = rng.integers(0, 2, size=(1000, 16, 16))
    cases = [
        ("1801-point cut, 17 tables", 0.020, lambda: s.field(tables17, cut), 17 * 1801, tables17[0], cut),
        ("361 x 181 grid, 1 table", 0.200, lambda: s.field(tables17[0], grid), grid.shape[0], tables17[0], grid),
        ("1000-point trajectory, 1000 tables", 1.000, lambda: s.field(tables1000, traj), 1000 * 1000,
         tables1000[0], traj),
    ]
    print(f"{'case':38s} {'vectorised':>12s} {'target':>8s} {'loop (est.)':>12s} {'speed-up':>10s}")
    for name, target, fn, evaluations, table, u in cases:
        fast = best_of(fn)
        sample = u[:: max(1, len(u) // 50)][:50]
        t0 = time.perf_counter()
        for v in sample:
            loop_field(s, table, v)
        per_eval = (time.perf_counter() - t0) / len(sample)
        loop = per_eval * evaluations
        verdict = "ok" if fast <= target else "SLOW"
        print(f"{name:38s} {fast * 1e3:10.1f}ms {target * 1e3:6.0f}ms {loop:11.1f}s {loop / fast:9.0f}x  {verdict}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory: {peak_mb:.0f} MB (target: a few hundred MB)")


if __name__ == "__main__":
    main()
