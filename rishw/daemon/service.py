"""The service shell: the daemon object, its sockets, signals and systemd notifications.

The Unix socket is bound here with mode 0600 and handed to uvicorn (which would make it 0666);
the TCP listener is loopback only unless allowed, and needs the bearer token. SIGTERM (and
SIGINT) abort the running session safely (turntable stopped, run files complete) and end the
service within SHUTDOWN_S; SIGHUP reloads the chamber config for the probes. READY,
STATUS and WATCHDOG go to $NOTIFY_SOCKET as datagrams (sdnotify's way, no compiled
dependency); the watchdog is fed from the main loop, and only while the worker and the
instrument monitor are alive.
"""

from __future__ import annotations

import asyncio
import ipaddress
import os
import signal
import socket
import stat
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import structlog
import uvicorn

from rishw import config as configuration
from rishw.daemon.app import make_app
from rishw.daemon.events import EventHub
from rishw.daemon.instruments import InstrumentMonitor
from rishw.daemon.queue import SessionQueue
from rishw.daemon.worker import Worker
from rishw.errors import ConfigError
from rishw.session.instruments import sections_of

log = structlog.get_logger("rishw.daemon")

SHUTDOWN_S = 5.0


def notify(message: str) -> None:
    """One datagram to systemd's notify socket, if there is one; errors are ignored."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(message.encode(), address)
    except OSError:
        pass


class Daemon:
    def __init__(self, runs_root: Path, emulated_endpoints: dict | None, chamber_file: Path,
                 state_dir: Path) -> None:
        self.runs_root = runs_root
        self.emulated = emulated_endpoints
        self.chamber_file = chamber_file
        self.started = time.time()
        self.queue = SessionQueue()
        self.hub = EventHub()
        self.monitor = InstrumentMonitor(self._sections(),
                                         lambda name, state: self.hub.publish("instrument", name=name, **state))
        self.worker = Worker(self.queue, self.hub, self.monitor, chamber_file, runs_root, state_dir)
        self._closing = False

    def _sections(self) -> dict:
        return sections_of(configuration.load(self.chamber_file))

    def start(self) -> None:
        self.monitor.start()
        self.worker.start()

    def reload(self) -> None:
        """SIGHUP: the chamber config read again for the probes and the soft-limit check (each
        session's `rishw run` reads the file itself as it starts)."""
        try:
            self.monitor.reload(self._sections())
            log.info("chamber config reloaded", config=str(self.chamber_file))
        except ConfigError as exc:
            log.error("chamber config not reloaded: the probes keep the old one, but a session reads the file "
                      "as it starts, so fix it before the next", error=str(exc))

    def check(self, spec) -> None:
        """A submission against the chamber, as far as it is known: the turntable's soft limits."""
        limits = self.monitor.snapshot()["turntable"].get("limits")
        if limits:
            spec.check_motion(limits["min_deg"], limits["max_deg"], limits["max_speed_deg_s"])

    def healthy(self) -> bool:
        return self.worker.alive() and self.monitor.alive()

    def status(self) -> dict:
        q = self.queue.snapshot()
        return {"uptime_s": round(time.time() - self.started, 1), "healthy": self.healthy(),
                "queue": {"state": "running" if self.worker.running_queue else "stopped",
                          "stopped_because": self.worker.stopped_because, "length": len(q["items"]),
                          "uid": q["uid"]},
                "running": q["running"], "table": self.worker.table, "instruments": self.monitor.snapshot(),
                "emulated": self.emulated, "runs": str(self.runs_root)}

    def close(self) -> None:
        """Within SHUTDOWN_S of the signal: the run ended (its own 4 s), the probes stopped first
        (none starts as the run ends), the event streams ended last (their "finished" said)."""
        if self._closing:
            return
        self._closing = True
        deadline = time.monotonic() + SHUTDOWN_S - 0.5
        self.monitor.stop()
        self.worker.close(SHUTDOWN_S - 1.0)
        self.monitor.close(max(0.0, deadline - time.monotonic()))
        self.hub.close()


def unix_listener(path: str) -> socket.socket:
    path = os.path.abspath(path)
    if os.path.lexists(path) and not stat.S_ISSOCK(os.lstat(path).st_mode):
        raise ConfigError(f"--socket {path}: a file that is not a socket is there; give another path")
    if os.path.exists(path):
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(path)
        except OSError:
            os.unlink(path)  # a stale socket of a daemon that died
        else:
            raise ConfigError(f"--socket {path}: another daemon is listening there; stop it or give another path")
        finally:
            probe.close()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)
    try:
        sock.bind(path)
    except OSError as exc:
        raise ConfigError(f"--socket {path}: cannot bind ({exc.strerror})") from None
    finally:
        os.umask(old)
    os.chmod(path, 0o600)
    sock.listen(64)
    return sock


