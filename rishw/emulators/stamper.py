"""The emulated bridge's receive stamps: a process of its own reads the host's TCP connection as
bytes arrive and hands them on with the kernel's receive stamp (SO_TIMESTAMPNS) of each read,
as a UART's receive FIFO with a hardware timestamp would.

Why a process: the kernel merges a TCP segment into the one still unread before it and keeps
the later stamp, so a reader that falls one frame behind gives the first frame the second's
arrival (beside two CPU hogs, 16-36 of 2000 host-timed 5 ms steps were modelled 0.3-5 ms
late while written on time). The emulator's threads share one interpreter with
every emulated instrument and fall behind under load; this process does nothing else and runs
at SCHED_FIFO where permitted.

Over a unix SOCK_SEQPACKET pair: the emulator sends b"c" + generation (uint32) with the
connection's descriptor (SCM_RIGHTS); this process answers one record per read, HEADER
(arrival in CLOCK_MONOTONIC ns, generation) + the bytes; a record without bytes: the host
closed. It ends when the emulator's end closes.

    python -m rishw.emulators.stamper CONTROL_FD
"""

from __future__ import annotations

import os
import select
import socket
import struct
import sys
import time

HEADER = struct.Struct("<qI")
HANDOVER = struct.Struct("<cI")
READ_SIZE = 4096
PRIORITY = 50
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; SCM_TIMESTAMPNS has the same value
TIMESPEC = struct.Struct("@qq")


def arrival_ns(ancillary) -> int:
    """The kernel's stamp of the last bytes read (CLOCK_REALTIME), as CLOCK_MONOTONIC; now if none."""
    now = time.monotonic_ns()
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= TIMESPEC.size:
            sec, nsec = TIMESPEC.unpack_from(data)
            return min(now, sec * 1_000_000_000 + nsec - realtime_offset_ns())
    return now


_offset = (0, None)  # (when measured, CLOCK_REALTIME - CLOCK_MONOTONIC)


def realtime_offset_ns() -> int:
    """CLOCK_REALTIME less CLOCK_MONOTONIC, read afresh at every call (so a step of the wall clock
    counts at once) from adjacent readings; a thread preempted between them would shift the stamp
    by the preemption, so an interrupted reading is tried again, and the last good one used if
    five are."""
    global _offset
    for _ in range(5):
        before, real, after = time.monotonic_ns(), time.time_ns(), time.monotonic_ns()
        if after - before < 20_000:
            _offset = (after, real - (before + after) // 2)
            return _offset[1]
    if _offset[1] is None:
        return real - (before + after) // 2
    return _offset[1]


def run(control_fd: int) -> None:
    try:  # above every other thread of the emulator and of the host, as a receive interrupt is;
        # it runs for microseconds per read
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
    except (AttributeError, OSError):
        pass  # a normal priority still reads far sooner than the emulator's busy threads
    control = socket.socket(fileno=control_fd)
    conn, generation = None, 0
    while True:
        readable, _, _ = select.select([control] + ([conn] if conn is not None else []), [], [])
        if conn is not None and conn in readable:
            try:
                # peeked, handed on, then taken: the bytes are always in the connection or in a
                # record, so the emulator can tell a reading to wait for them (World.input_waiting)
                data, ancillary, _, _ = conn.recvmsg(READ_SIZE, socket.CMSG_SPACE(TIMESPEC.size), socket.MSG_PEEK)
            except BlockingIOError:
                data, ancillary = None, []
            except OSError:
                data, ancillary = b"", []
            if data is not None:
                try:
                    control.send(HEADER.pack(arrival_ns(ancillary), generation) + data)
                except OSError:
                    return  # the emulator is gone
                try:
                    conn.recv(len(data))
                except OSError:
                    pass  # reset meanwhile (its bytes with it): the next peek says so
                if not data:
                    conn.close()
                    conn = None
        if control in readable:
            try:
                msg, fds, _, _ = socket.recv_fds(control, HANDOVER.size, 1)
            except OSError:
                return  # the emulator is gone
            if not msg:
                return  # the emulator is gone
            if not fds:
                continue
            if conn is not None:
                conn.close()
            conn, generation = socket.socket(fileno=fds[0]), HANDOVER.unpack(msg)[1]
            conn.setblocking(False)
            conn.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)


if __name__ == "__main__":
    run(int(sys.argv[1]))
