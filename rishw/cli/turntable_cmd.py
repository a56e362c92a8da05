"""`rishw turntable status|move|jog|stop`: either controller, with a live position display.

Ctrl-C while it moves stops the turntable before the command returns, and says so.
"""

from __future__ import annotations

import sys
import time

from rishw.cli.common import add_surface_flags, load_config, print_json
from rishw.drivers.turntable import TurntableError, TurntableFault
from rishw.errors import ConfigError


def register(sub) -> None:
    p = sub.add_parser("turntable", help="drive the turntable (CiA 402 on CAN, or an ASCII positioner)")
    link = p.add_mutually_exclusive_group()
    link.add_argument("--can", metavar="CHANNEL", help="CAN adapter channel (slcan: a port or socket://)")
    link.add_argument("--serial", metavar="PORT", help="ASCII positioner port or pyserial URL")
    p.add_argument("--interface", help="python-can interface (default slcan)")
    p.add_argument("--bitrate", type=int, help="CAN bit rate (default 500000)")
    p.add_argument("--node-id", type=int, help="drive node id (default 1)")
    p.add_argument("--counts-per-deg", type=float, help="encoder counts per degree at the table")
    p.add_argument("--baud", type=int, help="positioner baud rate (default 9600)")
    add_surface_flags(p)
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    a = actions.add_parser("status", help="angle, velocity, state, fault")
    a.add_argument("--json", action="store_true")
    a = actions.add_parser("move", help="go to an angle and show the position until there")
    a.add_argument("--to", type=float, required=True, metavar="DEG")
    a.add_argument("--speed", type=float, metavar="DEG/S")
    a = actions.add_parser("jog", help="turn at a constant velocity (until Ctrl-C or --for)")
    a.add_argument("--velocity", type=float, required=True, metavar="DEG/S")
    a.add_argument("--for", dest="duration", type=float, metavar="S")
    actions.add_parser("stop", help="decelerate to a stop")
    p.set_defaults(func=cmd_turntable)


def open_turntable(args, cfg, enable: bool = True):
    from rishw.drivers.turntable.ascii_positioner import AsciiPositioner
    from rishw.drivers.turntable.cia402 import Cia402Turntable

    s = cfg.section("turntable")
    limits = {k: s[k] for k in ("min_deg", "max_deg", "max_speed_deg_s") if k in s}
    for key, value in s.items():
        if key in ("min_deg", "max_deg", "max_speed_deg_s", "bitrate", "node_id", "counts_per_deg", "gear_ratio", "baud") \
                and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ConfigError(f"{cfg.sources[('turntable', key)]}: {value!r} must be a number")
    serial_port = args.serial or (s.get("port") if s.get("kind") == "serial" else None)
    can_channel = args.can or (s.get("channel") if s.get("kind", "can") == "can" else None)
    if serial_port and not args.can:
        return AsciiPositioner(serial_port, args.baud or s.get("baud", 9600), **limits)
    if can_channel:
        return Cia402Turntable(can_channel, args.interface or s.get("interface", "slcan"),
                               args.bitrate or s.get("bitrate", 500_000), args.node_id or s.get("node_id", 1),
                               args.counts_per_deg or s.get("counts_per_deg", 10_000), s.get("gear_ratio", 1.0),
                               enable=enable, **limits)
    raise ConfigError("no turntable: give --can CHANNEL or --serial PORT, or [turntable] in the config")


def _show(tt, until) -> None:
    """One line per 0.1 s (rewritten in place on a terminal) until until() is true."""
    out = sys.stdout
    tty = out.isatty()
    while not until():
        s = tt.latest()
        line = f"{s.angle_deg:9.3f} deg  {s.velocity_deg_s or 0.0:8.3f} deg/s"
        out.write(("\r" + line) if tty else line + "\n")
        out.flush()
        time.sleep(0.1)
    if tty:
        out.write("\n")


def cmd_turntable(args) -> None:
    cfg = load_config(args)
    if args.action == "status":  # read only: it neither enables nor stops a table someone else drives
        tt = open_turntable(args, cfg, enable=False)
        tt.open()
        try:
            status = tt.status()
        finally:
            tt.close()
        if args.json:
            print_json(status.to_json())
        else:
            print(f"{status.angle_deg:.3f} deg, {status.velocity_deg_s:.3f} deg/s, "
                  f"{'moving' if status.moving else 'stopped'}, {status.state}"
                  + (f", FAULT: {status.fault}" if status.fault else ""))
        return
    with open_turntable(args, cfg) as tt:  # leaving the block stops the turntable, whatever happened
        if args.action == "stop":
            tt.stop()
            print("stop sent")
            return
        try:
            if args.action == "move":
                tt.move_to(args.to, args.speed)
                _show(tt, lambda: not tt.status().moving)
                fault = tt.fault()
                if fault:
                    raise TurntableFault(f"{tt.name}: drive fault during the move: {fault}")
                reached = tt.status().angle_deg
                if abs(reached - args.to) > 0.05:
                    raise TurntableError(f"{tt.name}: stopped at {reached:.3f} deg, not at {args.to:g} deg "
                                         f"(beyond the controller's limits, or stopped by it)")
            else:
                tt.run(args.velocity)
                end = time.monotonic() + args.duration if args.duration else float("inf")
                _show(tt, lambda: time.monotonic() >= end)
                tt.stop()
                tt.wait_until_stopped(30)
        except KeyboardInterrupt:
            tt.stop()
            print("\ninterrupted: turntable stopped", file=sys.stderr)
            raise
        print(f"at {tt.status().angle_deg:.3f} deg")
