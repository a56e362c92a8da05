"""One session at a time from the queue, each as a `rishw run` process of its own.

The run's process is exactly what `rishw run` is, so a service around it costs the run's timing
nothing, and a crash of the run never takes the queue with it (bluesky-queueserver's worker).
Abort is SIGINT to that process (its `finally` stops the turntable, cancels the timed latches,
closes the run files); the emergency stop is SIGUSR1 (a quick stop on the drive). A run that
neither confirms its stop (its log) nor ends within ESTOP_WAIT_S of an emergency stop, or
ABORT_WAIT_S of an abort, is hung: its process is killed. A run's process that ended without
its log saying the table stopped leaves the daemon to secure the turntable (`secure_turntable`:
a positioner stopped, a CiA 402 drive stopped by its heartbeat consumer) and say how it stands.
The run directory is followed as it is written, for the live events.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import structlog

from rishw import config as configuration
from rishw.daemon.events import EventHub
from rishw.daemon.instruments import InstrumentMonitor, secure_turntable
from rishw.daemon.queue import Item, SessionQueue
from rishw.errors import RishwError
from rishw.interrupts import ESTOP
from rishw.session.instruments import sections_of
from rishw.drivers.turntable.base import STOPPED, UNCONFIRMED

log = structlog.get_logger("rishw.daemon")

ESTOP_WAIT_S = 5.0  # for the run to confirm the stop (its log, flushed every 0.25 s) or to end
ABORT_WAIT_S = 15.0  # the same after an abort (a stop confirmed in 3 s, or a quick stop; the cancel)
SECURE_WAIT_S = 10.0  # for the worker to secure the turntable once the run's process is gone (stop, settle)
FOLLOW_S = 0.1


class Worker:
    def __init__(self, queue: SessionQueue, hub: EventHub, monitor: InstrumentMonitor, chamber_file: Path,
                 runs_root: Path, state_dir: Path) -> None:
        self.queue, self.hub, self.monitor = queue, hub, monitor
        self.chamber_file, self.runs_root, self.state_dir = chamber_file, runs_root, state_dir
        self.running_queue = False  # takes the next item when one ends
        self.stopped_because: str | None = None
        self.proc: subprocess.Popen | None = None
        self._ending: str | None = None  # why the daemon ended the current run ("aborted", ...)
        self._pending: int | None = None  # the signal for a run aborted while its process starts
        self._proc_lock = threading.Lock()
        self._table_stopped = threading.Event()  # the run's log says the turntable stopped
        self._table_stopped_by: dict = {}  # that log line (why, and whether it was a quick stop)
        self._secured = threading.Event()  # the run's process ended; secured_how says how the table stands
        self.secured_how: str | None = None
        self.table: dict | None = None  # what the surface shows: the running plan's table at its last latch
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="session-worker", daemon=True)

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        self._thread.start()

    def alive(self) -> bool:
        return self._thread.is_alive()

    def start_queue(self) -> None:
        with self.queue.lock:
            self.running_queue, self.stopped_because = True, None
            self.queue.changed.notify_all()
        self.hub.publish("queue", state="running")

    def stop_queue(self, why: str = "stopped") -> None:
        """No new item starts; the running one goes on (abort ends it)."""
        with self.queue.lock:
            self.running_queue, self.stopped_because = False, why
            self.queue.changed.notify_all()
        self.hub.publish("queue", state="stopped", why=why)

    def abort(self, why: str = "aborted", sig: int = signal.SIGINT) -> bool:
        """End the running session (the queue stops too); False if none was running. A session
        taken from the queue whose process is still starting gets the signal as it starts."""
        self.stop_queue(why)
        with self._proc_lock:
            proc = self.proc
            if proc is None or proc.poll() is not None:
                if self.queue.running is None:
                    return False
                self._ending, self._pending = why, sig
                return True
            self._ending = why
            proc.send_signal(sig)
        log.warning("session ended by the daemon", why=why, pid=proc.pid)
        if sig != ESTOP:  # estop() waits itself, shorter
            threading.Thread(target=self._kill_if_hung, args=(proc, why, ABORT_WAIT_S), name="abort watch",
                             daemon=True).start()
        return True

    def _kill_if_hung(self, proc: subprocess.Popen, why: str, wait_s: float) -> bool:
        """Kill the run's process if it neither confirmed its stop nor ended within wait_s; True if killed."""
        deadline = time.monotonic() + wait_s
        while proc.poll() is None and not self._table_stopped.is_set() and time.monotonic() < deadline:
            time.sleep(0.02)
        if proc.poll() is not None or self._table_stopped.is_set():
            return False
        proc.kill()
        log.critical(f"the run neither stopped the table nor ended within {wait_s:g} s of the {why}: its process "
                     f"killed; the daemon secures the turntable", pid=proc.pid)
        return True

    def estop(self) -> dict:
        """Stop the turntable at once: quick stop by the run's process, killed if it does not end."""
        t0 = time.monotonic()
        proc = self.proc
        if not self.abort("emergency stop", ESTOP):
            return {"session": None, "note": "no session was running: the daemon commands no motion; a turntable "
                                             "moved by another program is stopped there or by the hardware stop"}
        if proc is None or proc.poll() is not None:  # taken from the queue, its process not (yet, any more) running
            return {"session": "ending", "note": "no session process was running the turntable: one still "
                                                 "starting gets the emergency stop as it starts"}
        killed = self._kill_if_hung(proc, "emergency stop", ESTOP_WAIT_S)
        if proc.poll() is not None and not killed:
            self._table_stopped.wait(4 * FOLLOW_S)  # the follower's last pass over the run's log
        stop = self._table_stopped_by
        if killed or not self._table_stopped.is_set():
            self._secured.wait(SECURE_WAIT_S)  # the worker secures the turntable once the process is gone
            how = (f"the run's process {'killed' if killed else 'ended with no stop confirmed in its log'}; "
                   f"{self.secured_how or 'the turntable not checked yet: check it'}")
        elif stop.get("event") == UNCONFIRMED:
            how = "the run's process could not confirm its stop: check the turntable"
        elif not stop.get("quick_stop"):
            how = f"the run's process had already stopped the table ({stop.get('why')}), confirmed by its stream"
        else:
            how = "quick stop by the run's process, confirmed by its stream"
        log.critical("emergency stop", how=how, elapsed_s=round(time.monotonic() - t0, 3))
        return {"session": "ended", "how": how, "elapsed_s": time.monotonic() - t0}

    def close(self, timeout_s: float = 4.0) -> None:
        """Abort what runs (turntable stopped, run files complete) and end the worker."""
        self._closed.set()
        self.abort("daemon stopping", signal.SIGTERM)
        with self.queue.lock:
            self.queue.changed.notify_all()
        self._thread.join(timeout_s)
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.kill()
            log.critical(f"the run did not end within {timeout_s:g} s of the daemon's stop: its process killed; "
                         f"the daemon secures the turntable", pid=proc.pid)
            self._thread.join(SECURE_WAIT_S)  # the worker secures it (secure_turntable) before the daemon ends

    # ------------------------------------------------------------------ the loop
    def _next(self) -> Item | None:
        with self.queue.lock:
            self.queue.changed.wait_for(lambda: self._closed.is_set() or (self.running_queue and self.queue.items), 1.0)
            if self._closed.is_set() or not (self.running_queue and self.queue.items):
                return None
        missing = self.monitor.missing(first_probe_s=30.0)
        if self._closed.is_set():  # the monitor's stop ended that wait: the daemon is stopping
            return None
        if missing:
            why = "; ".join(f"{n}: {e}" for n, e in missing.items())
            self.stop_queue(f"instruments missing ({why}); the next session waits")
            log.error("session not started: instruments missing", missing=missing)
            return None
        with self._proc_lock:  # an abort or a queue stop comes before the take (nothing starts) or after it
            item = self.queue.take(when=lambda: self.running_queue and not self._closed.is_set())
            if item is not None:
                self._ending, self._pending = None, None
                self._table_stopped.clear()
                self._table_stopped_by = {}
                self._secured.clear()
                self.secured_how = None
            return item

    def _loop(self) -> None:
        while not self._closed.is_set():
            item = self._next()
            if item is None:
                continue
            ended, run_dir = "failed: the run did not start", None
            try:
                ended, run_dir = self._run(item)
            except Exception as exc:  # noqa: BLE001 - the queue goes on being served
                ended = f"failed: {exc}"
                log.error("session failed", id=item.id, error=str(exc))
            finally:
                self.queue.finish(item, ended, run_dir)
                self.hub.publish("finished", item=item.id, ended=ended, run=run_dir)
                if ended != "done" and self.running_queue:
                    self.stop_queue(f"{item.id} ended: {ended}")

    def _run(self, item: Item) -> tuple[str, str | None]:
        try:
            if not self.monitor.pause():
                raise RishwError("an instrument probe still holds the instruments after 15 s; the session did "
                                 "not start (check the chamber config's timeouts)")
            return self._run_process(item)
        finally:
            self.monitor.resume()

    def _run_process(self, item: Item) -> tuple[str, str | None]:
        spec_file = self.state_dir / f"{item.id}.toml"
        spec_file.write_text(item.spec.to_toml())
        before = set(self.runs_root.glob("*"))
        plan = self._plan(item)  # before the run's process starts: never competing with its timing
        env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
        with self._proc_lock:
            self.proc = subprocess.Popen([sys.executable, "-m", "rishw", "run", str(spec_file), "--config",
                                          str(self.chamber_file), "--out", str(self.runs_root), "--json"],
                                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, text=True)
            if self._pending is not None:  # aborted while it was starting
                self.proc.send_signal(self._pending)
        said: deque[str] = deque(maxlen=1)
        relay = threading.Thread(target=_relay, args=(self.proc.stderr, said), name="run stderr", daemon=True)
        relay.start()
        self.hub.publish("started", item=item.id, name=item.spec.name, plan=item.spec.plan)
        log.info("session started", id=item.id, name=item.spec.name, pid=self.proc.pid)
        try:
            run_dir = self._follow(before, plan)
        finally:
            code = self.proc.wait()
            relay.join(5.0)
            with self._proc_lock:
                self.proc, self._pending = None, None
        run_dir = run_dir or _new_run(self.runs_root, before)
        if run_dir is not None and self._table_stopped_by.get("event") != STOPPED:  # began, never confirmed
            self.secured_how = self._secure()
        self._secured.set()
        summary = _summary(run_dir)
        why = f": {said[0]}" if said and code > 0 else ""  # a run refused says why in its last line; a killed one not
        ended = (summary or {}).get("ended") or f"failed: rishw run exited {code}{why}"
        if self.secured_how:
            ended = f"{ended}; {self.secured_how}"
        if self._ending:  # the daemon's reason first, the run's own when it says more
            ended = self._ending if ended in ("done", self._ending) else f"{self._ending} ({ended})"
        return ended, str(run_dir) if run_dir else None

    def _secure(self) -> str:
        try:
            section = sections_of(configuration.load(self.chamber_file)).get("turntable") or {}
        except Exception as exc:  # noqa: BLE001 - said, whatever it is
            return f"turntable not checked (chamber config: {exc}): check it"
        how = secure_turntable(section)
        level = "warning" if how.startswith("turntable standing") else "critical"
        getattr(log, level)("the run's process ended without its log confirming the turntable stopped", turntable=how)
        self.hub.publish("log", level=level, event=f"run ended without a confirmed stop: {how}")
        return how

    def _plan(self, item: Item):
        """The item's plan, as its run builds it: its tables say what the surface shows at each latch."""
        try:
            plan = item.spec.build_plan(configuration.load(self.chamber_file).surface)
        except Exception as exc:  # noqa: BLE001 - the run reports its own errors; the page goes without
            log.warning("no code table for the status page", id=item.id, error=str(exc))
            self.table = None  # not the last run's
            return None
        self._show_table(item.id, None, plan.start_table)
        return plan

    def _show_table(self, item_id: str, step: int | None, table) -> None:
        self.table = {"item": item_id, "step": step, "table": table.tolist()}
        self.hub.publish("table", **self.table)

    def _follow(self, before: set, plan) -> Path | None:
        """The run's live events from its files as they are flushed, until its process ends."""
        run_dir, tails, last_angle = None, {}, 0.0
        ended = False
        while not ended:  # and once more after the process ended: its last lines
            ended = self.proc.poll() is not None
            time.sleep(FOLLOW_S)
            run_dir = run_dir or _new_run(self.runs_root, before)
            if run_dir is None:
                continue
            for stream in ("steps", "readings", "position", "events"):
                tail = tails.setdefault(stream, _Tail(run_dir / f"{stream}.jsonl"))
                new = tail.read()
                if stream == "steps":
                    for r in new:
                        self.hub.publish("step", index=r.get("index"), angle_deg=r.get("angle_deg"),
                                         latched_ns=r.get("latched_ns"))
                        if plan is not None and r.get("latched_ns") is not None:
                            self._show_table(self.table["item"], r["index"], plan.steps[r["plan_index"]].table)
                elif stream == "readings" and any(r["dbm"] for r in new):
                    values = [v for r in new for v in r["dbm"]]
                    self.hub.publish("level", dbm=values[-1], min_dbm=min(values), angle_deg=last_angle)
                elif stream == "position" and new:
                    last_angle = new[-1]["angle_deg"]
                    self.hub.publish("angle", angle_deg=last_angle)
                elif stream == "events":
                    for r in new:
                        if r.get("event") in (STOPPED, UNCONFIRMED) and "why" in r:  # the run's own stop
                            self._table_stopped_by = r
                            self._table_stopped.set()
                        if r.get("level") in ("warning", "error", "critical") or r.get("event") in (
                                "run started", "rotation started", "run ended"):
                            self.hub.publish("log", **{k: v for k, v in r.items() if isinstance(v, (str, int, float))})
        return run_dir


def _relay(stream, said: deque) -> None:
    """The run's stderr on to the daemon's (its journal), keeping the last line said."""
    for line in stream:
        try:
            sys.stderr.write(line)
        except (OSError, ValueError):
            pass
        if line.strip():
            said.append(line.strip())
    stream.close()


class _Tail:
    """The complete lines added to a JSON Lines file since the last read."""

    def __init__(self, path: Path) -> None:
        self.path, self.offset = path, 0

    def read(self) -> list[dict]:
        try:
            with self.path.open("rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        self.offset += end
        out = []
        for line in data[:end].splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out


def _new_run(root: Path, before: set) -> Path | None:
    new = [p for p in root.glob("*") if p not in before and (p / "events.jsonl").exists()]
    return max(new) if new else None


def _summary(run_dir: Path | None) -> dict | None:
    if run_dir is None or not (run_dir / "summary.json").exists():
        return None
    return json.loads((run_dir / "summary.json").read_text())
