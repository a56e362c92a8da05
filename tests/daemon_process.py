"""The daemon as the tests start it: `rishw daemon --emulated` on a socket of the test's own."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from rishw.client import Client, DaemonError

SESSION = {"name": "daemon-test", "plan": "row-by-row", "from_deg": 0.0, "to_deg": 10.0, "speed_deg_s": 5.0,
           "clock_history_s": 3.0}


class DaemonProcess(subprocess.Popen):
    """A daemon whose stderr is read as it comes: left unread, a pipe that filled (64 KB) would
    block every thread of the daemon and of its runs that logs (a module logs about 15 KB today)."""

    def __init__(self, args: list[str]) -> None:
        super().__init__(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self._lines: list[str] = []
        self._reader = threading.Thread(target=self._lines.extend, args=(self.stderr,), daemon=True)
        self._reader.start()

    def stderr_text(self, timeout: float = 5.0) -> str:
        """What it wrote; all of it once it has exited (its children may hold the pipe a while)."""
        if self.poll() is not None:
            self._reader.join(timeout)
        return "".join(self._lines)


def run_daemon(*args: str) -> DaemonProcess:
    return DaemonProcess([sys.executable, "-m", "rishw", "daemon", *args])


def start_daemon(tmp: Path, *extra: str) -> DaemonProcess:
    return run_daemon("--emulated", "--socket", str(tmp / "d.sock"), "--runs", str(tmp / "runs"), *extra)


def ready(proc: subprocess.Popen, sock: Path, timeout: float = 60.0) -> Client:
    """Until the API answers and every instrument has been found (events of the daemon's own)."""
    deadline = time.monotonic() + timeout
    client = Client(socket=str(sock))
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr_text()
        try:
            status = client.status()
            if all(s["connected"] for s in status["instruments"].values()):
                return client
        except DaemonError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"the daemon was not ready within {timeout:g} s")


def stop(proc: DaemonProcess) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return proc.stderr_text()


def turning(client: Client, backdoor, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if backdoor.call("turntable")["velocity_deg_s"] > 4.0:
            return
        queue = client.queue()  # started, or still waiting to be taken (a busy host is slow to take it)
        assert queue["running"] is not None or queue["items"] or client.history(), "the session never started"
        time.sleep(0.02)
    raise AssertionError("the session never started turning")
