"""Benchmark of the turntable position stream (issue 5, section 5), against `rishw emulate`.

For the CiA 402 drive (python-can slcan on a pty, TPDOs on a 100 Hz SYNC) and the ASCII
positioner (polled `CP?` at 9600 baud):
- stream rate;
- latency from the drive's sampling instant to the host having the sample, and the error of
  the sample's timestamp against the true sampling instant, side by side with the baseline of
  stamping each sample on arrival;
- the velocity measured from the stream at 10 deg/s (slope of a line through the constant-
  velocity part), with our timestamps and with arrival times.
The emulated drive's clock is CLOCK_MONOTONIC in microseconds (offset 0), so the true sampling
instant of a CAN sample is its 0x2100 value. Run: python scripts/bench/bench_turntable.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from emulator_process import emulator  # noqa: E402

from rishw import cia402 as p  # noqa: E402
from rishw.drivers.turntable.ascii_positioner import AsciiPositioner  # noqa: E402
from rishw.drivers.turntable.cia402 import Cia402Turntable  # noqa: E402


def constant_part(samples, speed):
    t = np.array([s.t_ns for s in samples]) / 1e9
    a = np.array([s.angle_deg for s in samples])
    r = np.array([s.received_ns for s in samples]) / 1e9
    v = np.gradient(a, t)
    keep = np.abs(v - speed) < 0.5 * speed
    keep[: len(keep) // 5] = False  # skip the ramp
    return t[keep], r[keep], a[keep]


def report(name, samples, speed, true_sample_ns=None):
    t = np.array([s.t_ns for s in samples])
    rate = (len(t) - 1) / ((t[-1] - t[0]) / 1e9)
    print(f"{name}: {rate:6.1f} samples/s")
    if true_sample_ns is not None:
        true = np.array(true_sample_ns)
        received = np.array([s.received_ns for s in samples])
        latency = (received - true) / 1e3
        ours = np.abs(t - true) / 1e3
        arrival = np.abs(received - true) / 1e3
        print(f"  latency sampling -> host: median {np.median(latency):7.0f} us, p99 {np.percentile(latency, 99):7.0f} us")
        print(f"  timestamp error, ours (drive clock): median {np.median(ours):6.0f} us, p99 "
              f"{np.percentile(ours, 99):6.0f} us; baseline (arrival): median {np.median(arrival):6.0f} us, "
              f"p99 {np.percentile(arrival, 99):6.0f} us; p99 ratio {np.percentile(arrival, 99) / np.percentile(ours, 99):.1f}x")
    tc, rc, ac = constant_part(samples, speed)
    slope_ours = np.polyfit(tc, ac, 1)[0]
    slope_arrival = np.polyfit(rc, ac, 1)[0]
    resid = ac - np.polyval(np.polyfit(tc, ac, 1), tc)
    print(f"  velocity at {speed:g} deg/s: ours {slope_ours:.4f} deg/s (error {slope_ours - speed:+.4f}), "
          f"arrival-stamped {slope_arrival:.4f} (error {slope_arrival - speed:+.4f}); "
          f"rms position residual {np.sqrt(np.mean(resid ** 2)) * 1e3:.2f} mdeg")


def main() -> None:
    with emulator() as (ep, _):
        can = ep["turntable_can"]
        with Cia402Turntable(can["channel"], node_id=can["node_id"], counts_per_deg=can["counts_per_deg"]) as tt:
            raw = []
            tt.node.tpdo[1].add_callback(lambda m: raw.append(m[p.SAMPLE_TIME_US].raw))
            samples = []
            tt.add_listener(samples.append)
            tt.run(10.0)
            tt.wait_for(lambda s: s.angle_deg > 30.0, timeout=10)
            tt.stop()
            tt.remove_listener(samples.append)
            n = min(len(raw), len(samples))
            samples, raw = samples[-n:], raw[-n:]
            true = []
            for s, us in zip(samples, raw):  # unwrap the 32-bit microsecond clock against arrival
                base = (s.received_ns // 1000) - ((s.received_ns // 1000) % 2**32)
                t = (base + us) * 1000
                true.append(t if t <= s.received_ns else t - 2**32 * 1000)
            report("CiA 402 over slcan, TPDO on SYNC", samples, 10.0, true)
            tt.wait_until_stopped(10)
        with AsciiPositioner(ep["turntable_serial"]) as tt:
            samples = []
            tt.add_listener(samples.append)
            tt.run(10.0)
            tt.wait_for(lambda s: s.angle_deg > 60.0, timeout=10)
            tt.stop()
            tt.remove_listener(samples.append)
            report("ASCII positioner at 9600 baud, polled CP?", samples, 10.0)


if __name__ == "__main__":
    main()
