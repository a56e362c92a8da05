"""The CAN link process: the CAN adapter, SYNC and the host heartbeat in a process of their own.

Why a process: a thread of the session's process waits for the GIL, and a drive whose consumer
misses our heartbeat for consumer_ms stops itself (0x8130). Beside two CPU hogs the session's
threads once went without the interpreter for 400 ms and the run ended with the drive's stop
while nothing was wrong. Here nothing else runs Python: SYNC and the heartbeat go out on
absolute deadlines at SCHED_FIFO (where permitted) whatever the session is doing.

One process owns the adapter (an slcan serial port has one owner); the driver's canopen runs on
`LinkBus`, a python-can bus whose frames go through a socket pair, newline-delimited JSON:

    host -> link  ["send", id, extended, hex] ["beat", on] ["sync", on, position_cob_id]
                  ["lost"] ["rearm"] ["alive"] ["close"]
    link -> host  ["ready", priority] | ["failed", why]; ["rx", t_ns, id, extended, hex]
                  ["sync", t_ns] ["lost", why] ["heard"] ["stats", heartbeat_max_late_ns, priority]

The link tells the host each SYNC's instant before it sends it (a drive samples at SYNC, so a
TPDO is stamped with the SYNC it answers) and stamps every frame it receives with
CLOCK_MONOTONIC at its arrival. It decides the supervision the host thread used to:
- the drive's heartbeat missing for drive_timeout_ms, or the position TPDO for stale_after_s,
  or an adapter error: the link is lost; our heartbeat is silenced (the drive's consumer then
  stops it even if the host's quick stop never arrives) and the host is told once;
- the host's keepalive missing for host_timeout_ms (its interpreter frozen or starved that
  long is not controlling anything): the same;
- a silenced heartbeat resumes when the drive and the host are both heard again after it
  (commands stay refused by the driver until reset_fault(), which sends "rearm");
- the host gone (its end of the socket closed: an exit, a kill -9): the link exits at once,
  nothing more is sent, and the drive's consumer stops the drive within consumer_ms.
It ignores SIGINT, SIGTERM and SIGHUP: a Ctrl-C reaches the whole process group, and the host
needs the bus to stop the table.

    python -m rishw.realtime.can_link SOCKET_FD CONFIG_JSON
"""

from __future__ import annotations

import json
import os
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time

import can

from rishw.drivers.slcan import open_bus

START_TIMEOUT_S = 15.0  # an interpreter and python-can starting on a loaded 2-core host
WATCH_S = 0.02


