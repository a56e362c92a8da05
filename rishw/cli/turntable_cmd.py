"""`rishw turntable status|move|jog|stop`: either controller, with a live position display.

SIGINT, SIGTERM or SIGHUP while it moves, or any error, stops the turntable before the command
returns, and says so. `status` is read only: it changes nothing on the controller.
"""

from __future__ import annotations

import math
import sys
import time

from rishw.cli.common import add_surface_flags, load_config, print_json
from rishw.drivers.turntable import TurntableError, TurntableFault
from rishw.drivers.turntable.factory import checked, make_turntable
from rishw.errors import ConfigError
from rishw.interrupts import Interrupted, signals_raise
from rishw.priority import raise_thread_priority

STALLED_S = 0.3  # a jog whose table stands this long has stopped (a limit, a held drive)


def register(sub) -> None:
    p = sub.add_parser("turntable", help="drive the turntable (CiA 402 on CAN, or an ASCII positioner)")
    link = p.add_mutually_exclusive_group()
    link.add_argument("--can", metavar="CHANNEL", help="CAN adapter channel (slcan: a port or socket://)")
    link.add_argument("--serial", metavar="PORT", help="ASCII positioner port or pyserial URL")
    p.add_argument("--interface", help="python-can interface (default slcan)")
    p.add_argument("--bitrate", type=int, help="CAN bit rate (default 500000)")
    p.add_argument("--node-id", type=int, help="drive node id, 1 to 127 (default 1)")
    p.add_argument("--counts-per-deg", type=float, help="encoder counts per degree at the table")
    p.add_argument("--baud", type=int, help="positioner baud rate (default 9600)")
    p.add_argument("--reset-fault", action="store_true",
                   help="clear a latched drive fault at open (logged with its code); without it a fault is an error")
    add_surface_flags(p)
    actions = p.add_subparsers(dest="action", metavar="ACTION")
    a = actions.add_parser("status", help="angle, velocity, state, fault (read only)")
    a.add_argument("--json", action="store_true")
    a = actions.add_parser("move", help="go to an angle and show the position until there")
    a.add_argument("--to", type=float, required=True, metavar="DEG")
    a.add_argument("--speed", type=float, metavar="DEG/S", help="> 0, at most max_speed_deg_s (default: that)")
    a = actions.add_parser("jog", help="turn at a constant velocity (until a signal, or --for)")
    a.add_argument("--velocity", type=float, required=True, metavar="DEG/S")
    a.add_argument("--for", dest="duration", type=float, metavar="S", help="seconds, > 0")
    actions.add_parser("stop", help="decelerate to a stop")
    p.set_defaults(func=cmd_turntable)


def open_turntable(args, cfg, enable: bool = True):
    section = checked(cfg.section("turntable"), {k: cfg.sources[("turntable", k)] for k in cfg.section("turntable")})
    return make_turntable(section, serial=args.serial, can=args.can, enable=enable, reset_fault=args.reset_fault,
                          interface=args.interface, bitrate=args.bitrate, node_id=args.node_id,
                          counts_per_deg=args.counts_per_deg, baud=args.baud)


def _show(tt, until, jog: bool = False) -> None:
    """One line per 0.1 s (rewritten in place on a terminal) until until() is true. A jog whose
    table stops turning (a limit, a held drive) is an error."""
    out = sys.stdout
    tty = out.isatty()
    stood_since = None
    try:
        while not until():
            s = tt.latest()
            line = f"{s.angle_deg:9.3f} deg  {s.velocity_deg_s or 0.0:8.3f} deg/s"
            out.write(("\r" + line) if tty else line + "\n")
            out.flush()
            if jog and s.velocity_deg_s is not None and abs(s.velocity_deg_s) < tt.standstill_deg_s:
                stood_since = stood_since or time.monotonic()
                if time.monotonic() - stood_since > STALLED_S:
                    raise TurntableError(f"{tt.name}: the table stopped turning at {s.angle_deg:.3f} deg "
                                         f"(soft limits {tt.min_deg:g} .. {tt.max_deg:g} deg; "
                                         f"{tt.fault() or 'no fault reported'})")
            else:
                stood_since = None
            time.sleep(0.1)
    finally:
        if tty:
            out.write("\n")


def cmd_turntable(args) -> int:
    cfg = load_config(args)
    if args.action == "status":
        tt = open_turntable(args, cfg, enable=False)
        tt.open()
        try:
            status = tt.status()
        finally:
            tt.close()
        if args.json:
            print_json(status.to_json() | {"identity": tt.identity})
        else:
            print(f"{status.angle_deg:.3f} deg, {status.velocity_deg_s:.3f} deg/s, "
                  f"{'moving' if status.moving else 'stopped'}, {status.state}"
                  + (f", FAULT: {status.fault}" if status.fault else ""))
            print(f"identity: {tt.identity or 'none given'}")
        return 0
    if args.action == "move":
        _check_number("--to", args.to)
        if args.speed is not None:
            _check_number("--speed", args.speed)
    if args.action == "jog":
        _check_number("--velocity", args.velocity)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ConfigError(f"--for {args.duration}: give a duration in seconds > 0 (or leave it out)")
    raise_thread_priority(why="rishw turntable")  # before the driver's threads, which inherit it
    tt = open_turntable(args, cfg)
    with signals_raise():
        try:
            with tt:  # leaving the block stops the turntable, whatever happened
                _act(tt, args)
                print(f"at {tt.status().angle_deg:.3f} deg")
        except Interrupted as exc:
            print(f"rishw turntable: {exc.signal_name}: {tt.how_it_stands}", file=sys.stderr)
            return exc.exit_code
    return 0


def _act(tt, args) -> None:
    if args.action == "stop":
        tt.stop()
        print("stopped")
    elif args.action == "move":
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
        time.sleep(0.3)  # the first readings after the start may still be at rest
        _show(tt, lambda: time.monotonic() >= end, jog=True)
        tt.stop()


def _check_number(flag: str, value: float) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{flag} {value}: give a finite number")
