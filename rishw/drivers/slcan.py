"""The CAN bus of a turntable: python-can's, with an slcan adapter read in whole chunks.

python-can 4.6 (4.6.1 is the newest the registries here have) reads an slcan adapter one byte
per call, a select and a read, each of which gives up the GIL: some 50 for each frame. A thread
that gives the GIL up that often waits for it again each time another thread of the process
computes (up to the 5 ms switch interval), so on a busy host the receive thread fell behind the
stream it reads: the drive's heartbeat, waiting in the socket's buffer, was taken for missing
("no heartbeat from the drive for 803 ms") and the answer to a stop came too late. `SlcanBus`
takes every byte waiting in one read (as python-can's own fix does, hardbyte/python-can#2028,
not yet released); every other interface is python-can's own.

It also bounds each write: python-can writes an slcan frame with no write timeout and then waits
(tcdrain) until the port has sent it, so an adapter that stops taking bytes blocked the thread
that sends a stop, without end. pyserial's own write timeout will not do: it raises after a
complete write if its thread got the GIL back late (it checks the clock after each write), which
on a busy host would kill the heartbeat producer over nothing.
"""

from __future__ import annotations

import os
import select
import time

import can
import structlog
from can.interfaces.slcan import slcanBus
from serial import serialposix
from serial.urlhandler import protocol_socket

from rishw.drivers.bridge import send_at_once
from rishw.drivers.port_write import ready, write_bounded

log = structlog.get_logger("rishw.drivers.slcan")
READ_SIZE = 65536
WRITE_TIMEOUT_S = 0.25  # the port took no byte for this long: a stalled adapter. A busy 115200-baud
#                        UART frees room for a frame every few ms; the drive's consumer (400 ms) is the backstop.
FRAME_TIMEOUT_S = 1.0  # nor does a frame that goes out a byte at a time for this long


def open_bus(interface: str, channel: str, bitrate: int, **kwargs) -> can.BusABC:
    """python-can's bus for `interface`, an slcan one read in chunks; TCP_NODELAY where it is a socket."""
    bus = SlcanBus(channel, bitrate=bitrate, **kwargs) if interface == "slcan" else \
        can.Bus(interface=interface, channel=channel, bitrate=bitrate, **kwargs)
    send_at_once(bus)  # an slcan adapter behind a TCP bridge: SYNC and heartbeat back to back
    return bus


class SlcanBus(slcanBus):
    """slcanBus whose `_read` takes all that is waiting at once, from a posix serial port or a
    socket:// one; any other pyserial port (loop://, rfc2217://, spy://, which read or log in
    Python) is read as python-can reads it. On the fast path a line that is not ASCII (a garbled
    byte) is dropped, not left to block every later read (python-can's read keeps it in its buffer).
    A write on that path gives up after WRITE_TIMEOUT_S in which the port took nothing."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._fd = self._port_fd()

    def _port_fd(self) -> int | None:
        port = self.serialPortOrig
        return port.fileno() if type(port) in (serialposix.Serial, protocol_socket.Serial) and port.is_open else None

    def shutdown(self) -> None:
        self._fd = None  # a receive thread still in _read must not read a descriptor reused by then
        try:
            super().shutdown()  # writes "close channel", then closes the port
        finally:
            if self.serialPortOrig.is_open:  # an adapter that took no "close channel" is closed all the same
                self.serialPortOrig.close()

    def _write(self, string: str) -> None:
        if self._port_fd() is None:  # also for what the base class writes as it opens the adapter
            return super()._write(string)
        # No lock, as in python-can: a frame is one os.write unless the port is all but full, and
        # a lock would make the SYNC thread (SCHED_FIFO) wait for a preempted SDO caller.
        try:
            why = write_bounded(self._port_fd, string.encode() + self.LINE_TERMINATOR, WRITE_TIMEOUT_S,
                                FRAME_TIMEOUT_S)
        except OSError as exc:
            raise can.CanOperationError(f"Could not write to serial device: {exc}") from exc
        if why is not None:
            raise can.CanOperationError(f"Could not write to serial device: {why}")

    def _read(self, timeout: float | None) -> str | None:
        """One reply or frame with its terminator (CR, or BEL for an error), as slcanBus returns it."""
        if getattr(self, "_fd", None) is None:  # not yet set while the base class opens the adapter
            return super()._read(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            line = self._take_line()
            if line is not None:
                return line
            fd = self._fd
            if fd is None or not self.serialPortOrig.is_open:
                raise can.CanOperationError("Could not read from serial device: the bus is shut down")
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                if not ready(fd, select.POLLIN, left):
                    return None
                chunk = os.read(fd, READ_SIZE)
            except BlockingIOError:
                continue
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"Could not read from serial device: {exc}") from exc
            if not chunk:
                raise can.CanOperationError("Could not read from serial device: the adapter closed the connection")
            self._buffer.extend(chunk)

    def _take_line(self) -> str | None:
        while True:
            cr = self._buffer.find(self._OK)
            bell = self._buffer.find(self._ERROR, 0, None if cr < 0 else cr)
            end = (bell if bell >= 0 else cr) + 1
            if end == 0:
                return None
            line = bytes(self._buffer[:end])
            del self._buffer[:end]
            try:
                return line.decode("ascii")
            except UnicodeDecodeError:
                log.warning("slcan line dropped: not ASCII", line=line[:40].hex())
