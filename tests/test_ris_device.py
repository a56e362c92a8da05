"""The emulated firmware's semantics, without a transport: as strict as PROTOCOL.md."""

import time

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import firmware_protocol as fp
from rishw.emulators.clock import DeviceClock
from rishw.emulators.ris_device import RisDevice
from rishw.emulators.ris_frontend import RisFrontend
from rishw.emulators.world import SWITCH_AFTER_SEEN_NS, World


@pytest.fixture
def dev():
    return RisDevice(World(), DeviceClock(offset_us=1000.0, drift_ppm=50.0), queue_depth=4)


VECTORS = json.loads((Path(fp.__file__).parent / "vectors.json").read_text())
ROW1 = fp.pack_row([1] * 16, 1)
ROW_A = fp.pack_row([1, 0] * 8, 1)


def one(dev, msg, now=None):
    replies = dev.handle(msg, time.monotonic_ns() if now is None else now)
    assert len(replies) == 1
    return replies[0]


@pytest.mark.parametrize("case", VECTORS["device_errors"], ids=lambda c: c["case"])
def test_refusals_and_their_precedence_as_the_vectors_give_them(case):
    """PROTOCOL.md section 3: each type's checks in order, the first failing one deciding."""
    device = RisDevice(World(), DeviceClock(offset_us=1000.0))
    nak = one(device, fp.decode(bytes.fromhex(case["wire"]), accept=fp.REQUESTS))
    assert isinstance(nak, fp.Nak) and fp.NakCode(nak.code).name == case["nak"] and nak.detail == case["detail"]
    status = one(device, fp.Status(seq=99))
    assert status.dirty_rows() == [] and status.queue_len == 0, "a refused request changes nothing"


def test_stage_then_latch_applies_all_rows_at_once(dev):
    assert isinstance(one(dev, fp.WriteRow(row=2, data=ROW1, seq=1)), fp.Ack)
    assert isinstance(one(dev, fp.WriteRow(row=5, data=ROW_A, seq=2)), fp.Ack)
    assert not dev.world.table().any(), "staged rows are not visible before a latch"
    assert one(dev, fp.ReadRow(row=2, staged=True, seq=3)).data == ROW1
    assert one(dev, fp.ReadRow(row=2, staged=False, seq=4)).data == b"\x00\x00"
    status = one(dev, fp.Status(seq=5))
    assert status.dirty_rows() == [2, 5]
    ack = one(dev, fp.Latch(seq=6))
    table = dev.world.table()
    assert table[2].all() and list(table[5]) == [1, 0] * 8
    assert len(dev.world.latches) == 1 and dev.world.latches[0]["flips"] == 24
    assert one(dev, fp.Status(seq=7)).last_latch_us == ack.t_us
    assert one(dev, fp.Status(seq=8)).dirty_rows() == []


def test_retransmission_is_not_executed_twice(dev):
    msg = fp.WriteRow(row=0, data=ROW1, latch=True, seq=9)
    first = one(dev, msg)
    again = one(dev, msg)
    assert first == again and dev.counters["retransmits"] == 1 and dev.counters["latches"] == 1
    other = one(dev, fp.WriteRow(row=1, data=ROW1, latch=True, seq=9))  # same seq, new content: a new request
    assert other != first and dev.counters["latches"] == 2


def test_reads_are_answered_afresh_not_from_the_cache(dev):
    now = time.monotonic_ns()
    first = one(dev, fp.Time(seq=11), now)
    again = one(dev, fp.Time(seq=11), now + 5_000_000)  # a new host that happens to reuse the seq
    assert again.t_us - first.t_us in (5000, 5001) and dev.counters["retransmits"] == 0  # 50 ppm fast