def tcp_listener(listen: str, allow_remote: bool) -> socket.socket:
    host, _, port = listen.rpartition(":")
    try:
        address = ipaddress.ip_address(host.strip("[]"))
        port_number = int(port)
        if not 1 <= port_number <= 65535:
            raise ValueError(port)
    except ValueError:
        raise ConfigError(f"--listen {listen!r}: give ADDRESS:PORT, e.g. 127.0.0.1:8765") from None
    if not address.is_loopback and not allow_remote:
        raise ConfigError(f"--listen {listen}: {address} is not a loopback address; the API moves hardware, so "
                          f"give --allow-remote to listen beyond this machine")
    sock = socket.socket(socket.AF_INET6 if address.version == 6 else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((str(address), port_number))
    except OSError as exc:
        raise ConfigError(f"--listen {listen}: cannot bind ({exc.strerror})") from None
    sock.listen(64)
    return sock


class _Server(uvicorn.Server):
    """uvicorn's server without its signal handlers: ours end the session safely first."""

    def install_signal_handlers(self) -> None:  # uvicorn < 0.29
        pass

    def capture_signals(self):  # uvicorn >= 0.29
        from contextlib import nullcontext
        return nullcontext()


async def _main_loop(servers: list[_Server], daemon: Daemon, stop: asyncio.Event) -> None:
    watchdog_us = int(os.environ.get("WATCHDOG_USEC", "0") or 0)
    period = watchdog_us / 2e6 if watchdog_us else 1.0
    notify("READY=1\nSTATUS=listening")
    log.info("daemon ready")
    last_status = None
    while not stop.is_set():
        try:
            await asyncio.wait_for(stop.wait(), period)
        except asyncio.TimeoutError:
            pass
        if daemon.healthy() and watchdog_us:
            notify("WATCHDOG=1")
        running = daemon.queue.running
        status = f"STATUS=running {running.spec.name}" if running else f"STATUS=idle, {len(daemon.queue.items)} queued"
        if status != last_status:
            notify(status)
            last_status = status
    notify("STOPPING=1")
    for server in servers:
        server.should_exit = True


def serve(daemon: Daemon, listeners: list[tuple[socket.socket, str | None]]) -> int:
    async def run() -> int:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        reason = []

        def on_signal(sig: int) -> None:
            if reason:
                return
            reason.append(signal.Signals(sig).name)
            log.warning("daemon stopping", signal=reason[0])
            loop.run_in_executor(None, _close_then, daemon, loop, stop)

        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, on_signal, sig)
        loop.add_signal_handler(signal.SIGHUP, lambda: loop.run_in_executor(None, daemon.reload))
        servers = []
        for sock, token in listeners:
            cfg = uvicorn.Config(make_app(daemon, token), log_config=None, access_log=False,
                                 timeout_graceful_shutdown=0.5, lifespan="off")
            servers.append(_Server(cfg))
        tasks = [asyncio.create_task(s.serve(sockets=[sock])) for s, (sock, _) in zip(servers, listeners)]
        while not all(s.started for s in servers):
            if any(t.done() for t in tasks):
                break
            await asyncio.sleep(0.02)
        await _main_loop(servers, daemon, stop)
        await asyncio.gather(*tasks, return_exceptions=True)
        return 0
    return asyncio.run(run())


def _close_then(daemon: Daemon, loop, stop: asyncio.Event) -> None:
    try:
        daemon.close()
    except Exception as exc:  # noqa: BLE001 - the service ends all the same
        log.critical("daemon stop failed; the service ends: check the turntable", error=f"{type(exc).__name__}: {exc}")
    finally:
        loop.call_soon_threadsafe(stop.set)


def run_daemon(config_path: str | None, emulated: bool, socket_path: str | None, listen: str | None,
               token_file: str | None, allow_remote: bool, runs_root: Path) -> int:
    from rishw.emulators.process import emulator

    if listen and not token_file:
        raise ConfigError("--listen needs --token-file FILE (every request then needs its token)")
    token = None
    if token_file:
        try:
            token = Path(token_file).read_text().strip()
        except OSError as exc:
            raise ConfigError(f"--token-file {token_file}: cannot read it ({exc.strerror})") from None
        if len(token) < 16:
            raise ConfigError(f"--token-file {token_file}: the token must be 16 characters or more")
    if emulated == bool(config_path):  # before any socket is bound: an error leaves nothing behind
        raise ConfigError("give --config chamber.toml (its [ris], [turntable] and [powermeter]) or --emulated"
                          + (", not both (the daemon's emulated chamber writes its own chamber config)" if emulated
                             else ""))
    listeners = []
    with ExitStack() as stack:
        work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rishw-daemon-")))
        unix_path = os.path.abspath(socket_path or "rishw.sock") if socket_path or not listen else None
        if unix_path:
            listeners.append((unix_listener(unix_path), None))
        if listen:
            listeners.append((tcp_listener(listen, allow_remote), token))
        endpoints = None
        if emulated:
            chamber_file = work / "chamber.toml"
            endpoints, _ = stack.enter_context(emulator("--chamber-config", str(chamber_file)))
        else:
            chamber_file = Path(config_path).resolve()
            configuration.load(chamber_file)  # a bad config is one line now, not at the first session
        daemon = Daemon(runs_root.resolve(), endpoints, chamber_file, work)
        daemon.start()
        try:
            return serve(daemon, listeners)
        finally:
            daemon.close()
            for sock, _ in listeners:
                sock.close()
            if unix_path:
                try:
                    os.unlink(unix_path)
                except OSError:
                    pass
