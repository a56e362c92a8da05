"""The chamber's instruments between runs: each probed (opened, identified, closed), its state
kept for the status, a lost one retried with backoff. While a session runs its `rishw run`
process owns the ports, so the monitor pauses; a session does not start while one is missing."""

from __future__ import annotations

import threading
import time

import structlog

from rishw.drivers.turntable.factory import checked, make_turntable
from rishw.session.instruments import make_powermeter, make_ris

log = structlog.get_logger("rishw.daemon")

NAMES = ("ris", "turntable", "powermeter")
RECHECK_S = 10.0  # a connected instrument is looked at again this often
BACKOFF_S = (1.0, 2.0, 5.0, 10.0, 30.0)  # a missing one: after 1 s, 2 s, ... then every 30 s


def probe(name: str, section: dict) -> dict:
    """Open, identify and close one instrument: its identity (and a turntable's limits and
    state, read only), or the error that says why not."""
    if name == "ris":
        with make_ris(section) as ris:
            return {"identity": ris.info.to_json() | {"port": ris.url}}
    if name == "powermeter":
        with make_powermeter(section) as pm:
            return {"identity": pm.identity}
    with make_turntable(checked(dict(section), {}), enable=False) as tt:
        status = tt.status()
        return {"identity": tt.name, "limits": {"min_deg": tt.min_deg, "max_deg": tt.max_deg,
                                                "max_speed_deg_s": tt.max_speed_deg_s},
                "moving": status.moving, "fault": status.fault, "angle_deg": status.angle_deg}


def secure_turntable(section: dict, settle_s: float = 2.0) -> str:
    """After a run's process ended without its log saying the turntable stopped (killed, hung,
    crashed): the table stopped where the daemon can (a positioner's ST; a CiA 402 drive is read
    only, its heartbeat consumer stops it), and what it does now, in words for the history."""
    try:
        with make_turntable(checked(dict(section), {}), enable=False) as tt:
            status = tt.status()
            if status.moving:
                tt.stop_safely()
            deadline = time.monotonic() + settle_s
            while status.moving and time.monotonic() < deadline:
                time.sleep(0.1)
                status = tt.status()
    except Exception as exc:  # noqa: BLE001 - said, whatever it is
        return f"turntable not reachable ({exc}): check it"
    if status.moving:
        return f"turntable STILL MOVING at {status.angle_deg:.2f} deg: stop it by hand"
    return f"turntable standing at {status.angle_deg:.2f} deg" + (f" (drive: {status.fault})" if status.fault else "")


class InstrumentMonitor:
    def __init__(self, sections: dict[str, dict], on_change=None) -> None:
        self.sections = sections
        self.on_change = on_change or (lambda name, state: None)
        self.lock = threading.Lock()
        self._probed = threading.Condition(self.lock)  # told after each probe, and at close
        self.state = {n: {"connected": None, "identity": None, "last_error": None, "checked": None} for n in NAMES}
        self._failures = dict.fromkeys(NAMES, 0)
        self._due = dict.fromkeys(NAMES, 0.0)
        self._paused = threading.Event()
        self._idle = threading.Event()  # not probing now
        self._idle.set()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="instrument-monitor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """No probe from now on; the one under way ends by its own timeouts."""
        self._closed.set()
        self._wake.set()
        with self._probed:
            self._probed.notify_all()

    def close(self, timeout_s: float = 10.0) -> None:
        self.stop()
        self._thread.join(timeout=timeout_s)  # a daemon thread: one still probing does not hold the exit

    def alive(self) -> bool:
        return self._thread.is_alive()

    def pause(self, timeout_s: float = 15.0) -> bool:
        """No probe from now on until resume(); True once the one in progress (if any) has ended."""
        self._paused.set()
        return self._idle.wait(timeout_s)

    def resume(self, recheck: bool = True) -> None:
        if recheck:
            self._due = dict.fromkeys(NAMES, 0.0)
        self._paused.clear()
        self._wake.set()

    def reload(self, sections: dict[str, dict]) -> None:
        with self.lock:
            self.sections = sections
        self.resume()

    def check_now(self, timeout_s: float = 30.0) -> dict:
        """Probe every instrument now (not while a run holds them) and return the states."""
        self.resume()
        start = time.time()
        self._wait_until(lambda: all((s["checked"] or 0) >= start for s in self.state.values()), timeout_s)
        return self.snapshot()

    def snapshot(self) -> dict:
        with self.lock:
            return {n: dict(s) for n, s in self.state.items()}

    def missing(self, first_probe_s: float = 0.0) -> dict[str, str]:
        """The instruments not connected, once each has been probed (waiting up to
        first_probe_s for that: a session started just after the daemon is not refused for it)."""
        self._wait_until(lambda: all(s["checked"] is not None for s in self.state.values()), first_probe_s)
        with self.lock:
            return {n: s["last_error"] or "not checked yet" for n, s in self.state.items() if not s["connected"]}

    def _wait_until(self, probed, timeout_s: float) -> None:
        """Until probed() holds (asked under the lock, after each probe), the monitor closes, or
        timeout_s passes."""
        with self._probed:
            self._probed.wait_for(lambda: self._closed.is_set() or probed(), timeout_s)

    def _loop(self) -> None:
        while not self._closed.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            for name in NAMES:
                if self._paused.is_set() or self._closed.is_set() or time.monotonic() < self._due[name]:
                    continue
                self._idle.clear()
                try:
                    if not self._paused.is_set():
                        self._probe(name)
                finally:
                    self._idle.set()

    def _probe(self, name: str) -> None:
        with self.lock:
            section = self.sections.get(name) or {}
            was = self.state[name]["connected"]
        try:
            if not section:
                raise RuntimeError(f"the chamber config has no [{name}] section")
            found, error = probe(name, section), None
        except Exception as exc:  # noqa: BLE001 - an instrument's state, not the daemon's failure
            found, error = {}, str(exc) or type(exc).__name__
        with self.lock:
            state = self.state[name]
            state.update(found, connected=error is None, last_error=error, checked=time.time())
            self._probed.notify_all()
            if error is None:
                self._failures[name] = 0
                self._due[name] = time.monotonic() + RECHECK_S
            else:
                self._failures[name] += 1
                self._due[name] = time.monotonic() + BACKOFF_S[min(self._failures[name], len(BACKOFF_S)) - 1]
            snapshot = dict(state)
        if snapshot["connected"] != was:
            if error is None:
                log.info("instrument connected", instrument=name, identity=str(snapshot.get("identity")))
            else:
                log.warning("instrument missing", instrument=name, error=error,
                            retry_in_s=round(self._due[name] - time.monotonic(), 1))
            self.on_change(name, snapshot)
