"""The chamber's instruments for a run: from a chamber config ([ris], [turntable], [powermeter]),
or from the endpoints of an emulated chamber (the same sections, written by `rishw emulate
--chamber-config`), so a run drives both the same way over the same transports."""

from __future__ import annotations

import math
from contextlib import ExitStack
from dataclasses import dataclass, field

from rishw.drivers.clock_keeper import ClockKeeper
from rishw.drivers.powermeter import PowerMeter
from rishw.drivers.ris import RisController
from rishw.drivers.turntable.base import Turntable
from rishw.drivers.turntable.factory import checked, make_turntable
from rishw.errors import ConfigError


def sections_of(cfg) -> dict[str, dict]:
    return {name: cfg.section(name) for name in ("ris", "turntable", "powermeter")}


# what says where an instrument is and what it is: an emulated chamber's own, never the config's
DEVICE_KEYS = {"port", "baud", "kind", "channel", "interface", "bitrate", "node_id", "counts_per_deg", "gear_ratio",
               "sample_time_index", "resource", "backend", "processing_delay_s"}


def emulated_sections(ep: dict, cfg) -> dict[str, dict]:
    """An emulated chamber's endpoints with the chamber config's other settings (soft limits,
    step CPUs, the CAN link, heartbeats...): --emulated replaces the instruments, not how they
    are driven."""
    sections = sections_from_endpoints(ep)
    for name, given in sections_of(cfg).items():
        sections[name] |= {k: v for k, v in given.items() if k not in DEVICE_KEYS}
    return sections


def sections_from_endpoints(ep: dict, turntable: str = "can") -> dict[str, dict]:
    """The chamber config of an emulated chamber's endpoints (its backdoor is not a config)."""
    can = ep["turntable_can"]
    # socket:// endpoints (the emulated UART still paces at its baud): the ptys' delivery is a kernel
    # worker that a busy host delays by up to hundreds of ms, which no real link does (docs/architecture.md)
    tt = ({"kind": "can", "interface": can["interface"], "channel": can["channel_tcp"], "bitrate": can["bitrate"],
           "node_id": can["node_id"], "counts_per_deg": can["counts_per_deg"]} if turntable == "can"
          else {"kind": "serial", "port": ep["turntable_serial_tcp"]})
    return {"ris": {"port": ep["ris_tcp"], "baud": ep["ris_baud"], "processing_delay_s": ep["ris_processing_delay_s"]},
            "turntable": tt,
            "powermeter": {"resource": ep["powermeter"]}}


def to_toml(sections: dict[str, dict]) -> str:
    def value(v):
        return f'"{v}"' if isinstance(v, str) else repr(v)
    return "\n".join(f"[{name}]\n" + "".join(f"{k} = {value(v)}\n" for k, v in values.items())
                     for name, values in sections.items())


def _number(settings: dict, key: str, where: str, lo: float = 0.0, whole: bool = False):
    value = settings.get(key)
    kinds = (int,) if whole else (int, float)
    if value is not None and (isinstance(value, bool) or not isinstance(value, kinds)
                              or not math.isfinite(value) or value < lo):
        raise ConfigError(f"{where} {key} = {value!r}: must be a {'whole' if whole else 'finite'} number >= {lo:g}")
    return value


def make_ris(settings: dict, port: str | None = None, baud: int | None = None) -> RisController:
    url = port or settings.get("port")
    if not url:
        raise ConfigError("no RIS controller: give --port URL (a device path, a pty, socket://HOST:PORT) or [ris] port")
    for key in ("baud", "retries"):
        _number(settings, key, "[ris]", whole=True)
    for key in ("reconnect_s", "timeout_s", "processing_delay_s"):
        _number(settings, key, "[ris]")
    kwargs = {k: settings[k] for k in ("retries", "reconnect_s", "timeout_s") if k in settings}
    return RisController(url, baud if baud is not None else settings.get("baud", 115200), **kwargs)


def make_powermeter(settings: dict) -> PowerMeter:
    resource = settings.get("resource")
    if not isinstance(resource, str) or not resource:
        raise ConfigError("no power meter: give [powermeter] resource, a VISA resource string such as "
                          "TCPIP::192.168.1.20::INSTR")
    _number(settings, "timeout_ms", "[powermeter]", 1, whole=True)
    return PowerMeter(resource, settings.get("backend", "@py"), settings.get("timeout_ms", 2000))


@dataclass
class Instruments:
    """Connected instruments and the RIS clock keeper; closing stops the turntable first."""

    ris: RisController
    keeper: ClockKeeper
    turntable: Turntable
    powermeter: PowerMeter
    identities: dict = field(default_factory=dict)
    _stack: ExitStack = field(default_factory=ExitStack)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "Instruments":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect(sections: dict[str, dict]) -> Instruments:
    """Open and identify every instrument (INFO, *IDN?, the drive's state); on a failure, what is
    already open is closed again (the turntable stopped) and the error says which failed."""
    for name in ("ris", "turntable", "powermeter"):
        if not sections.get(name):
            raise ConfigError(f"the chamber config has no [{name}] section; give --config FILE with "
                              f"[ris], [turntable] and [powermeter], or --emulated")
    ris = make_ris(sections["ris"])
    turntable = make_turntable(checked(dict(sections["turntable"]), {}))
    powermeter = make_powermeter(sections["powermeter"])
    stack = ExitStack()
    try:
        stack.enter_context(ris)
        keeper = stack.enter_context(ClockKeeper(ris))
        stack.enter_context(turntable)  # its exit stops it, before anything else closes
        stack.enter_context(powermeter)
    except BaseException:
        stack.close()
        raise
    identities = {"ris": ris.info.to_json() | {"port": ris.url},
                  "turntable": {"name": turntable.name, "identity": turntable.identity},
                  "powermeter": powermeter.identity}
    return Instruments(ris, keeper, turntable, powermeter, identities, stack)
