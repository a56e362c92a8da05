"""The TOML configuration and the command-line flags that override it.

Every value is checked where it is used (the model's dataclasses) and any error is reported
with where the value came from: the file's [section] key, or the flag.
"""

from __future__ import annotations

import functools
import inspect
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from rishw.errors import ConfigError
from rishw.model import Geometry, Link, Surface, feed as feeds
from rishw.model.transients import TransientModel

# section -> allowed keys; a key not listed here is a typo and an error.
SCHEMA: dict[str, tuple[str, ...]] = {
    "surface": ("rows", "cols", "freq_hz", "spacing_wl", "bits", "mounting", "element_q"),
    "feed": ("kind", "f_over_d", "q", "amplitude", "phase"),
    "link": ("tx_power_dbm", "terminal_gain_dbi", "distance_m", "losses_db"),
    "transient": ("switch_time_s", "droop_per_flip", "recovery_s", "margin_min", "margin_max",
                  "unbiased_amplitude", "seed", "enabled"),
    "ris": ("port", "baud", "timeout_s", "retries", "reconnect_s", "processing_delay_s", "step_cpus"),
    "powermeter": ("resource", "backend", "timeout_ms"),
    "turntable": ("kind", "channel", "interface", "bitrate", "node_id", "counts_per_deg", "gear_ratio", "port", "baud",
                  "min_deg", "max_deg", "max_speed_deg_s", "speed_presets", "sync_period_s", "heartbeat_ms",
                  "consumer_ms", "drive_heartbeat_ms", "drive_timeout_ms", "host_timeout_ms", "can_link", "sample_time_index",
                  "standstill_deg_s"),
    "turntable_emulator": ("max_speed_deg_s", "accel_deg_s2", "decel_deg_s2", "quick_stop_decel_deg_s2",
                           "counts_per_deg", "ripple", "ripple_hz", "soft_min_deg", "soft_max_deg", "hard_min_deg",
                           "hard_max_deg", "following_window_deg"),
    "drive_emulator": ("sample_time_object", "clock_offset_us", "clock_drift_ppm"),
    "ris_emulator": ("baud", "processing_delay_s", "clock_offset_us", "clock_drift_ppm", "queue_depth",
                     "timed_latch_queue", "seed"),
}