class Link:
    """The link process's state and threads: cyclic sender, receiver, writer; the main thread
    reads the host's commands and watches the timeouts."""

    def __init__(self, sock: socket.socket, config: dict) -> None:
        self.sock, self.config = sock, config
        self.node_id = config["node_id"]
        self.sync_ns = config["sync_period_ns"]
        self.beat_ns = config["heartbeat_ms"] * 1_000_000
        self.drive_timeout_ns = config["drive_timeout_ms"] * 1_000_000
        self.stale_ns = round(config["stale_after_s"] * 1e9)
        self.host_timeout_ns = config["host_timeout_ms"] * 1_000_000
        self.bus: can.BusABC | None = None
        self.out: queue.SimpleQueue = queue.SimpleQueue()
        self.closing = threading.Event()
        self.lock = threading.Lock()
        self.beat = "off"  # "on", or "silenced" at silenced_ns by a loss
        self.silenced_ns = 0
        self.lost = False
        self.sync_on = False
        self.position_cob = -1
        self.drive_ns: int | None = None  # the drive's last heartbeat, once watched
        self.stream_ns = self.host_ns = time.monotonic_ns()
        self.max_late_ns = 0
        self.priority = ""

    def open(self) -> None:
        from rishw.priority import raise_thread_priority

        self.priority = raise_thread_priority(fifo=20, why="CAN link: SYNC and host heartbeat")  # inherited
        c = self.config
        self.bus = open_bus(c["interface"], c["channel"], c["bitrate"], **c["bus_kwargs"])
        self.out.put(["ready", self.priority])  # before any frame
        for target in (self._cyclic, self._receive, self._write):
            threading.Thread(target=target, daemon=True).start()

    def lose(self, why: str) -> None:
        with self.lock:
            if self.lost:
                return
            self.lost = True
            self._silence()
        self.out.put(["lost", why])

    def _silence(self) -> None:
        if self.beat == "on":
            self.beat, self.silenced_ns = "silenced", time.monotonic_ns()

    # ------------------------------------------------------------------ threads
    def _cyclic(self) -> None:
        """SYNC every sync period and our heartbeat every heartbeat_ms, on absolute deadlines."""
        heartbeat = can.Message(arbitration_id=0x700 + self.config["host_node_id"], is_extended_id=False,
                                data=bytes([0x05]))  # NMT state operational
        sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
        next_sync = next_beat = time.monotonic_ns()
        while not self.closing.is_set():
            now = time.monotonic_ns()
            try:
                if now >= next_beat:
                    self.max_late_ns = max(self.max_late_ns, now - next_beat)
                    if self.beat == "on":
                        self.bus.send(heartbeat)
                    next_beat = max(next_beat + self.beat_ns, now)  # late: no burst of beats
                if now >= next_sync:
                    if self.sync_on:
                        self.out.put(["sync", time.monotonic_ns()])  # before the answer can arrive
                        self.bus.send(sync)
                    next_sync = max(next_sync + self.sync_ns, now)
            except Exception as exc:  # noqa: BLE001 - the adapter is gone: say so once, keep the schedule
                self.lose(f"CAN send failed ({type(exc).__name__}: {exc})")
                self.closing.wait(0.1)
            self.closing.wait(max(0.0, (min(next_sync, next_beat) - time.monotonic_ns()) / 1e9))

    def _receive(self) -> None:
        while not self.closing.is_set():
            try:
                msg = self.bus.recv(0.1)
            except Exception as exc:  # noqa: BLE001 - an unplugged adapter: lost, and no spin
                self.lose(f"CAN adapter failed ({type(exc).__name__}: {exc})")
                self.closing.wait(0.1)
                continue
            if msg is None or msg.is_error_frame:
                continue
            t = time.monotonic_ns()
            if msg.arbitration_id == 0x700 + self.node_id:
                self.drive_ns = t if self.drive_ns is not None else None
            elif msg.arbitration_id == self.position_cob:
                self.stream_ns = t
            self.out.put(["rx", t, msg.arbitration_id, msg.is_extended_id, bytes(msg.data).hex()])

    def _write(self) -> None:
        """To the host, in order; a host that reads late delays only this thread."""
        while True:
            lines = [self.out.get()]
            while not self.out.empty():
                lines.append(self.out.get())
            try:
                self.sock.sendall("".join(json.dumps(m) + "\n" for m in lines).encode())
            except OSError:
                self.closing.set()
                return

    # ------------------------------------------------------------------ the host's commands, the watch
    def run(self) -> None:
        buffer = b""
        next_stats = time.monotonic_ns()
        while not self.closing.is_set():
            readable, _, _ = select.select([self.sock], [], [], WATCH_S)
            if readable:
                try:
                    chunk = self.sock.recv(65536)
                except OSError:
                    chunk = b""
                if not chunk:
                    return  # the host is gone: nothing more goes out
                now = time.monotonic_ns()
                self.host_ns = now
                buffer += chunk
                *lines, buffer = buffer.split(b"\n")
                for line in lines:
                    if self.command(json.loads(line), now) == "close":
                        return
            self.watch(time.monotonic_ns())
            if time.monotonic_ns() >= next_stats:
                self.out.put(["stats", self.max_late_ns, self.priority])
                next_stats += 1_000_000_000

    def command(self, msg: list, now: int) -> str | None:
        kind = msg[0]
        if kind == "send":
            try:
                self.bus.send(can.Message(arbitration_id=msg[1], is_extended_id=msg[2], data=bytes.fromhex(msg[3])))
            except Exception as exc:  # noqa: BLE001
                self.lose(f"CAN send failed ({type(exc).__name__}: {exc})")
        elif kind == "beat":
            with self.lock:
                self.beat = "on" if msg[1] else "off"
                self.drive_ns = now  # the drive's heartbeat watched from here
        elif kind == "sync":
            self.sync_on, self.position_cob, self.stream_ns = msg[1], msg[2], now
        elif kind == "lost":
            with self.lock:
                self.lost = True
                self._silence()
        elif kind == "rearm":
            self.lost, self.stream_ns = False, now
        return kind

    def watch(self, now: int) -> None:
        drive_ns = self.drive_ns
        if self.beat == "silenced":
            if drive_ns is not None and drive_ns > self.silenced_ns and self.host_ns > self.silenced_ns:
                with self.lock:
                    self.beat = "on"
                self.out.put(["heard"])
            return
        if self.lost or drive_ns is None:
            return
        if now - drive_ns > self.drive_timeout_ns:
            self.lose(f"no heartbeat from the drive for {(now - drive_ns) / 1e6:.0f} ms")
        elif self.sync_on and now - self.stream_ns > self.stale_ns:
            self.lose(f"no position from the drive for {(now - self.stream_ns) / 1e6:.0f} ms")
        elif self.beat == "on" and now - self.host_ns > self.host_timeout_ns:
            self.lose(f"the host's keepalive missing for {(now - self.host_ns) / 1e6:.0f} ms "
                      f"(host_timeout_ms {self.host_timeout_ns // 1_000_000})")

    def shutdown(self) -> None:
        self.closing.set()
        if self.bus is not None:
            self.bus.shutdown()


