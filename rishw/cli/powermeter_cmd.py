"""`rishw powermeter --resource R idn|read|acquire|errors`: the receiver power meter on the bench."""

from __future__ import annotations

import math

from rishw import config as configuration
from rishw.cli.common import print_json
from rishw.drivers.powermeter import PowerMeter, PowerMeterError
from rishw.errors import ConfigError


def register(sub) -> None:
    p = sub.add_parser("powermeter", help="talk to the receiver power meter (VISA)")
    p.add_argument("--resource", metavar="R", help="VISA resource, e.g. TCPIP::127.0.0.1::5025::SOCKET "
                                                  "([powermeter] resource)")
    p.add_argument("--freq", type=float, default=5.8e9, metavar="HZ", help="frequency correction (default 5.8e9)")
    p.add_argument("--config", metavar="FILE", help="a chamber config with [powermeter]")
    actions = p.add_subparsers(dest="action", metavar="ACTION")
    a = actions.add_parser("idn", help="the meter's identity (*IDN?)")
    a.add_argument("--json", action="store_true")
    a = actions.add_parser("read", help="one reading (READ?), in dBm")
    a.add_argument("--json", action="store_true")
    a = actions.add_parser("acquire", help="buffered, timestamped readings for a while (FAST mode)")
    a.add_argument("--duration", type=float, required=True, metavar="S", help="seconds to acquire (> 0)")
    a.add_argument("--json", action="store_true", help="every reading: t_ns and dbm")
    a = actions.add_parser("errors", help="drain and print the error queue (SYST:ERR?)")
    a.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_powermeter)


def cmd_powermeter(args) -> int:
    resource = args.resource or configuration.load(args.config).section("powermeter").get("resource")
    if not resource:
        raise ConfigError("no power meter: give --resource R (a VISA resource) or [powermeter] resource")
    if args.action == "acquire" and not args.duration > 0:
        raise ConfigError(f"--duration {args.duration:g}: give the seconds to acquire, > 0")
    if not (math.isfinite(args.freq) and 1e6 <= args.freq <= 1e12):
        raise ConfigError(f"--freq {args.freq:g}: give the frequency correction in Hz, from 1e6 to 1e12")
    with PowerMeter(resource) as meter:
        if args.action == "idn":
            _show(args, {"resource": resource, "identity": meter.identity}, meter.identity)
        elif args.action == "errors":
            errors = meter.errors()
            _show(args, [{"code": c, "message": m} for c, m in errors],
                  "\n".join(f"{c},{m}" for c, m in errors) or "no errors")
        elif args.action == "read":
            meter.configure(args.freq, rate="NORM")
            dbm = meter.read()
            _show(args, {"dbm": dbm}, f"{dbm:.2f} dBm")
        else:
            meter.configure(args.freq, rate="FAST", trigger="IMM")
            acq = meter.acquire(args.duration)
            if not len(acq.dbm):
                raise PowerMeterError(f"power meter at {resource}: no readings in {args.duration:g} s")
            if args.json:
                print_json({"period_s": acq.period_s, "rate_per_s": acq.rate_per_s, "lost": acq.lost,
                            "timestamp_uncertainty_s": acq.timestamp_uncertainty_s,
                            "t_ns": acq.t_ns.tolist(), "dbm": acq.dbm.tolist()})
            else:
                print(f"{len(acq.dbm)} readings in {args.duration:g} s ({acq.rate_per_s:.0f}/s, {acq.lost} lost): "
                      f"min {acq.dbm.min():.2f}, median {float(sorted(acq.dbm)[len(acq.dbm) // 2]):.2f}, "
                      f"max {acq.dbm.max():.2f} dBm")
    return 0


def _show(args, data, text: str) -> None:
    if args.json:
        print_json(data)
    else:
        print(text)