def test_write_rows_is_atomic(dev):
    nak = one(dev, fp.WriteRows(rows=((0, ROW1), (16, ROW1)), latch=True, seq=1))
    assert isinstance(nak, fp.Nak) and nak.code == fp.NakCode.ROW_OUT_OF_RANGE and nak.detail == 16
    assert not dev.dirty and not dev.world.table().any()
    nak = one(dev, fp.WriteRows(rows=((0, ROW1), (0, ROW_A)), seq=2))
    assert nak.code == fp.NakCode.INVALID_ARGUMENT
    nak = one(dev, fp.WriteRows(rows=((3, b"\x00"),), seq=3))
    assert nak.code == fp.NakCode.BAD_ROW_DATA
    assert one(dev, fp.WriteRows(rows=(), seq=4)).code == fp.NakCode.BAD_LENGTH


def test_reply_types_and_table_crc(dev):
    assert one(dev, fp.Ack(acked_type=1, t_us=0, seq=1)).code == fp.NakCode.UNKNOWN_TYPE
    one(dev, fp.WriteRows(rows=tuple((m, ROW_A) for m in range(16)), latch=True, seq=2))
    crc = one(dev, fp.TableCrc(seq=3)).crc
    assert crc == fp.table_crc([ROW_A] * 16)


def test_latch_at_and_schedule_run_on_the_device_clock(dev):
    now = time.monotonic_ns()
    t_dev = dev.clock.device_us(now)
    assert one(dev, fp.LatchAt(t_us=t_dev + 1000, seq=1), now).code == fp.NakCode.NOTHING_STAGED
    one(dev, fp.WriteRow(row=0, data=ROW1, seq=2), now)
    assert one(dev, fp.LatchAt(t_us=t_dev - 1, seq=3), now).code == fp.NakCode.TIME_PAST
    assert isinstance(one(dev, fp.LatchAt(t_us=t_dev + 1000, seq=4), now), fp.Ack)
    assert isinstance(one(dev, fp.Schedule(t_us=t_dev + 500, rows=((7, ROW_A),), seq=5), now), fp.Ack)
    assert dev.next_due_ns() == dev.clock.host_ns(t_dev + 500)
    assert dev.due(now) == []
    events = dev.due(dev.clock.host_ns(t_dev + 500))
    assert [e.seq for e in events] == [5] and list(dev.world.table()[7]) == [1, 0] * 8
    assert not dev.world.table()[0].any(), "LATCH_AT not yet"
    late_ns = dev.clock.host_ns(t_dev + 2000)
    events = dev.due(late_ns)  # run late by the emulator: the device's timer latched on time all the same
    assert [e.seq for e in events] == [4] and events[0].t_us == t_dev + 1000
    assert dev.world.table()[0].all()
    assert dev.world.latches[-1]["run_late_ns"] == late_ns - dev.clock.host_ns(t_dev + 1000)


def test_a_timed_latch_never_rewrites_what_a_measurement_saw(dev):
    now = time.monotonic_ns()
    t_dev = dev.clock.device_us(now)
    one(dev, fp.Schedule(t_us=t_dev + 500, rows=((3, ROW1),), seq=1), now)
    seen_ns = dev.clock.host_ns(t_dev + 800)
    dev.world.levels_db([seen_ns])  # the power meter measured the surface past the latch's instant
    events = dev.due(dev.clock.host_ns(t_dev + 900))
    assert events[0].t_us == dev.clock.device_us(seen_ns + SWITCH_AFTER_SEEN_NS), "after what was seen, and says so"
    assert dev.world.latches[-1]["host_ns"] == seen_ns + SWITCH_AFTER_SEEN_NS


