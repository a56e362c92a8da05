"""A turntable from the [turntable] section of a config (and command-line overrides): the one
place that knows which keys build which driver, for `rishw turntable` and the session alike."""

from __future__ import annotations

import math

from rishw.drivers.turntable.base import Turntable, TurntableError
from rishw.errors import ConfigError

NUMBER_KEYS = ("min_deg", "max_deg", "max_speed_deg_s", "counts_per_deg", "gear_ratio", "sync_period_s",
               "standstill_deg_s")
INT_KEYS = ("bitrate", "node_id", "baud", "heartbeat_ms", "consumer_ms", "drive_heartbeat_ms", "drive_timeout_ms",
            "host_timeout_ms", "sample_time_index")
STRING_KEYS = ("kind", "channel", "interface", "port")
COMMON_KEYS = ("min_deg", "max_deg", "max_speed_deg_s", "standstill_deg_s")
CAN_KEYS = ("sync_period_s", "heartbeat_ms", "consumer_ms", "drive_heartbeat_ms", "drive_timeout_ms",
            "host_timeout_ms", "can_link", "sample_time_index", "gear_ratio")


def checked(section: dict, sources: dict) -> dict:
    """The [turntable] section, each value of the type its key needs (sources: key -> where from)."""
    for key, value in section.items():
        where = sources.get(key, f"[turntable] {key}")
        if key in NUMBER_KEYS + INT_KEYS and (isinstance(value, bool) or not isinstance(value, (int, float))
                                              or not math.isfinite(value)):
            raise ConfigError(f"{where}: {value!r} must be a number")
        if key in INT_KEYS and not isinstance(value, int):
            raise ConfigError(f"{where}: {value!r} must be a whole number")
        if key in STRING_KEYS and not isinstance(value, str):
            raise ConfigError(f"{where}: {value!r} must be a string (in quotes)")
        if key == "can_link" and not isinstance(value, bool):
            raise ConfigError(f"{where}: {value!r} must be true or false")
        if key == "speed_presets" and not (isinstance(value, list) and value):
            raise ConfigError(f"{where}: {value!r} must be a list of speeds in deg/s, for S1 .. S8")
    if section.get("kind", "can") not in ("can", "serial"):
        raise ConfigError(f"{sources.get('kind', '[turntable] kind')}: {section['kind']!r} is not a turntable "
                          f"kind; allowed: can, serial")
    return section


def make_turntable(s: dict, *, serial: str | None = None, can: str | None = None, enable: bool = True,
                   reset_fault: bool = False, **can_overrides) -> Turntable:
    """The driver the section (or a --serial/--can override) names; not yet open. can_overrides
    (interface, bitrate, node_id, counts_per_deg) win over the section where not None."""
    from rishw.drivers.turntable.ascii_positioner import AsciiPositioner
    from rishw.drivers.turntable.cia402 import Cia402Turntable

    common = {k: s[k] for k in COMMON_KEYS if k in s}
    serial_port = serial or (s.get("port") if s.get("kind") == "serial" else None)
    can_channel = can or (s.get("channel") if s.get("kind", "can") == "can" else None)
    given = {k: v for k, v in can_overrides.items() if v is not None}  # 0 included: then an error, not the default
    serial_drive = bool(serial_port and not can)
    not_for_it = sorted(set(given) - ({"baud"} if serial_drive else {"interface", "bitrate", "node_id", "counts_per_deg"}))
    if not_for_it:
        flags = ", ".join("--" + k.replace("_", "-") for k in not_for_it)
        raise ConfigError(f"{flags}: not for {'a positioner on --serial' if serial_drive else 'a CAN drive'}; drop it")
    try:
        if serial_drive:
            extra = {k: s[k] for k in ("speed_presets",) if k in s}
            return AsciiPositioner(serial_port, given.get("baud", s.get("baud", 9600)), reset_fault=reset_fault,
                                   **extra, **common)
        if can_channel:
            extra = {k: s[k] for k in CAN_KEYS if k in s}
            return Cia402Turntable(can_channel, given.get("interface", s.get("interface", "slcan")),
                                   given.get("bitrate", s.get("bitrate", 500_000)),
                                   given.get("node_id", s.get("node_id", 1)),
                                   given.get("counts_per_deg", s.get("counts_per_deg", 10_000)),
                                   enable=enable, reset_fault=reset_fault, **extra, **common)
    except TurntableError as exc:
        raise ConfigError(f"turntable settings: {exc}") from None
    raise ConfigError("no turntable: give --can CHANNEL or --serial PORT, or [turntable] in the config")