class LinkBus(can.BusABC):
    """The host's side: a python-can bus for canopen whose frames go through the link process.
    A received frame's `timestamp` is its arrival in CLOCK_MONOTONIC seconds; the link's other
    messages go to `on_event(kind, *args)`, in the receive thread, in order with the frames."""

    def __init__(self, channel: str, *, on_event, interface: str, bitrate: int, bus_kwargs: dict,
                 **config) -> None:
        self.on_event = on_event
        self._send_lock = threading.Lock()
        self._buffer, self._lines = b"", []
        ours, theirs = socket.socketpair()
        config |= {"channel": channel, "interface": interface, "bitrate": bitrate, "bus_kwargs": bus_kwargs}
        debug = os.environ.get("RISHW_DEBUG") == "1"
        self._proc = subprocess.Popen([sys.executable, "-m", "rishw.realtime.can_link", str(theirs.fileno()),
                                       json.dumps(config)], pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=None if debug else subprocess.DEVNULL)
        theirs.close()
        self._sock = ours
        deadline = time.monotonic() + START_TIMEOUT_S
        try:
            msg = None
            while msg is None or msg[0] not in ("ready", "failed"):
                if time.monotonic() > deadline:
                    raise can.CanInitializationError(f"the CAN link process did not start within "
                                                     f"{START_TIMEOUT_S:g} s")
                msg = self._next(deadline - time.monotonic())
            if msg[0] == "failed":
                raise can.CanInitializationError(msg[1])
        except can.CanError:
            self._end()
            raise
        self.priority = msg[1]
        super().__init__(channel=channel)
        self.channel_info = f"{interface} {channel} (CAN link process {self._proc.pid})"

    def _next(self, timeout: float | None) -> list | None:
        """The link's next message within timeout, or None; an ended link is an error."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._lines:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not select.select([self._sock], [], [], wait)[0]:
                return None
            try:
                chunk = self._sock.recv(65536)
            except OSError as exc:  # reset: it died with our frames unread
                chunk, why = b"", f"; {exc}"
            else:
                why = ""
            if not chunk:
                raise can.CanOperationError(f"the CAN link process ended (exit code {self._proc.poll()}{why})")
            *lines, self._buffer = (self._buffer + chunk).split(b"\n")
            self._lines = lines
        return json.loads(self._lines.pop(0))

    def _recv_internal(self, timeout: float | None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._next(None if deadline is None else deadline - time.monotonic())
            if msg is None:
                return None, False
            if msg[0] == "rx":
                _, t_ns, arbitration_id, extended, data = msg
                return can.Message(timestamp=t_ns / 1e9, arbitration_id=arbitration_id, is_extended_id=extended,
                                   data=bytes.fromhex(data), channel=self.channel_info), False
            self.on_event(*msg)

    def tell(self, *msg) -> None:
        try:
            with self._send_lock:
                self._sock.sendall((json.dumps(msg) + "\n").encode())
        except OSError as exc:
            raise can.CanOperationError(f"the CAN link process is gone ({exc})") from None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.tell("send", msg.arbitration_id, msg.is_extended_id, bytes(msg.data).hex())

    def _end(self) -> None:
        try:
            self.tell("close")
        except can.CanOperationError:
            pass
        self._sock.close()
        try:
            self._proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    def shutdown(self) -> None:
        if not self._is_shutdown:
            super().shutdown()
            self._end()


def main(fd: int, config: dict) -> int:
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    sock = socket.socket(fileno=fd)
    link = Link(sock, config)
    try:
        link.open()
    except Exception as exc:  # noqa: BLE001 - told to the host as its one line
        sock.sendall((json.dumps(["failed", f"{type(exc).__name__}: {exc}"]) + "\n").encode())
        return 1
    try:
        link.run()
    finally:
        link.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]), json.loads(sys.argv[2])))
