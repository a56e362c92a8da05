"""`rishw ris --port URL info|write|read|status`: the RIS controller on the chamber bench."""

from __future__ import annotations

from firmware_protocol import NO_TIME
from rishw.cli.common import add_surface_flags, load_config, print_json
from rishw.errors import ConfigError
from rishw.session.instruments import make_ris
from rishw.tablefile import load_table, table_json


def register(sub) -> None:
    p = sub.add_parser("ris", help="talk to the RIS controller")
    p.add_argument("--port", metavar="URL", help="device path, pty, socket://HOST:PORT, spy://... ([ris] port)")
    p.add_argument("--baud", type=int, help="UART rate (default 115200, [ris] baud)")
    add_surface_flags(p)
    actions = p.add_subparsers(dest="action", metavar="ACTION")
    a = actions.add_parser("info", help="identity and capabilities")
    a.add_argument("--json", action="store_true")
    a = actions.add_parser("status", help="counters, staged rows, clock")
    a.add_argument("--json", action="store_true")
    a = actions.add_parser("read", help="read the active table back")
    a.add_argument("--json", action="store_true")
    a = actions.add_parser("write", help="write and latch a table, verified by TABLE_CRC")
    a.add_argument("--table", required=True, metavar="FILE", help="JSON of `rishw table --json`, or CSV")
    p.set_defaults(func=cmd_ris)


def cmd_ris(args) -> None:
    cfg = load_config(args)
    settings = cfg.section("ris")
    url = args.port or settings.get("port")
    with make_ris(settings, args.port, args.baud) as ris:
        info = ris.info
        if args.action == "info":
            if args.json:
                print_json({"port": url, **info.to_json()})
            else:
                print(f"RIS controller at {url}: {info.rows} x {info.cols}, {info.bits} bit(s), firmware "
                      f"{info.firmware}, protocol {info.protocol_version}, queue {info.queue_depth}, "
                      f"max {info.max_baud} baud")
        elif args.action == "status":
            s = ris.status()
            data = {k: v for k, v in s.__dict__.items() if k not in ("seq", "dirty_mask")} | {"dirty_rows": s.dirty_rows()}
            if data["last_latch_us"] == NO_TIME:  # all ones: no latch yet
                data["last_latch_us"] = None
            if args.json:
                print_json(data)
            else:
                for k, v in data.items():
                    print(f"{k:16s} {'never' if v is None else v}")
        elif args.action == "read":
            table = ris.read_table()
            if args.json:
                print_json(table_json(table, info.bits))
            else:
                for m, row in enumerate(table):
                    print(f"{m:3d}  " + " ".join(str(int(v)) for v in row))
        else:
            table = load_table(args.table, {"rows": info.rows, "cols": info.cols, "bits": info.bits}, "the controller")
            if table.shape != (info.rows, info.cols):
                raise ConfigError(f"table file {args.table} has shape {table.shape}, the controller drives "
                                  f"{info.rows} x {info.cols}")
            t_us = ris.write_table(table)
            print(f"wrote and verified {info.rows} rows; latched at device time {t_us} us")