def test_queue_full_cancel_and_reset(dev):
    now = time.monotonic_ns()
    t = dev.clock.device_us(now) + 10_000
    for i in range(4):
        assert isinstance(one(dev, fp.Schedule(t_us=t + i, rows=((i, ROW1),), seq=10 + i), now), fp.Ack)
    assert one(dev, fp.Schedule(t_us=t + 9, rows=((9, ROW1),), seq=20), now).code == fp.NakCode.QUEUE_FULL
    assert one(dev, fp.CancelSchedule(seq=21), now).queue_free == 4
    one(dev, fp.WriteRow(row=1, data=ROW1, latch=True, seq=22), now)
    one(dev, fp.WriteRow(row=2, data=ROW1, seq=23), now)
    one(dev, fp.Reset(seq=24), now)
    assert not dev.world.table().any() and not dev.dirty and dev.reset_cause == fp.RESET_COMMAND
    assert dev.world.latches[-1]["source"] == "reset"
    assert one(dev, fp.Status(seq=25)).uptime_us < 1_000_000 + 1000


def test_device_clock_drift():
    clock = DeviceClock(offset_us=0, drift_ppm=50)
    t0 = clock.epoch_ns
    assert clock.device_us(t0 + 1_000_000_000) == 1_000_050
    assert abs(clock.host_ns(1_000_050) - (t0 + 1_000_000_000)) <= 1


def test_host_ns_is_the_first_instant_the_device_clock_reads_it():
    clock = DeviceClock(offset_us=1234.5, drift_ppm=-37.3)
    for t_us in np.random.default_rng(3).integers(2000, 10**11, 5000):
        host_ns = clock.host_ns(int(t_us))
        assert clock.device_us(host_ns) == t_us and clock.device_us(host_ns - 1) == t_us - 1


class RecordingPort:
    """Stands in for a pty: the front-end writes its replies here."""

    def __init__(self) -> None:
        self.sent = fp.StreamDecoder()
        self.replies: list[fp.Message] = []
        self.incoming = b""
        self.rx_ns = time.monotonic_ns()

    def read(self, fd: int) -> bytes:
        data, self.incoming = self.incoming, b""
        self.rx_ns = time.monotonic_ns()
        return data

    def fds(self) -> list[int]:
        return [-1]

    def write(self, data: bytes) -> None:
        self.replies += self.sent.feed(data)

    def close(self) -> None:
        pass


def run_all_due(frontend) -> None:
    """Everything modelled up to now, even what is still on its way out."""
    frontend._run_due()
    for due, *_ in list(frontend._actions):
        while time.monotonic_ns() < due:
            pass
        frontend._run_due()


@pytest.fixture
def frontend(dev):
    port = RecordingPort()
    frontend = RisFrontend(dev, ports=[port])
    yield frontend, port
    frontend.stop()


def test_requests_and_timed_latches_take_effect_in_the_order_of_their_instants(dev, frontend):
    frontend, port = frontend
    now = time.monotonic_ns()
    dev.clock.restart(now - 1_000_000_000)  # powered on a second ago
    t_dev = dev.clock.device_us(now - 10_000_000)
    one(dev, fp.Schedule(t_us=t_dev + 5000, rows=((3, ROW1),), seq=1), now - 10_000_000)
    # a CANCEL_SCHEDULE processed 1 ms before the latch's instant, and a loop late for both
    frontend._schedule(dev.clock.host_ns(t_dev + 4000), "frame", port, (fp.CancelSchedule(seq=2), now))
    run_all_due(frontend)
    assert not dev.world.table().any(), "cancelled before its time: never latched"
    assert [type(m) for m in port.replies] == [fp.Ack]


def test_a_brown_out_loses_the_frames_not_yet_processed(dev, frontend):
    frontend, port = frontend
    now = time.monotonic_ns()
    frontend._schedule(now - 1_000_000, "frame", port, (fp.WriteRow(row=0, data=ROW1, latch=True, seq=3), now))
    frontend.brown_out()
    run_all_due(frontend)
    assert not dev.world.table().any() and port.replies == [] and dev.reset_cause == fp.RESET_BROWN_OUT


