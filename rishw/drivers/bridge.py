"""Serial ports behind a serial-to-Ethernet bridge (pyserial's `socket://`): send each write at once.

By Nagle's algorithm a small write made while the bridge has not yet acknowledged the previous
one waits for that ACK, which the bridge may delay: a frame written on time arrives late
(measured on the RIS link: 1.8 % of host-timed 5 ms steps latched 0.3-6.7 ms late while written
on time). pyserial's `socket://` leaves Nagle on, so every link that writes frames sets
TCP_NODELAY: the RIS link, and slcan CAN adapters, whose SYNC, heartbeat and SDO request often
go out back to back.
"""

from __future__ import annotations

import os
import socket
import stat


def send_at_once(port) -> None:
    """TCP_NODELAY on a pyserial port (or a python-can slcan bus's) if it is a TCP socket; else nothing."""
    port = getattr(port, "serialPortOrig", port)  # python-can's slcan bus keeps its pyserial port there
    try:
        fd = port.fileno()
    except (AttributeError, NotImplementedError, OSError, ValueError):
        return  # a port without a descriptor (a loop:// URL, a virtual bus): nothing to set
    if not isinstance(fd, int) or not stat.S_ISSOCK(os.fstat(fd).st_mode):
        return
    with socket.socket(fileno=os.dup(fd)) as sock:
        if sock.type == socket.SOCK_STREAM and sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
