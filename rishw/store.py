"""The run directory: everything a measured run produced, written so a crash loses almost nothing.

    runs/<UTC time>-<name>/
        session.toml  chamber.json  metadata.json      what was asked, with what, on what
        events.jsonl                                   the event log (structlog, JSON lines)
        steps.jsonl  position.jsonl  readings.jsonl    the streams, one JSON object a line
        samples.jsonl  summary.json  level.png  run.h5 written at the end

Streams are appended and flushed at least every FLUSH_S (JSON Lines, as bluesky's
JSONLinesWriter: a kill -9 leaves every line up to the last flush readable). A run without
summary.json is unfinished; `read_run` says so and rebuilds its samples from the power meter's
bursts (readings.jsonl), the positions and the steps written so far. HDF5 (h5py) holds
everything at the end, for MATLAB or pandas.
"""

from __future__ import annotations

import json
import threading
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import structlog

from rishw.errors import ConfigError, RishwError, os_error_text

log = structlog.get_logger("rishw.store")

STREAMS = ("events", "steps", "samples", "position", "readings")
FLUSH_S = 0.25


def _jsonable(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return str(value)


class RunWriter:
    def __init__(self, root: Path, name: str) -> None:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
        self.path = Path(root) / f"{stamp}-{name}"
        try:
            self.path.mkdir(parents=True)
            self._files = {s: (self.path / f"{s}.jsonl").open("a", encoding="utf-8") for s in STREAMS}
        except OSError as exc:
            raise ConfigError(f"run directory {self.path}: {os_error_text(exc)}") from None
        self.counts = dict.fromkeys(STREAMS, 0)
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._flusher = threading.Thread(target=self._flush_often, name="run-flush", daemon=True)
        self._flusher.start()

    def append(self, stream: str, record: dict) -> None:
        line = json.dumps(record, default=_jsonable)
        with self._lock:
            if self._closed.is_set():
                return
            self._files[stream].write(line + "\n")
            self.counts[stream] += 1

    def append_many(self, stream: str, records) -> None:
        """Many records in one write: a loop of small writes releases and retakes the GIL at
        every buffer's flush, and CPython then starves the other threads (the drivers'
        heartbeat and receive threads) for up to a second; one write does not."""
        text = "".join(json.dumps(r, default=_jsonable) + "\n" for r in records)
        with self._lock:
            if self._closed.is_set():
                return
            self._files[stream].write(text)
            self.counts[stream] += text.count("\n")

    def write_json(self, name: str, data) -> Path:
        """A whole file at once (written aside, then renamed: never half a file)."""
        path = self.path / name
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n")
        tmp.replace(path)
        return path

    def write_text(self, name: str, text: str) -> Path:
        path = self.path / name
        path.write_text(text)
        return path

    def flush(self) -> None:
        with self._lock:
            for fh in self._files.values():
                if not fh.closed:
                    fh.flush()

    def _flush_often(self) -> None:
        failing = False
        while not self._closed.wait(FLUSH_S):
            try:
                self.flush()
                failing = False
            except OSError as exc:  # a full disk, a lost network share: said once, tried again
                if not failing:
                    log.error("run files cannot be written; the run goes on and they are flushed again",
                              run=str(self.path), error=os_error_text(exc))
                failing = True

    def close(self) -> None:
        self.flush()
        with self._lock:
            self._closed.set()
            for fh in self._files.values():
                fh.close()
        self._flusher.join(timeout=1)


def _of(*types):
    return lambda v: isinstance(v, types) and not isinstance(v, bool)


def _percentiles(v) -> bool:
    return v is None or isinstance(v, dict) and all(_of(int, float)(v.get(k)) for k in ("p50", "p99", "max"))


_NUMBER, _NUMBER_OR_NONE, _INT_OR_NONE = _of(int, float), _of(int, float, type(None)), _of(int, type(None))
# What the readers of a run (`runs list|show|plot`, the daemon, an unfinished run's rebuilt
# samples) take from its files: a record without a field, or with a value of another type, is
# said as damaged by file and line here, not as an error somewhere in a reader.
FIELDS = {
    "samples": {"t_ns": _of(int), "dbm": _NUMBER, "angle_deg": _NUMBER_OR_NONE, "sim_dbm": _NUMBER_OR_NONE},
    "steps": {"index": _of(int), "latched_ns": _INT_OR_NONE, "angle_at_switch_deg": _NUMBER_OR_NONE},
    "position": {"t_ns": _of(int), "angle_deg": _NUMBER},
    "readings": {"dbm": lambda v: isinstance(v, list) and all(map(_NUMBER, v)), "period_s": _NUMBER,
                 "burst": _of(int)},
    "summary": {"plan": _of(str), "sync": _of(str), "timing": _of(str), "ended": _of(str), "steps": _of(int),
                "steps_latched": _of(int), "late_steps": _of(int), "latch_error_us": _percentiles,
                "angle_error_deg": _percentiles, "samples": _of(int), "sample_rate_hz": _NUMBER_OR_NONE,
                "lost_samples": _of(int), "worst_level_dbm": _NUMBER_OR_NONE, "worst_level_db": _NUMBER_OR_NONE,
                "collapse_events": _of(int), "median_abs_error_db": _NUMBER_OR_NONE,
                "steps_detail": lambda v: isinstance(v, list) and all(isinstance(s, dict) for s in v)},
}


def check_fields(record: dict, kind: str, where: str) -> dict:
    """The record, if it holds what a reader of `kind` takes; otherwise an error naming where."""
    for key, ok in FIELDS.get(kind, {}).items():
        if key not in record or not ok(record[key]):
            what = "lacks" if key not in record else f"has {str(record[key])[:40]!r} for"
            raise RishwError(f"{where}: damaged or of another version: it {what} {key!r}; "
                             f"the run's other files still hold their records")
    return record


def read_stream(path: Path, stream: str) -> list[dict]:
    """Every complete line of a stream (a line cut by a crash is left out)."""
    records = []
    file = Path(path) / f"{stream}.jsonl"
    try:
        lines = file.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return records
    except UnicodeDecodeError as exc:
        raise RishwError(f"{file}: damaged, not UTF-8 text ({exc})") from None
    except OSError as exc:
        raise RishwError(f"{file}: cannot be read ({os_error_text(exc)})") from None
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
        except (json.JSONDecodeError, RecursionError):
            if number == len(lines):
                break  # the last line, cut by a crash
            raise RishwError(f"{file} line {number}: damaged, not JSON") from None
        if not isinstance(record, dict):
            raise RishwError(f"{file} line {number}: damaged, not a JSON object")
        records.append(check_fields(record, stream, f"{file} line {number}"))
    return records


def read_run(path: Path) -> dict:
    """What a run directory holds, finished or not."""
    path = Path(path)
    if not (path / "events.jsonl").exists():
        raise RishwError(f"{path}: not a run directory (no events.jsonl); give a folder under runs/")
    run = {"path": str(path), "streams": {s: read_stream(path, s) for s in STREAMS}}
    for name in ("summary", "metadata", "chamber"):
        run[name] = _read_json(path / f"{name}.json")
    run["finished"] = run["summary"] is not None
    for number, step in enumerate((run["summary"] or {}).get("steps_detail", []), 1):
        check_fields(step, "steps", f"{path / 'summary.json'} steps_detail[{number - 1}]")
    streams = run["streams"]
    run["samples_rebuilt"] = not run["finished"] and not streams["samples"] and bool(streams["readings"])
    if run["samples_rebuilt"]:
        from rishw.session.analysis import samples_from_readings

        streams["samples"] = samples_from_readings(streams["readings"], streams["position"], streams["steps"])
    return run


def _read_json(file: Path):
    """A run's JSON file, None if it is not there (yet); a damaged one is an error that names it."""
    if not file.exists():
        return None
    try:
        data = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise RishwError(f"{file}: damaged, not JSON ({exc}); the run's .jsonl streams still hold its records") from None
    except OSError as exc:
        raise RishwError(f"{file}: cannot be read ({os_error_text(exc)})") from None
    if not isinstance(data, dict):
        raise RishwError(f"{file}: damaged, not a JSON object; the run's .jsonl streams still hold its records")
    return check_fields(data, file.stem, str(file))


def list_runs(root: Path) -> list[dict]:
    """Every run under root (none if it does not exist yet); one with a damaged summary is listed
    as such, not the end of the list."""
    out = []
    for path in sorted(Path(root).glob("*/events.jsonl")):
        try:
            info, damaged = _read_json(path.parent / "summary.json"), None
        except RishwError as exc:
            info, damaged = None, str(exc)
        out.append({"path": str(path.parent), "finished": info is not None, "summary": info} |
                   ({"damaged": damaged} if damaged else {}))
    return out


def write_hdf5(path: Path, run: dict) -> Path:
    """One file with every stream as columns (h5py), the summary and the metadata as attributes."""
    import h5py

    out = Path(path) / "run.h5"
    with h5py.File(out, "w") as h5:
        for stream, records in run["streams"].items():
            group = h5.create_group(stream)
            for key in sorted({k for r in records for k in r}):
                group.create_dataset(key, data=_column([r.get(key) for r in records], h5py))
        for name in ("summary", "metadata"):
            if run.get(name):
                h5.attrs[name] = json.dumps(run[name], default=_jsonable)
    return out


def _column(values: list, h5py) -> np.ndarray:
    """A field of every record as one array: numbers (a missing one NaN), flags (true/false, or
    1/0/NaN where some are missing), lists of numbers (a burst's levels, a step's rows: one
    variable-length row each), anything else as text."""
    def are(*types):
        return all(isinstance(v, types) for v in values if v is not None)

    if are(bool):
        if None not in values:
            return np.array(values, dtype=bool)
        return np.array([np.nan if v is None else float(v) for v in values])
    if are(int, float) and not any(isinstance(v, bool) for v in values):
        exact = are(int) and None not in values
        return np.array([np.nan if v is None else v for v in values], dtype=np.int64 if exact else float)
    if are(list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for v in values if v for x in v):
        column = np.empty(len(values), dtype=h5py.vlen_dtype(np.float64))
        column[:] = [np.array(v or [], dtype=np.float64) for v in values]
        return column
    return np.array(["" if v is None else v if isinstance(v, str) else json.dumps(v, default=_jsonable)
                     for v in values], dtype=h5py.string_dtype())

