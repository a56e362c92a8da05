"""Benchmark of the RIS link (issue 4, section 6), against the emulated chamber in its own process.

1. Frames per second the driver sustains (stop-and-wait WRITE_ROW + latch, each waiting for its
   ACK) at 115200 and 1000000 baud, as a ratio to the wire limit: baud / (10 x (request + ACK bytes)).
2. Write-to-ACK time, median and p99, against the wire time of request + ACK.
3. Scheduled latches on the device clock (SCHEDULE at a host instant converted with the clock fit)
   against the host clock, the emulated crystal drifting by 50 ppm, over --duration seconds
   (60 by default); side by side with the baseline of host-timed latches (sleep to the deadline,
   then write WRITE_ROW + latch). Errors are actual latch instants (the emulator's record on the
   shared CLOCK_MONOTONIC) minus targets.
Run: python scripts/bench/bench_ris.py [--duration 60]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from emulator_process import emulator  # noqa: E402

import firmware_protocol as fp  # noqa: E402
from rishw.drivers.ris import RisController  # noqa: E402
from rishw.emulators.backdoor import BackdoorClient  # noqa: E402


def throughput(baud: int, frames: int = 400) -> None:
    with emulator("--baud", str(baud)) as (ep, _), RisController(ep["ris"], baud) as ris:
        row = np.zeros(16, dtype=np.uint8)
        times = []
        t_start = time.perf_counter()
        for i in range(frames):
            row[i % 16] ^= 1
            t0 = time.perf_counter()
            ris.write_row(i % 16, row, latch=True)
            times.append(time.perf_counter() - t0)
        elapsed = time.perf_counter() - t_start
        req = len(fp.encode(fp.WriteRow(row=0, data=b"\x00\x00", latch=True, seq=0x1234)))
        ack = len(fp.encode(fp.Ack(acked_type=2, t_us=1 << 40, queue_free=32, seq=0x1234)))
        wire = baud / (10 * (req + ack))
        rate = frames / elapsed
        t = np.array(times) * 1e6
        print(f"{baud:>8d} baud: {rate:7.0f} frames/s, wire limit {wire:7.0f} frames/s, ratio {rate / wire:5.2f}; "
              f"write->ACK median {np.median(t):6.0f} us, p99 {np.percentile(t, 99):6.0f} us "
              f"(wire time {(req + ack) * 10 / baud * 1e6:5.0f} us)")


def latch_accuracy(duration_s: float, drift_ppm: float = 50.0, period_s: float = 0.1) -> None:
    with emulator("--drift-ppm", str(drift_ppm)) as (ep, _), RisController(ep["ris"]) as ris, \
            BackdoorClient(ep["backdoor"]) as backdoor:
        points = []
        for _ in range(30):  # synchronise first: 3 s of TIME round trips, as a session does before it runs
            ris.sync_clock(2, fit_from=points)
            points = list(ris.clock_samples)
            time.sleep(0.1)
        fit = ris.sync_clock(2, fit_from=points)
        points = list(ris.clock_samples)
        rows = [np.zeros(16, dtype=np.uint8), np.ones(16, dtype=np.uint8)]
        targets_dev, targets_host_timed, requested_us = [], [], []
        start = time.monotonic_ns()
        end = start + int(duration_s * 1e9)
        next_sync = start
        i = 0
        while True:
            now = time.monotonic_ns()
            if now >= end:
                break
            if now >= next_sync:  # keep the fit fresh: a few samples a second, a 20 s window
                fit = ris.sync_clock(4, fit_from=[p for p in points if p[0] > now - 20e9])
                points = list(ris.clock_samples)
                next_sync = now + 1_000_000_000
            target = now + 200_000_000  # schedule 200 ms ahead
            if i % 2 == 0:
                requested_us.append(int(round(fit.device_us(target))))
                ris.schedule(requested_us[-1], {0: rows[(i // 2) % 2]})
                targets_dev.append(target)
            else:  # baseline: the host sleeps to the deadline and writes
                delay = (target - time.monotonic_ns()) / 1e9
                if delay > 0:
                    time.sleep(delay)
                ris.write_row(1, rows[(i // 2) % 2], latch=True)
                targets_host_timed.append(target)
            i += 1
            time.sleep(max(0.0, period_s - (time.monotonic_ns() - now) / 1e9))
        time.sleep(0.3)
        log = backdoor.call("latches")["latches"]
        sched = [e["host_ns"] for e in log if e["source"] == "schedule"]
        late = np.array([e["device_us"] for e in log if e["source"] == "schedule"][:len(requested_us)]) - requested_us
        host = [e["host_ns"] for e in log if e["source"] == "write_row"]
        err_dev = (np.array(sched[:len(targets_dev)]) - np.array(targets_dev)) / 1e3
        err_host = (np.array(host[:len(targets_host_timed)]) - np.array(targets_host_timed)) / 1e3
        print(f"scheduled latches over {duration_s:g} s, crystal drift {drift_ppm:g} ppm "
              f"(fit: {fit.drift_ppm:+.1f} ppm, residual {fit.residual_us:.1f} us):")
        for name, err in (("device-timed (SCHEDULE)", err_dev), ("host-timed (baseline)", err_host)):
            print(f"  {name:24s} n={len(err):4d}  median {np.median(err):+8.1f} us  p99 |err| "
                  f"{np.percentile(np.abs(err), 99):8.1f} us  max |err| {np.abs(err).max():8.1f} us")
        print(f"  of which the emulated device ran late (device clock): median {np.median(late):.1f} us, "
              f"p99 {np.percentile(late, 99):.1f} us, max {late.max()} us")
        p99_dev, p99_host = np.percentile(np.abs(err_dev), 99), np.percentile(np.abs(err_host), 99)
        print(f"  p99 ratio baseline / device-timed: {p99_host / p99_dev:.1f}x; target p99 <= 50 us: "
              f"{'ok' if p99_dev <= 50 else 'MISSED'}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=60.0)
    args = parser.parse_args()
    for baud in (115200, 1_000_000):
        throughput(baud)
    latch_accuracy(args.duration)


if __name__ == "__main__":
    main()
