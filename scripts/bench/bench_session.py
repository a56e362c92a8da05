"""The measured run's timing, judged by the emulator's truth: STEPS steps at PERIOD apart while
the turntable turns, in device timing, in host timing (step processes on two CPUs, as a run
has them, and on one), and a naive `time.sleep(PERIOD)` loop (the baseline, in the same run,
against the same truth), idle or with two CPU hogs (--load).

For each: the host lateness (deadline -> write; host timing and the baseline), the latch error
(the emulator's true latch instant against the instant the step was sent for: booked, or
handed to the step processes; the baseline's t0 + t_k) and the angle error (the emulator's true
turntable angle at the true latch against theta_k: what also shows a step sent late), p50 / p99
/ max of absolute values, the steps late, the drift of the last step, and the level readings
lost. The RIS link at 921600 baud (--baud), the turntable with its CAN link process
(`can_link = true`).

    python scripts/bench/bench_session.py [--steps 2000] [--period 0.005] [--load] [--baud 921600]
        [--timing device|host|host-1cpu]
"""

from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

from emulator_process import emulator  # noqa: E402
from toggling_plan import toggling_plan  # noqa: E402
from rishw import config, logs  # noqa: E402
from rishw.emulators.backdoor import BackdoorClient  # noqa: E402
from rishw.priority import raise_thread_priority  # noqa: E402
from rishw.session import SessionSpec, connect, run, sections_from_endpoints  # noqa: E402
from rishw.session.angle_fit import AngleFit  # noqa: E402


MODES = {"device": "device", "host": "host", "host-1cpu": "host"}  # mode -> the session's timing


def chamber_sections(ep: dict, mode: str = "device") -> dict:
    """The emulated chamber's config, the turntable with its CAN link process (docs/turntable.md);
    host-1cpu: one step process, on the CPU a run's second one takes (host_timing.step_cpus)."""
    sections = sections_from_endpoints(ep)
    sections["turntable"]["can_link"] = True
    if mode == "host-1cpu":
        sections["ris"]["step_cpus"] = [max(os.sched_getaffinity(0))]
    return sections


def stats(values) -> str:
    v = np.abs(np.asarray(values, dtype=float))
    return f"p50 {np.percentile(v, 50):9.1f}  p99 {np.percentile(v, 99):9.1f}  max {v.max():9.1f}"


def judged(name: str, backdoor, before: int, source: str, planned_ns, theta, write_late_us=None, seqs=None,
           cpu_lost_us=None) -> dict:
    """The true latches of the steps: by each step's seq where known (not the start table's
    write; overdue steps booked together share one latch), else the last ones of the source."""
    latches = [e for e in backdoor.call("latches", since=before)["latches"] if e["source"] == source]
    if seqs is None:
        true_ns = np.array([e["host_ns"] for e in latches[-len(planned_ns):]])
    else:
        by_seq = {e["seq"]: e["host_ns"] for e in latches}
        true_ns = np.array([by_seq[q] for q in seqs if q in by_seq])
    n = len(true_ns)
    angles = backdoor.call("angles", times_ns=true_ns.tolist())["angles_deg"]
    latch_us = (true_ns - np.asarray(planned_ns[:n])) / 1e3
    angle_mdeg = (np.array(angles, dtype=float) - np.asarray(theta[:n])) * 1e3
    print(f"  {name:22s} n={n:5d} of {len(planned_ns)}")
    if write_late_us is not None:
        print(f"    host lateness us   {stats(write_late_us)}")
        # what of it the host took from the step process (not running between wake-up and write)
        print(f"    of it CPU lost us  {stats(cpu_lost_us)}")
    print(f"    latch error us     {stats(latch_us)}   last step {latch_us[-1]:+.1f} us")
    print(f"    angle error mdeg   {stats(angle_mdeg)}")
    worst = np.argsort(-np.abs(angle_mdeg))[:3]
    print("    worst angle steps  " + ", ".join(f"#{i} {angle_mdeg[i]:+.1f} mdeg (latch {latch_us[i]:+.1f} us)"
                                            for i in worst))
    result = {"latch_p99_us": float(np.percentile(np.abs(latch_us), 99)),
              "angle_p99_mdeg": float(np.percentile(np.abs(angle_mdeg), 99))}
    if write_late_us is not None:
        result |= {"late_p99_us": float(np.percentile(np.abs(write_late_us), 99)),
                   "late_max_us": float(np.max(np.abs(write_late_us)))}
    return result


