"""rishw.drivers.slcan: an slcan adapter read in whole chunks, frame for frame as python-can
reads it, over pyserial's socket:// and a pty (a USB adapter's serial port)."""

import contextlib
import os
import select
import socket
import threading
import time

import can
import pytest

from rishw.drivers.slcan import SlcanBus, open_bus

FRAMES = [b"t7011" + b"05\r", b"t18180102030405060708\r", b"T1234567820A0B\r", b"t0800\r"]


def _expected():
    return [(0x701, False, b"\x05"), (0x181, False, bytes(range(1, 9))), (0x12345678, True, b"\x0a\x0b"),
            (0x080, False, b"")]


@pytest.fixture(params=["socket", "pty"])
def adapter(request):
    """(channel, send): an adapter's end that sends bytes to the bus; it takes what the bus writes."""
    if request.param == "socket":
        server = socket.create_server(("127.0.0.1", 0))
        accepted = []
        threading.Thread(target=lambda: accepted.append(server.accept()[0]), daemon=True).start()
        channel = f"socket://127.0.0.1:{server.getsockname()[1]}"

        def send(data: bytes) -> None:
            deadline = time.monotonic() + 5
            while not accepted:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            accepted[0].sendall(data)
        yield channel, send
        for conn in accepted:
            conn.close()
        server.close()
    else:
        master, slave = os.openpty()
        yield os.ttyname(slave), lambda data: os.write(master, data)
        os.close(master)
        os.close(slave)


def _bus(channel: str) -> can.BusABC:
    bus = open_bus("slcan", channel, 1_000_000, sleep_after_open=0)
    assert isinstance(bus, SlcanBus) and bus._fd is not None
    return bus


def test_frames_split_anyhow_or_many_at_once_are_read_as_python_can_reads_them(adapter):
    channel, send = adapter
    bus = _bus(channel)
    try:
        stream = b"".join(FRAMES)
        send(stream[:3])  # a frame in pieces, then the rest and three more in one chunk
        assert bus.recv(timeout=0.05) is None
        send(stream[3:])
        got = [bus.recv(timeout=2.0) for _ in FRAMES]
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == _expected()
        assert bus.recv(timeout=0.0) is None
    finally:
        bus.shutdown()


def test_a_bell_is_an_error_reply_and_a_garbled_line_is_dropped_not_a_hang(adapter):
    channel, send = adapter
    bus = _bus(channel)
    try:
        send(b"\a" + b"t70\xff105\r" + FRAMES[0])  # a refusal, a garbled frame, a frame
        assert bus._read(1.0) == "\a"  # what slcanBus returns for the adapter's refusal
        assert bus.recv(timeout=1.0).arbitration_id == 0x701, "the garbled line dropped, not blocking the rest"
        began = time.monotonic()
        assert bus.recv(timeout=0.2) is None and time.monotonic() - began < 1.0
    finally:
        bus.shutdown()


def test_a_socket_adapter_that_closes_is_a_can_error():
    server = socket.create_server(("127.0.0.1", 0))
    bus = _bus(f"socket://127.0.0.1:{server.getsockname()[1]}")
    try:
        conn, _ = server.accept()
        conn.close()
        with pytest.raises(can.CanOperationError, match="Could not read from serial device"):  # closed, or reset
            bus.recv(timeout=2.0)
    finally:
        server.close()
        with contextlib.suppress(can.CanError):
            bus.shutdown()  # its "close channel" cannot be written any more


def test_what_is_waiting_is_taken_in_one_read_not_byte_by_byte(adapter, monkeypatch):
    """The point of SlcanBus: python-can 4.6 makes two calls that give up the GIL per byte."""
    channel, send = adapter
    bus = _bus(channel)
    reads = []
    real_read = os.read
    monkeypatch.setattr(os, "read", lambda fd, n: reads.append(fd) or real_read(fd, n))
    try:
        send(b"".join(FRAMES))
        deadline = time.monotonic() + 2
        while not select.select([bus._fd], [], [], 0.01)[0]:
            assert time.monotonic() < deadline
        time.sleep(0.05)  # all of it arrived
        assert [bus.recv(timeout=1.0) is not None for _ in FRAMES] == [True] * len(FRAMES)
        assert reads.count(bus._fd) == 1, reads
    finally:
        monkeypatch.undo()
        bus.shutdown()


@pytest.fixture(params=["socket", "pty"])
def stalled_adapter(request):
    """The channel of an adapter that takes no byte the bus writes (a hung USB adapter, a stuck bridge)."""
    if request.param == "socket":
        server = socket.socket()
        server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # small buffers: full after few frames
        server.bind(("127.0.0.1", 0))
        server.listen()
        accepted = []
        threading.Thread(target=lambda: accepted.append(server.accept()[0]), daemon=True).start()
        yield f"socket://127.0.0.1:{server.getsockname()[1]}"
        for conn in accepted:
            conn.close()
        server.close()
    else:
        master, slave = os.openpty()
        yield os.ttyname(slave)
        os.close(master)
        os.close(slave)


def test_a_write_the_adapter_never_takes_gives_up_in_bounded_time(stalled_adapter):
    """python-can's write has no timeout and drains each frame: a stalled adapter blocked a stop forever."""
    from rishw.drivers.slcan import WRITE_TIMEOUT_S
    bus = _bus(stalled_adapter)
    if stalled_adapter.startswith("socket://"):
        bus.serialPortOrig._socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    frame = can.Message(arbitration_id=0x601, data=bytes(8), is_extended_id=False)
    try:
        for sent in range(200_000):
            began = time.monotonic()
            try:
                bus.send(frame)
            except can.CanOperationError as exc:
                took = time.monotonic() - began
                assert "took nothing" in str(exc)
                break
        else:
            pytest.fail("the adapter took 200,000 frames")
        assert sent > 0, "the first frames fit in the buffers"
        assert WRITE_TIMEOUT_S - 0.01 <= took < WRITE_TIMEOUT_S + 2.0
    finally:
        began = time.monotonic()
        with contextlib.suppress(can.CanError):
            bus.shutdown()  # its "close channel" refused too, as a rule: the port is closed all the same
        assert time.monotonic() - began < WRITE_TIMEOUT_S + 2.0
        assert not bus.serialPortOrig.is_open