def test_queue_len_counts_the_schedule_queue_not_an_armed_latch_at(dev):
    now = time.monotonic_ns()
    t = dev.clock.device_us(now) + 10_000
    for i in range(4):
        ack = one(dev, fp.Schedule(t_us=t + i, rows=((i, ROW1),), seq=30 + i), now)
    assert ack.queue_free == 0
    one(dev, fp.LatchAt(t_us=t + 100, seq=40), now)
    status = one(dev, fp.Status(seq=41), now)
    assert status.queue_len + ack.queue_free == status.queue_depth == 4, "PROTOCOL.md: queue_len + queue free"


def test_a_device_to_host_type_is_unknown_type_whatever_its_payload(dev, frontend):
    import struct

    frontend, port = frontend
    head = struct.pack("<BBHH", 1, 0x84, 7, 1) + b"\x00"  # STATUS_REPLY with a payload that does not fit it
    port.incoming = fp.cobs.encode(head + struct.pack("<I", fp.crc32(head))) + b"\x00"
    frontend._receive(port, -1, time.monotonic_ns())
    run_all_due(frontend)  # the frame's processing
    run_all_due(frontend)  # its NAK on the wire
    (nak,) = port.replies
    assert isinstance(nak, fp.Nak) and nak.code == fp.NakCode.UNKNOWN_TYPE and nak.seq == 7



def test_the_clock_counts_from_0_after_a_reset():
    dev = RisDevice(World(), DeviceClock(offset_us=10e6), queue_depth=4)  # on for 10 s when the emulator began
    now = time.monotonic_ns()
    assert one(dev, fp.Time(seq=1), now).t_us >= 10e6
    one(dev, fp.Reset(seq=2), now)
    assert one(dev, fp.Time(seq=3), now + 1_000_000).t_us == 1000, "from 0 again (PROTOCOL.md: reset)"


def test_a_controller_without_a_capability_refuses_what_it_lacks():
    """PROTOCOL.md section 3: UNKNOWN_TYPE for a type whose capability bit is clear; selector 1
    of READ_ROW and TABLE_CRC without the staged-read bit is INVALID_ARGUMENT."""
    device = RisDevice(World(), DeviceClock(offset_us=1000.0), capabilities=0)
    assert one(device, fp.Info(seq=1)).capabilities == 0
    far = device.clock.device_us(time.monotonic_ns()) + 10_000_000
    one(device, fp.WriteRow(row=0, data=ROW1, seq=2))
    for seq, msg in enumerate([fp.LatchAt(t_us=far), fp.Schedule(t_us=far, rows=((1, ROW1),)), fp.CancelSchedule(),
                               fp.WriteRows(rows=((1, ROW1),))], start=3):
        nak = one(device, dataclasses.replace(msg, seq=seq))
        assert isinstance(nak, fp.Nak) and nak.code == fp.NakCode.UNKNOWN_TYPE, msg
    for seq, msg in enumerate([fp.ReadRow(row=0, staged=True), fp.TableCrc(staged=True)], start=10):
        nak = one(device, dataclasses.replace(msg, seq=seq))
        assert isinstance(nak, fp.Nak) and nak.code == fp.NakCode.INVALID_ARGUMENT, msg
    assert isinstance(one(device, fp.ReadRow(row=0, staged=False, seq=20)), fp.RowData)
    assert isinstance(one(device, fp.Latch(seq=21)), fp.Ack), "what it has still works"
    assert device.world.table()[0].all()


