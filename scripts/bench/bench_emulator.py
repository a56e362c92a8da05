"""Benchmark of the emulated chamber's truth over a long run (issue 11, section 6).

Latches go into the World at the RIS link's frame rate (a 12-byte LATCH at 3 Mbaud, 10 bits a
byte: one every 40 us, each switching a row), in emulated time, for --minutes (default 10);
at checkpoints it times a 200-reading FAST burst of the emulated power meter over the latest
0.1 s (the switches inside included) and reads the process's resident memory. The baseline is
the same burst on the fresh World at the start of the same run: as fast at the end as at the
start, and as small, is the target.
Run: python scripts/bench/bench_emulator.py [--minutes 10]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from rishw.emulators.powermeter import PowerMeter
from rishw.emulators.world import World

SPACING_NS = 40_000
T0_NS = 10_000_000_000


def burst_ms(meter: PowerMeter, end_ns: int, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        meter.readings_dbm(end_ns - 100_000_000, 200, 0.5e-3)
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--minutes", type=float, default=10.0)
    args = parser.parse_args()
    world = World()
    meter = PowerMeter(world, noise_db=0.0)
    start = world.surface.synthesize(0.0)[0]
    tables = [start.copy() for _ in range(2)]
    tables[1][7] ^= 1
    n_total = int(args.minutes * 60e9 / SPACING_NS)
    checkpoints = sorted({int(n_total * f) for f in (0.001, 0.01, 0.1, 0.25, 0.5, 1.0)} - {0} | {4097})
    print(f"{n_total} latches, one every {SPACING_NS / 1e3:.0f} us ({args.minutes:g} min of the link at its frame rate)")
    for k in range(4096):  # the first 0.16 s, then the baseline
        world.apply(tables[k % 2], T0_NS + k * SPACING_NS)
    base_ms, base_mb = burst_ms(meter, T0_NS + 4096 * SPACING_NS), rss_mb()
    print(f"{'latches':>10} {'burst ms':>9} {'x start':>8} {'RSS MB':>8} {'x start':>8} {'kept':>7}")
    k, applying = 4096, 0.0
    for n in checkpoints:
        t = time.perf_counter()
        while k < n:
            world.apply(tables[k % 2], T0_NS + k * SPACING_NS)
            k += 1
        applying += time.perf_counter() - t
        ms, mb = burst_ms(meter, T0_NS + k * SPACING_NS), rss_mb()
        print(f"{k:>10} {ms:>9.2f} {ms / base_ms:>7.2f}x {mb:>8.1f} {mb / base_mb:>7.2f}x {len(world._state):>7}")
    print(f"a latch costs the World {applying / max(1, k - 4096) * 1e6:.1f} us (the link brings one every "
          f"{SPACING_NS / 1e3:.0f} us)")


if __name__ == "__main__":
    main()
