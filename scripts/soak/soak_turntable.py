"""Soak: the CiA 402 turntable moving back and forth for MINUTES with two CPU-bound processes
beside it (a busy 2-core host), counting false trips: a lost link on our side, or the drive's
heartbeat consumer stopping it (0x8130). A healthy host must see none.

    python scripts/soak/soak_turntable.py [--minutes 10] [--hogs 2] [--pty] [--can-link]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

from emulator_process import emulator  # noqa: E402
from rishw import logs  # noqa: E402
from rishw.drivers.turntable.cia402 import Cia402Turntable  # noqa: E402
from rishw.emulators.backdoor import BackdoorClient  # noqa: E402
from rishw.priority import raise_thread_priority  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--hogs", type=int, default=2)
    ap.add_argument("--pty", action="store_true",
                    help="the emulated CAN adapter by its pty (default: its socket:// endpoint; see docs/turntable.md)")
    ap.add_argument("--can-link", action="store_true", help="SYNC and the heartbeat from the CAN link process")
    args = ap.parse_args()
    logs.configure(level="warning")
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    raise_thread_priority(why="soak host")  # as `rishw` does for every command that drives hardware
    moves = trips = 0
    try:
        with emulator() as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
            can = ep["turntable_can"]
            channel = can["channel"] if args.pty else can["channel_tcp"]
            with Cia402Turntable(channel, node_id=can["node_id"], counts_per_deg=can["counts_per_deg"],
                                 can_link=args.can_link) as tt:
                end = time.monotonic() + args.minutes * 60
                target = 30.0
                while time.monotonic() < end:
                    try:
                        tt.move_to(target, 20)
                        tt.wait_until_stopped(10)
                        moves += 1
                        target = -target
                    except Exception as exc:  # noqa: BLE001 - a soak counts, then carries on
                        trips += 1
                        print(f"trip after {moves} moves: {exc}; drive: {backdoor.call('drive')}", flush=True)
                        try:
                            tt.reset_fault()
                        except Exception as exc2:  # noqa: BLE001
                            print(f"reset_fault failed: {exc2}", flush=True)
                            time.sleep(1)
                drive = backdoor.call("drive")
                print(f"{args.minutes:g} min, {args.hogs} CPU hogs, can_link {args.can_link}: {moves} moves, {trips} false trips, "
                      f"{tt.dropped_samples} positions dropped; host heartbeat at most "
                      f"{tt.heartbeat_max_late_ns / 1e6:.1f} ms late ({tt.cyclic_priority}), the drive heard it at most "
                      f"{drive['heartbeat_max_gap_ms']:.1f} ms apart (consumer {tt.consumer_ms} ms)")
    finally:
        for hog in hogs:
            hog.kill()
    return 1 if trips else 0


if __name__ == "__main__":
    sys.exit(main())