def test_a_late_reader_still_gets_each_frames_own_arrival():
    """The emulated bridge's stamper process reads each frame as it comes, so each keeps the
    kernel's stamp of its own arrival however late the emulator's thread reads (before: the
    kernel merged a segment into the unread one before it, and both had the second's arrival)."""
    import select
    import socket

    from rishw.emulators.ports import TcpPort

    port = TcpPort()
    host = socket.create_connection(("127.0.0.1", port.port))
    try:
        while port.client is None:  # the accept
            select.select(port.fds(), [], [], 1.0)
            port.read(port.fds()[0])
        host.sendall(fp.DELIMITER)  # through the stamper and back: it runs
        assert select.select(port.fds(), [], [], 10.0)[0] and port.read(port.fds()[0]) == fp.DELIMITER
        first, second = fp.encode(fp.Info(seq=1)), fp.encode(fp.Info(seq=2))
        host.sendall(first)
        time.sleep(0.05)
        between_ns = time.monotonic_ns()
        host.sendall(second)
        time.sleep(0.05)  # the emulator's thread reads late: both frames wait
        fd = port.fds()[0]
        assert select.select([fd], [], [], 5.0)[0] and port.read(fd) == first and port.rx_ns < between_ns
        assert select.select([fd], [], [], 5.0)[0] and port.read(fd) == second and port.rx_ns >= between_ns
        host.close()
        assert select.select([fd], [], [], 5.0)[0] and port.read(fd) is None, "the host closed"
    finally:
        host.close()
        port.close()


def test_a_measurement_waits_for_a_frame_that_arrived_before_its_instants(monkeypatch):
    """A frame that latches is acted on at its modelled instant (its arrival, the wire, the
    processing) even when the emulator's thread reads it late and a power-meter reading of the
    instants after it comes first (before: the reading went on and the latch was pushed past it)."""
    import socket
    import threading

    from rishw.emulators import world as world_mod
    from rishw.emulators.ports import TcpPort

    monkeypatch.setattr(world_mod, "SWITCH_WAIT_S", 10.0)  # the wait ends by the frame, not the timeout
    world = World()
    device = RisDevice(world, DeviceClock())
    port = TcpPort()
    frontend = RisFrontend(device, ports=[port], baud=921600)
    frontend.start()
    host = socket.create_connection(("127.0.0.1", port.port))
    try:
        frontend.call(lambda: None)  # round the loop once
        while port.client is None:
            time.sleep(0.01)
        held, release = threading.Event(), threading.Event()
        blocker = threading.Thread(target=frontend.call, args=(lambda: (held.set(), release.wait(5)),))
        blocker.start()
        assert held.wait(5), "the front-end's thread is held"
        frame = fp.encode(fp.WriteRow(row=0, data=ROW1, latch=True, seq=3))
        before_ns = time.monotonic_ns()
        host.sendall(frame)  # the kernel stamps its arrival between before_ns and after_ns
        after_ns = time.monotonic_ns()
        model_ns = len(frame) * frontend.byte_ns + frontend.processing_ns
        modelled_ns = after_ns + model_ns
        while time.monotonic_ns() < modelled_ns + 2_000_000:  # a reading is of instants past
            time.sleep(0.001)
        reading = threading.Thread(target=world.levels_db, args=([modelled_ns + 2_000_000],))
        reading.start()
        time.sleep(0.05)
        assert reading.is_alive(), "the reading waits for the frame"
        release.set()
        reading.join(10)
        blocker.join(10)
        latch = world.latches[-1]
        assert latch["source"] == "write_row"
        assert before_ns + model_ns - 50_000 <= latch["host_ns"] <= after_ns + model_ns + 50_000, "at its arrival"
    finally:
        release.set()
        host.close()
        frontend.stop()


@pytest.mark.parametrize("t_us", [2**63, 2**64 - 1])
def test_a_far_future_instant_is_found_without_nudging_it_nanosecond_by_nanosecond(monkeypatch, t_us):
    """host_ns() of a far-future booking (valid, never due) ran its 2 x 10,000 nudges, 3 ms, on
    every pass of the controller's loop: every reply came 60 times slower until a cancel."""
    clock = DeviceClock(offset_us=1000.0, drift_ppm=40.0)
    reads = []
    monkeypatch.setattr(clock, "device_us", lambda host_ns=None: reads.append(host_ns) or 0)
    assert clock.host_ns(t_us) - clock.epoch_ns > 2**53 and len(reads) <= 2
