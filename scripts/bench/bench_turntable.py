"""Benchmark of the turntable position stream, against `rishw emulate`, measured against the
emulated drive's true sampling instants (its backdoor), not against any value the drive sends.

For the CiA 402 drive (python-can slcan on a pty, TPDOs on a 100 Hz SYNC) and the ASCII
positioner (polled `CP?` at 9600 baud):
- stream rate, and TPDOs dropped as answering no known SYNC;
- latency from the drive's sampling instant to the host having the sample;
- the error of each sample's timestamp against the true sampling instant: ours stamped from the
  SYNC it answers (standard objects only, the default), ours from a drive-side sample-time
  object (0x2100) on a drive clock with an offset and a 50 ppm drift, and two baselines in the
  same run: stamped on arrival, and arrival less the median latency (the best a host can do
  without SYNC instants); the SYNC-stamped stream again through the CAN link process, and over
  the emulated TCP bridge (the adapter's bytes read by its stamper process);
- the velocity measured from the stream at 10 deg/s.
Run: python scripts/bench/bench_turntable.py [--load] (--load: two CPU-bound processes beside it)
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from emulator_process import emulator  # noqa: E402

from rishw import cia402 as p  # noqa: E402
from rishw.drivers.turntable.ascii_positioner import AsciiPositioner  # noqa: E402
from rishw.drivers.turntable.cia402 import Cia402Turntable  # noqa: E402
from rishw.emulators.backdoor import BackdoorClient  # noqa: E402


def constant_part(samples, speed):
    t = np.array([s.t_ns for s in samples]) / 1e9
    a = np.array([s.angle_deg for s in samples])
    r = np.array([s.received_ns for s in samples]) / 1e9
    v = np.gradient(a, t)
    keep = np.abs(v - speed) < 0.5 * speed
    keep[: len(keep) // 5] = False  # skip the ramp
    return t[keep], r[keep], a[keep]


def stats(us) -> str:
    us = np.asarray(us)
    return f"median {np.median(us):6.0f} us, p99 {np.percentile(us, 99):6.0f} us, max {us.max():6.0f} us"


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
        corrected = np.abs(received - np.median(received - true) - true) / 1e3
        print(f"  latency sampling -> host: {stats(latency)}")
        print(f"  timestamp error, ours:                          {stats(ours)}")
        print(f"  baseline, stamped on arrival:                   {stats(arrival)}  (p99 {np.percentile(arrival, 99) / np.percentile(ours, 99):.1f}x ours)")
        print(f"  arrival less the true median latency (needs the truth, no rig has it): {stats(corrected)}  (p99 {np.percentile(corrected, 99) / np.percentile(ours, 99):.1f}x ours)")
    tc, rc, ac = constant_part(samples, speed)
    slope_ours = np.polyfit(tc, ac, 1)[0]
    slope_arrival = np.polyfit(rc, ac, 1)[0]
    resid = ac - np.polyval(np.polyfit(tc, ac, 1), tc)
    print(f"  velocity at {speed:g} deg/s: ours {slope_ours:.4f} deg/s (error {slope_ours - speed:+.4f}), "
          f"arrival-stamped {slope_arrival:.4f} (error {slope_arrival - speed:+.4f}); "
          f"rms position residual {np.sqrt(np.mean(resid ** 2)) * 1e3:.2f} mdeg")


def can_run(name: str, emulator_args: tuple, channel: str = "channel", **driver) -> None:
    with emulator(*emulator_args) as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        can = ep["turntable_can"]
        with Cia402Turntable(can[channel], node_id=can["node_id"], counts_per_deg=can["counts_per_deg"],
                             **driver) as tt:
            samples = []
            tt.run(10.0)
            tt.wait_for(lambda s: s.angle_deg > 2.0, timeout=10)
            tt.add_listener(samples.append)
            tt.wait_for(lambda s: s.angle_deg > 40.0, timeout=10)
            tt.remove_listener(samples.append)
            true = {counts: host_ns for _, host_ns, counts in backdoor.call("drive_samples")["samples"]}
            matched = [(s, true[round(s.angle_deg * can["counts_per_deg"])]) for s in samples
                       if round(s.angle_deg * can["counts_per_deg"]) in true]
            report(f"{name} ({len(matched)} of {len(samples)} matched to the truth, {tt.dropped_samples} dropped)",
                   [m[0] for m in matched], 10.0, [m[1] for m in matched])
            tt.stop()


def main() -> None:
    load = "--load" in sys.argv[1:]
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 if load else 0)]
    print(f"{time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, {'two CPU hogs beside it' if load else 'idle'}")
    try:
        can_run("CiA 402 over slcan, TPDO on SYNC, stamped from the SYNC it answers", ())
        can_run("CiA 402, the same through the CAN link process (can_link)", (), can_link=True)
        can_run("CiA 402, the same over the TCP bridge (socket://, as the session's emulated chamber)", (),
                channel="channel_tcp")
        with tempfile.TemporaryDirectory() as tmp:
            config = Path(tmp) / "drive.toml"
            config.write_text("[drive_emulator]\nsample_time_object = true\nclock_offset_us = 987654321\n"
                              "clock_drift_ppm = 50.0\n")
            can_run("CiA 402, stamped from the drive's 0x2100 clock (offset, +50 ppm)", ("--config", str(config)),
                    sample_time_index=p.SAMPLE_TIME_US)
        with emulator() as (ep, _), AsciiPositioner(ep["turntable_serial"]) as tt:
            samples = []
            tt.add_listener(samples.append)
            tt.run(10.0)
            tt.wait_for(lambda s: s.angle_deg > 60.0, timeout=10)
            tt.stop()
            tt.remove_listener(samples.append)
            report("ASCII positioner at 9600 baud, polled CP?", samples, 10.0)
    finally:
        for hog in hogs:
            hog.kill()


if __name__ == "__main__":
    main()
