"""The CAN bus of a turntable: python-can's, with an slcan adapter read in whole chunks.

python-can 4.6 (4.6.1 is the newest the registries here have) reads an slcan adapter one byte
per call, a select and a read, each of which gives up the GIL: some 50 for each frame. A thread
that gives the GIL up that often waits for it again each time another thread of the process
computes (up to the 5 ms switch interval), so on a busy host the receive thread fell behind the
stream it reads: the drive's heartbeat, waiting in the socket's buffer, was taken for missing
("no heartbeat from the drive for 803 ms") and the answer to a stop came too late. `SlcanBus`
takes every byte waiting in one read (as python-can's own fix does, hardbyte/python-can#2028,
not yet released); every other interface is python-can's own.
"""

from __future__ import annotations

import os
import select
import time

import can
from can.interfaces.slcan import slcanBus

from rishw.drivers.bridge import send_at_once

READ_SIZE = 65536


def open_bus(interface: str, channel: str, bitrate: int, **kwargs) -> can.BusABC:
    """python-can's bus for `interface`, an slcan one read in chunks; TCP_NODELAY where it is a socket."""
    bus = SlcanBus(channel, bitrate=bitrate, **kwargs) if interface == "slcan" else \
        can.Bus(interface=interface, channel=channel, bitrate=bitrate, **kwargs)
    send_at_once(bus)  # an slcan adapter behind a TCP bridge: SYNC and heartbeat back to back
    return bus


class SlcanBus(slcanBus):
    """slcanBus whose `_read` takes all that is waiting at once; a port without a descriptor
    (pyserial's loop://, rfc2217://, which buffer in Python) is read as python-can reads it."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        try:
            self._fd = self.serialPortOrig.fileno()
        except (AttributeError, NotImplementedError, OSError, ValueError):
            self._fd = None

    def _read(self, timeout: float | None) -> str | None:
        """One reply or frame with its terminator (CR, or BEL for an error), as slcanBus returns it."""
        fd = getattr(self, "_fd", None)  # None while the base class opens the adapter
        if fd is None:
            return super()._read(timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            ends = [i for i in (self._buffer.find(self._OK), self._buffer.find(self._ERROR)) if i >= 0]
            if ends:
                end = min(ends) + 1
                line = self._buffer[:end].decode()
                del self._buffer[:end]
                return line
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                if not select.select([fd], [], [], left)[0]:
                    return None
                chunk = os.read(fd, READ_SIZE)
            except BlockingIOError:
                continue
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"Could not read from serial device: {exc}") from exc
            if not chunk:
                raise can.CanOperationError("Could not read from serial device: the adapter closed the connection")
            self._buffer.extend(chunk)