@dataclass
class Config:
    """What the commands need: the surface, the link, the transients, and the raw values with their sources."""

    surface: Surface
    link: Link
    transient: TransientModel
    values: dict[str, dict[str, Any]] = field(default_factory=dict)
    sources: dict[tuple[str, str], str] = field(default_factory=dict)

    def section(self, name: str) -> dict[str, Any]:
        return dict(self.values.get(name, {}))


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {path}: not found; give an existing TOML file to --config") from None
    except OSError as exc:
        raise ConfigError(f"config file {path}: cannot be read ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise ConfigError(f"config file {path}: is not valid TOML ({exc or 'nested too deep'})") from None


def build(cls: Callable, values: dict[str, Any], sources: dict[str, str]):
    """cls(**values), the section as a whole (its limits may depend on each other), with an error
    traced back to the value(s) its message names, else to the section's values. A value whose
    type is not its parameter's (a bool, int, float or str annotation) is refused first: TOML's
    true is not a bit count, 1.0 not a whole number, "false" not false."""
    for key, value in values.items():
        kinds = _kinds(cls, key)
        if kinds and not (isinstance(value, bool) if "bool" in kinds else not isinstance(value, bool) and (
                ("int" in kinds and isinstance(value, int)) or ("float" in kinds and isinstance(value, (int, float)))
                or ("str" in kinds and isinstance(value, str)))):
            raise ConfigError(f"{sources[key]}: {value!r} has the wrong type{_expected(cls, key)}")
    try:
        return cls(**values)
    except ConfigError as exc:
        named = [key for key in sources if re.search(rf"(?<!\w){re.escape(key)}(?!\w)", str(exc))]
        raise ConfigError(f"{_join([sources[k] for k in named or sources])}: {exc}") from None
    except TypeError as exc:
        for key, value in values.items():  # a value of the wrong type: the one that fails on its own
            try:
                cls(**{key: value})
            except TypeError:
                raise ConfigError(f"{sources[key]}: {value!r} has the wrong type{_expected(cls, key)}") from None
            except ConfigError:
                pass
        raise ConfigError(f"{_join(list(sources.values()))}: a value has the wrong type ({exc})") from None


def _join(where: list[str]) -> str:
    """'config file F [s] a', 'config file F [s] b' -> 'config file F [s] a, b'; flags as they are."""
    out: list[str] = []
    for w in where:
        head, sep, key = w.rpartition("] ")
        if sep and out and out[-1].startswith(head + sep):
            out[-1] += f", {key}"
        else:
            out.append(w)
    return ", ".join(out) or "the defaults"


def _kinds(cls: Callable, key: str) -> set[str]:
    """The plain types of a parameter's annotation ("int", "float | None" -> {"float"}), if only those."""
    try:
        annotation = str(inspect.signature(cls).parameters[key].annotation)
    except (KeyError, TypeError, ValueError):
        return set()
    words = set(re.findall(r"\w+", annotation)) - {"None"}
    return words if words and words <= {"bool", "int", "float", "str"} else set()


def _expected(cls: Callable, key: str) -> str:
    """'; give a number' from the parameter's annotation, where there is one."""
    kinds = _kinds(cls, key)
    for name, words in (("bool", "true or false"), ("float", "a number"), ("int", "a whole number"),
                        ("str", "a string")):
        if name in kinds:
            return f"; give {words}"
    return ""


def load(path: str | Path | None = None, overrides: dict[tuple[str, str], tuple[Any, str]] | None = None,
         schema: dict[str, tuple[str, ...]] | None = None) -> Config:
    """Read the TOML file (if any), apply flag overrides {(section, key): (value, "--flag")}."""
    schema = {**SCHEMA, **(schema or {})}
    values: dict[str, dict[str, Any]] = {name: {} for name in schema}
    sources: dict[tuple[str, str], str] = {}
    base = Path(".")
    if path is not None:
        path = Path(path)
        base = path.parent
        for name, section in _read_toml(path).items():
            if name not in schema:
                raise ConfigError(f"config file {path}: unknown section [{name}]; allowed: {', '.join(schema)}")
            if not isinstance(section, dict):
                raise ConfigError(f"config file {path}: {name} must be a [{name}] table")
            for key, value in section.items():
                if key not in schema[name]:
                    raise ConfigError(f"config file {path} [{name}]: unknown key {key!r}; "
                                      f"allowed: {', '.join(schema[name])}")
                values[name][key] = value
                sources[(name, key)] = f"config file {path} [{name}] {key}"
    for (name, key), (value, source) in (overrides or {}).items():
        if value is not None:
            values[name][key] = value
            sources[(name, key)] = source
    src = {name: {k: sources[(name, k)] for k in values[name]} for name in values}

    geometry_values = {k: v for k, v in values["surface"].items() if k != "element_q"}
    geometry = build(Geometry, geometry_values, src["surface"])
    feed = _make_feed(geometry, values["feed"], src["feed"], base)
    try:
        surface = Surface(geometry, feed, values["surface"].get("element_q", 1.0))
    except ConfigError as exc:
        raise ConfigError(f"{src['surface'].get('element_q', 'surface')}: {exc}") from None
    link = build(Link, values["link"], src["link"])
    transient = build(TransientModel, values["transient"], src["transient"])
    return Config(surface, link, transient, values, sources)


def _make_feed(geometry: Geometry, values: dict[str, Any], sources: dict[str, str], base: Path) -> feeds.Feed:
    kind = values.get("kind", "horn")
    where = sources.get("kind", "feed kind")
    if kind == "horn":
        params = {k: values[k] for k in ("f_over_d", "q") if k in values}
        return build(functools.partial(feeds.horn, geometry), params, {k: sources[k] for k in params})
    if kind == "uniform":
        return feeds.uniform(geometry)
    if kind == "file":
        missing = [k for k in ("amplitude", "phase") if k not in values]
        if missing:
            raise ConfigError(f"{where}: the file feed needs the [feed] keys amplitude and phase "
                              f"(paths to .csv or .npy); missing: {', '.join(missing)}")
        for k in ("amplitude", "phase"):
            if not isinstance(values[k], str) or not values[k]:
                raise ConfigError(f"{sources[k]}: {values[k]!r}: give the file's path (in quotes)")
        paths = [Path(values[k]) if Path(values[k]).is_absolute() or sources[k].startswith("--")
                 else base / values[k] for k in ("amplitude", "phase")]
        return feeds.from_files(geometry, *paths)
    raise ConfigError(f"{where}: {kind!r} is not a feed; allowed: {', '.join(feeds.FEED_KINDS)} "
                      f"(on the command line, file:AMPLITUDE,PHASE)")
