"""Byte transports of the emulated instruments: a pty (as a USB-serial adapter) and TCP loopback
(as a serial-to-Ethernet bridge), both unpluggable and pluggable again at the same address.

Each port keeps `rx_ns`, the CLOCK_MONOTONIC instant the bytes of its last read arrived: what a
UART or a CAN controller stamps in hardware. Over TCP it is the kernel's receive timestamp
(SO_TIMESTAMPNS) of a read by a process that does nothing else (rishw.emulators.stamper), so a
busy emulator that reads late still acts at the arrival; a pty has none, and its stamp is the
read's own (late by whatever delayed the reading thread).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import tty

from rishw.emulators import stamper


class PtyPort:
    """A pseudo-terminal whose slave is reached through a stable symlink, like /dev/ttyUSB0.

    Unplugging closes both ends (the host's reads and writes fail, as when a USB adapter is
    pulled); plugging in makes a new pty behind the same symlink.
    """

    def __init__(self, link_path: str) -> None:
        self.link_path = link_path
        self.master = self._slave = None
        self.overruns = 0  # bytes dropped because nobody read the host side
        self.rx_ns = time.monotonic_ns()
        self.plug()

    @property
    def address(self) -> str:
        return self.link_path

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def plug(self) -> None:
        if self.plugged:
            return
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: a UART passes bytes as they are
        os.set_blocking(master, False)
        tmp = f"{self.link_path}.new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.link_path)
        self.master, self._slave = master, slave

    def unplug(self) -> None:
        if not self.plugged:
            return
        for fd in (self.master, self._slave):
            os.close(fd)
        self.master = self._slave = None
        if os.path.lexists(self.link_path):
            os.unlink(self.link_path)

    def fds(self) -> list[int]:
        return [self.master] if self.plugged else []

    def input_fds(self) -> list[int]:
        """Where bytes from the host may wait unread."""
        return self.fds()

    def read(self, fd: int) -> bytes | None:
        """Bytes waiting (b"" if none); None never (a pty master does not see the host close)."""
        try:
            data = os.read(self.master, 65536)
        except BlockingIOError:
            return b""
        self.rx_ns = time.monotonic_ns()
        return data

    def write(self, data: bytes) -> None:
        """A UART does not wait: what the host side has no room for is lost (and counted)."""
        if self.plugged:
            try:
                written = os.write(self.master, data)
            except BlockingIOError:
                written = 0
            self.overruns += len(data) - written

    def close(self) -> None:
        self.unplug()


class TcpPort:
    """TCP loopback: one host connection at a time, at the same port across unplug and plug.

    The host's bytes are read by the stamper process (rishw.emulators.stamper), which stamps
    each read on arrival however busy the emulator is; this side reads its records."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host = host
        self.port = port
        self.listener: socket.socket | None = None
        self.client: socket.socket | None = None
        self.rx_ns = time.monotonic_ns()
        self._stamps, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._stamper = subprocess.Popen([sys.executable, "-m", "rishw.emulators.stamper", str(theirs.fileno())],
                                         pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL)
        theirs.close()
        self._stamps.setblocking(False)
        self._generation = 0  # of the connection: records of an earlier one are stale
        self.plug()

    @property
    def address(self) -> str:
        return f"socket://{self.host}:{self.port}"

    @property
    def plugged(self) -> bool:
        return self.listener is not None

    def plug(self) -> None:
        if self.plugged:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # stamps from the first segment on (a connection inherits it), however late the stamper starts
        s.setsockopt(socket.SOL_SOCKET, stamper.SO_TIMESTAMPNS, 1)
        s.bind((self.host, self.port))
        s.listen(1)
        s.setblocking(False)
        self.port = s.getsockname()[1]
        self.listener = s

    def unplug(self) -> None:
        self._drop_client()
        if self.listener is not None:
            self.listener.close()
            self.listener = None

    def _drop_client(self) -> None:
        client, self.client = self.client, None  # the backdoor's unplug and the reading thread race here
        if client is not None:
            try:
                client.shutdown(socket.SHUT_RDWR)  # the stamper's copy of it too
            except OSError:
                pass
            client.close()

    def fds(self) -> list[int]:
        if not self.plugged:
            return []
        return [self._stamps.fileno()] if self.client is not None else [self.listener.fileno()]

    def input_fds(self) -> list[int]:
        """Where bytes from the host may wait unread: also the connection, before the stamper reads."""
        client = self.client
        return self.fds() + ([client.fileno()] if client is not None else [])

    def read(self, fd: int) -> bytes | None:
        """Bytes waiting; None when the host closed its connection."""
        if self.client is None:
            try:
                conn, _ = self.listener.accept()
            except BlockingIOError:
                return b""
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._generation += 1
            socket.send_fds(self._stamps, [stamper.HANDOVER.pack(b"c", self._generation)], [conn.fileno()])
            self.client = conn
            return b""
        try:
            record = self._stamps.recv(stamper.HEADER.size + stamper.READ_SIZE)
        except BlockingIOError:
            return b""
        rx_ns, generation = stamper.HEADER.unpack_from(record)
        if generation != self._generation:
            return b""  # of a connection already dropped
        if len(record) == stamper.HEADER.size:
            self._drop_client()
            return None
        self.rx_ns = rx_ns
        return record[stamper.HEADER.size:]

    def write(self, data: bytes) -> None:
        if self.client is not None:
            try:
                self.client.settimeout(0.5)  # a host that stops reading is dropped, not waited for
                self.client.sendall(data)
                self.client.setblocking(False)
            except OSError:
                self._drop_client()

    def close(self) -> None:
        self.unplug()
        self._stamps.close()  # the stamper ends with it
        try:
            self._stamper.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self._stamper.kill()
            self._stamper.wait()
