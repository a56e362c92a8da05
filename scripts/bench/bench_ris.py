"""Benchmark of the RIS link (issue 4, section 6), against the emulated chamber in its own process.

1. Frames per second the driver sustains (stop-and-wait WRITE_ROW + latch, each waiting for its
   ACK) at 115200 and 1000000 baud, as a ratio to the wire limit: baud / (10 x (request + ACK bytes)).
2. Write-to-ACK time, median and p99, against the wire time of request + ACK.
3. Scheduled latches on the device clock (SCHEDULE at a host instant converted with the clock fit)
   against the host clock, the emulated crystal drifting by 50 ppm, after 20 s of clock history
   and with 20 TIME round trips a second from then on, over --duration seconds
   (60 by default), over the controller's socket:// endpoint, as a run uses it (the pty's
   delivery is a kernel worker that adds ~0.5 ms, which no real link does); side by side with the baseline of host-timed latches, the best a host can do
   in this process (sleep to 1 ms before the deadline less the frame's wire time and the
   controller's processing delay, spin the rest, write WRITE_ROW + latch). Errors are actual latch instants
   (the emulator's record on the shared CLOCK_MONOTONIC) minus targets. A timed latch takes effect
   at its device time, as the MCU's timer compare strobes it (PROTOCOL.md), so the device-timed
   error is the clock fit's; how late the emulator's loop got round to it is printed apart.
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


SYNC_FIRST_S = 20.0
SPIN_S = 0.001  # as the step process: sleep to this much before the write, spin the rest


def latch_accuracy(duration_s: float, drift_ppm: float = 50.0, period_s: float = 0.1) -> None:
    with emulator("--drift-ppm", str(drift_ppm)) as (ep, _), RisController(ep["ris_tcp"]) as ris, \
            BackdoorClient(ep["backdoor"]) as backdoor:
        deadline = time.monotonic() + SYNC_FIRST_S  # clock history first: a session must have 20 s of it
        while time.monotonic() < deadline:
            fit = ris.sync_clock(2)
            time.sleep(period_s)
        rows = [np.zeros(16, dtype=np.uint8), np.ones(16, dtype=np.uint8)]
        frame = fp.encode(fp.WriteRow(row=1, data=fp.pack_row(rows[0], 1), latch=True, seq=0x1234))
        # the baseline writes early by the frame's wire time and the controller's processing, as
        # host timing does: the best a host can do is the latch, not the write, on the deadline
        lead_ns = int(len(frame) * 10e9 / ris.baudrate + ep["ris_processing_delay_s"] * 1e9)
        targets_dev, targets_host_timed, requested_us = [], [], []
        start = time.monotonic_ns()
        end = start + int(duration_s * 1e9)
        i = 0
        while True:
            now = time.monotonic_ns()
            if now >= end:
                break
            fit = ris.sync_clock(2)  # keep the fit fresh: 20 TIME round trips a second, 2 % of the link
            target = now + 200_000_000  # schedule 200 ms ahead
            if i % 2 == 0:
                requested_us.append(int(round(fit.device_us(target))))
                ris.schedule(requested_us[-1], {0: rows[(i // 2) % 2]})
                targets_dev.append(target)
            else:  # baseline: the host sleeps to 1 ms before the write instant, spins the rest, writes
                write_at = target - lead_ns
                time.sleep(max(0.0, (write_at - time.monotonic_ns()) / 1e9 - SPIN_S))
                while time.monotonic_ns() < write_at:
                    pass
                ris.write_row(1, rows[(i // 2) % 2], latch=True)
                targets_host_timed.append(target)
            i += 1
            time.sleep(max(0.0, period_s - (time.monotonic_ns() - now) / 1e9))
        time.sleep(0.3)
        log = backdoor.call("latches")["latches"]
        timed = [e for e in log if e["source"] == "schedule"][:len(requested_us)]
        late = np.array([e["device_us"] for e in timed]) - requested_us  # > 0 only if the World was seen past it
        run_late = np.array([e["run_late_ns"] for e in timed]) / 1e3
        host = [e["host_ns"] for e in log if e["source"] == "write_row"]
        err_dev = (np.array([e["host_ns"] for e in timed]) - np.array(targets_dev[:len(timed)])) / 1e3
        err_host = (np.array(host[:len(targets_host_timed)]) - np.array(targets_host_timed)) / 1e3
        print(f"scheduled latches over {duration_s:g} s, crystal drift {drift_ppm:g} ppm "
              f"(fit: {fit.drift_ppm:+.1f} ppm, mean delay above the floor {fit.delay_us:.1f} us):")
        for name, err in (("device-timed (SCHEDULE)", err_dev), ("host-timed (sleep+spin)", err_host)):
            print(f"  {name:24s} n={len(err):4d}  median {np.median(err):+8.1f} us  p99 |err| "
                  f"{np.percentile(np.abs(err), 99):8.1f} us  max |err| {np.abs(err).max():8.1f} us")
        print(f"  the device-timed error is the clock fit's: the emulated timer compare strobed {len(late) - np.count_nonzero(late)}"
              f" of {len(late)} at their device time (the others after a measurement had seen the surface); the "
              f"emulator's loop got to them late by median {np.median(run_late):.1f} us, p99 "
              f"{np.percentile(run_late, 99):.1f} us, max {run_late.max():.1f} us, which would be the error of a "
              f"firmware that latched from its main loop as late as this emulator's")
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