def naive_baseline(inst, backdoor, plan, spec) -> dict:
    """Sleep PERIOD, write the next step, from the instant the table crosses the start angle."""
    tt, ris = inst.turntable, inst.ris
    fit = AngleFit(spec.speed_deg_s)
    tt.add_listener(fit.add)
    try:
        with inst.keeper.port_lock:
            ris.write_table(plan.start_table)
        tt.move_to(spec.from_deg - spec.preroll_deg, tt.max_speed_deg_s)
        tt.wait_until_stopped(60)
        tt.run(spec.speed_deg_s)
        tt.wait_for(lambda s: s.angle_deg >= spec.from_deg, 30)
        line = fit.line()
        t0 = line.time_at(spec.from_deg)
        period = plan.steps[1].t_s - plan.steps[0].t_s
        before = backdoor.call("latches")["count"]
        previous = plan.start_table
        time.sleep(plan.steps[0].t_s)
        with inst.keeper.port_lock:
            for step in plan.steps:
                m = int(np.flatnonzero((step.table != previous).any(axis=1))[0])
                ris.write_row(m, step.table[m], latch=True)
                previous = step.table
                time.sleep(period)
        tt.stop()
        tt.wait_until_stopped(60)
    finally:
        tt.remove_listener(fit.add)
    planned = [t0 + int(s.t_s * 1e9) for s in plan.steps]
    return judged("naive sleep loop", backdoor, before, "write_row", planned, [s.angle_deg for s in plan.steps])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--period", type=float, default=0.005, help="seconds between steps (the paper: 0.0625)")
    ap.add_argument("--speed", type=float, default=None, help="deg/s (default: the steps span 100 deg)")
    ap.add_argument("--load", action="store_true", help="two CPU-bound processes beside it")
    ap.add_argument("--baud", type=int, default=921600)
    ap.add_argument("--timing", choices=tuple(MODES), action="append",
                    help="only this timing (repeatable; default all three)")
    args = ap.parse_args()
    logs.configure(level="warning")
    speed = args.speed or 100.0 / (args.steps * args.period)
    start = -50.0
    cfg = config.load(None)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 if args.load else 0)]
    raise_thread_priority(why="bench host")
    print(f"{args.steps} steps {args.period * 1e3:g} ms apart at {speed:.3g} deg/s, RIS link {args.baud} baud, "
          f"{'two CPU hogs beside it' if args.load else 'idle'}; errors against the emulator's truth")
    results = {}
    try:
        with emulator("--baud", str(args.baud)) as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor, \
                connect(chamber_sections(ep)) as inst, tempfile.TemporaryDirectory() as runs:
            plan = toggling_plan(cfg.surface, args.steps, args.period, speed, start)
            for mode in args.timing or tuple(MODES):
                timing = MODES[mode]
                spec = SessionSpec(name=f"bench-{mode}", plan="row-by-row", from_deg=start,
                                   to_deg=plan.move.to_deg, speed_deg_s=speed, timing=timing)
                before = backdoor.call("latches")["count"]
                result = run(spec, cfg, inst, Path(runs), chamber_sections(ep, mode), plan=plan)
                steps = result.summary["steps_detail"]
                late = [s["lateness_us"] for s in steps if s.get("lateness_us") is not None] if timing == "host" else None
                lost = [s["cpu_lost_us"] for s in steps if s.get("cpu_lost_us") is not None] if timing == "host" else None
                results[mode] = judged(f"{mode} timing", backdoor, before,
                                         "schedule" if timing == "device" else "write_rows",
                                         [s["scheduled_ns"] for s in steps], [s["angle_deg"] for s in steps], late,
                                         [s["seq"] for s in steps], lost)
                if timing == "host":  # why the latest writes were late (docs/session.md)
                    worst = sorted((s for s in steps if "lateness_us" in s), key=lambda s: -s["lateness_us"])[:3]
                    print("    latest writes      " + ", ".join(
                        f"#{s['index']} {s['lateness_us']:.0f} us (handed over {s['handover_lead_us'] / 1e3:.0f} ms "
                        f"ahead, CPU {s['write_cpu']} woke {s['woke_late_us']:.0f} late, lost {s['cpu_lost_us']:.0f}, "
                        f"stolen {s['stolen_us']:.0f})"
                        for s in worst))
                    cpus = collections.Counter(s["write_cpu"] for s in steps)
                    print("    written by         " + ", ".join(f"CPU {c}: {n}" for c, n in sorted(cpus.items()))
                          + f"; taken over from the other {sum(1 for s in steps if s['took_over'])}")
                print(f"    late steps {result.summary['late_steps']}, rebooked or resent "
                      f"{sum(s.get('reschedules', 0) for s in steps)}; level readings lost "
                      f"{result.summary['lost_samples']} of {result.summary['samples']}; ended {result.summary['ended']}")
            results["naive"] = naive_baseline(inst, backdoor, plan, spec)
    finally:
        for hog in hogs:
            hog.kill()
    base = results["naive"]
    for mode in args.timing or tuple(MODES):
        r = results[mode]
        print(f"  {mode} timing vs the naive loop: latch error p99 {base['latch_p99_us'] / r['latch_p99_us']:.0f}x "
              f"smaller, angle error p99 {base['angle_p99_mdeg'] / r['angle_p99_mdeg']:.0f}x smaller")
    if "host" in results and "host-1cpu" in results:
        one, two = results["host-1cpu"], results["host"]
        print(f"  host timing on two CPUs vs one: lateness p99 {one['late_p99_us'] / two['late_p99_us']:.2f}x, "
              f"max {one['late_max_us'] / two['late_max_us']:.2f}x smaller")


if __name__ == "__main__":
    main()
