"""Host driver for the RIS controller (firmware_protocol) over any pyserial URL.

A device path, a pty, `socket://host:port` (a serial-to-Ethernet bridge), `spy://...` for a
traffic dump: the transport is pyserial's `serial_for_url`. Requests are stop-and-wait: one
frame out, its reply back; on a timeout the very same frame (same sequence number) goes again,
which the device answers from its cache if it had already acted, so a lost ACK never applies a
row twice or skips one. A vanished port is reopened; tables are verified by TABLE_CRC, and the
driver always knows what the surface shows or says that it does not.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import serial
import structlog

import firmware_protocol as fp
from rishw.drivers.clock_sync import ClockFit, ClockHistory
from rishw.errors import RishwError

log = structlog.get_logger("rishw.drivers.ris")


class RisError(RishwError):
    """The RIS controller did not do what was asked."""


class RisConnectionError(RisError):
    pass


class RisTimeoutError(RisError):
    pass


class RisNakError(RisError):
    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class RisStateError(RisError):
    """The surface holds something other than what the host commanded (it says what)."""

    def __init__(self, message: str, actual: np.ndarray | None = None) -> None:
        super().__init__(message)
        self.actual = actual


@dataclass(frozen=True)
class RisInfo:
    rows: int
    cols: int
    bits: int
    protocol_version: int
    firmware: str
    queue_depth: int
    capabilities: int
    max_baud: int
    max_payload: int

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass
class PreparedStep:
    t_s: float
    seq: int
    frame: bytes
    crc: int  # TABLE_CRC of the table after this step
    rows: list[int]


@dataclass
class PreparedPlan:
    """A plan's frames, encoded ahead so the timing layer only writes bytes."""

    steps: list[PreparedStep] = field(default_factory=list)


POLL_S = 0.05  # longest single wait on the port, so a deadline is never overshot by more
CLOCK_WINDOW_S = 60.0  # clock fit history: long enough to find the link's delay floor often, short
                       # against a crystal's temperature drift


class RisController:
    def __init__(self, url: str, baudrate: int = 115200, *, timeout_s: float | None = None, retries: int = 3,
                 reconnect_s: float = 5.0, expect_shape: tuple[int, int] | None = None,
                 expect_bits: int | None = None) -> None:
        self.url = url
        self.baudrate = baudrate
        self.retries = retries
        self.reconnect_s = reconnect_s
        self.expect_shape = expect_shape
        self.expect_bits = expect_bits
        self._timeout_s = timeout_s
        self.port: serial.SerialBase | None = None
        self.info: RisInfo | None = None
        self.table: np.ndarray | None = None  # what the surface shows, as far as the host knows
        self.events: deque[fp.Latched] = deque(maxlen=4096)  # LATCHED notifications, oldest first
        self._timed: dict[int, dict | None] = {}  # seq -> rows of a pending SCHEDULE (None: a LATCH_AT)
        self._decoder = fp.StreamDecoder()
        self._inbox: list[fp.Message] = []
        self.rx_ns = 0  # CLOCK_MONOTONIC of the last read from the port
        self.clock_history = ClockHistory(CLOCK_WINDOW_S)  # TIME round trips, see sync_clock
        self.clock: ClockFit | None = None  # the latest fit of the device clock
        self._seq = int(time.monotonic_ns() // 1000) & 0xFFFF  # not 0 after every restart of the host
        self.log = log.bind(port=url)

    # ------------------------------------------------------------------ connection
    def __enter__(self) -> "RisController":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> RisInfo:
        self._open_port()
        self._handshake()
        self.log.info("ris connected", rows=self.info.rows, cols=self.info.cols, bits=self.info.bits,
                      firmware=self.info.firmware)
        return self.info

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except (serial.SerialException, OSError):
                pass
            self.port = None

    def _open_port(self) -> None:
        try:
            self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.01, write_timeout=2.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RisConnectionError(f"RIS controller at {self.url}: cannot open the port ({exc}); check the cable, "
                                     f"the adapter and that no other program holds the port") from None
        self._decoder.reset()
        self._inbox.clear()
        try:
            self.port.write(fp.DELIMITER)  # ends any partial frame the device may hold
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise RisConnectionError(f"RIS controller at {self.url}: the port opened but cannot be written ({exc})") \
                from None

    def _handshake(self) -> None:
        reply = self.request(fp.Info(), fp.InfoReply)
        if reply.protocol_version != fp.PROTOCOL_VERSION:
            raise RisConnectionError(f"RIS controller at {self.url} speaks protocol {reply.protocol_version}, "
                                     f"this host {fp.PROTOCOL_VERSION}: update the firmware or rishw")
        self.info = RisInfo(reply.rows, reply.cols, reply.bits, reply.protocol_version,
                            f"{reply.fw_major}.{reply.fw_minor}.{reply.fw_patch}", reply.queue_depth,
                            reply.capabilities, reply.max_baud, reply.max_payload)
        if self.expect_shape is not None and (reply.rows, reply.cols) != tuple(self.expect_shape):
            raise RisConnectionError(f"RIS controller at {self.url} drives {reply.rows} x {reply.cols} elements, "
                                     f"the configuration says {self.expect_shape[0]} x {self.expect_shape[1]}")
        if self.expect_bits is not None and reply.bits != self.expect_bits:
            raise RisConnectionError(f"RIS controller at {self.url} has {reply.bits} bit(s) per element, "
                                     f"the configuration says {self.expect_bits}")

    def _reconnect(self, why: Exception) -> None:
        self.log.warning("ris port lost, reconnecting", error=str(why), within_s=self.reconnect_s)
        self.close()
        deadline = time.monotonic() + self.reconnect_s
        while True:
            try:
                self._open_port()
                self.log.info("ris port back")
                return
            except RisConnectionError as exc:
                if time.monotonic() >= deadline:
                    raise RisConnectionError(f"RIS controller at {self.url} vanished and did not come back within "
                                             f"{self.reconnect_s:g} s ({why}); check the USB cable or the bridge, "
                                             f"then reconnect") from exc
                time.sleep(0.05)

    # ------------------------------------------------------------------ requests
    def next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def timeout_for(self, frame: bytes) -> float:
        """Frame out, the longest reply back, the device's processing, and margin for the OS."""
        if self._timeout_s is not None:
            return self._timeout_s
        return 0.05 + (len(frame) + 64) * 10 / self.baudrate * 2

    def request(self, msg: fp.Message, expect: type = fp.Ack):
        """Send msg (a fresh seq is assigned), return its reply of type `expect`."""
        seq = self.next_seq()
        msg = dataclasses.replace(msg, seq=seq)
        return self.exchange(fp.encode(msg), seq, expect, msg.TYPE.name)

    def exchange(self, frame: bytes, seq: int, expect: type, what: str):
        """Write an encoded frame, wait for the reply with its seq; retransmit the same frame on a timeout."""
        timeout = self.timeout_for(frame)
        for attempt in range(self.retries + 1):
            try:
                if self.port is None:
                    raise serial.SerialException("port closed")
                self.port.write(frame)
                reply = self._wait_reply(seq, timeout)
            except (serial.SerialException, OSError) as exc:
                self._reconnect(exc)
                continue
            if reply is None:
                self.log.warning("ris reply timeout, retransmitting", request=what, seq=seq, attempt=attempt + 1)
                continue
            if isinstance(reply, fp.Nak):
                if reply.code == fp.NakCode.BUSY and attempt < self.retries:
                    time.sleep(timeout)
                    continue
                raise RisNakError(f"RIS controller at {self.url} refused {what}: {reply.meaning} "
                                  f"(code 0x{reply.code:02x}, detail {reply.detail})", reply.code)
            if not isinstance(reply, expect):
                raise RisError(f"RIS controller at {self.url} answered {what} with {type(reply).__name__}, "
                               f"expected {expect.__name__}: firmware and host disagree on the protocol")
            return reply
        raise RisTimeoutError(f"RIS controller at {self.url}: no reply to {what} after {self.retries + 1} tries of "
                              f"{timeout * 1e3:.0f} ms; check power, the baud rate ({self.baudrate}) and the cable")

    def _wait_reply(self, seq: int, timeout: float):
        deadline = time.monotonic() + timeout
        while True:
            for msg in self._inbox:
                if msg.seq == seq:
                    self._inbox.clear()  # anything else is a late duplicate of an answered request
                    return msg
            self._inbox.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._receive(remaining)

    def poll_replies(self, seqs) -> dict:
        """Read what has arrived and return the replies to the given seqs (frames another process
        wrote to this port: the step process of host timing); LATCHED reports go to `events`."""
        self._receive(0.0)
        wanted = set(seqs)
        found = {m.seq: m for m in self._inbox if m.seq in wanted}
        self._inbox = [m for m in self._inbox if m.seq not in wanted]
        return found

    def port_fd(self) -> int:
        """The port's file descriptor, for a process that writes to it (serial, pty or socket://)."""
        return self.port.fileno()

    def _receive(self, wait_s: float) -> None:
        """Decode what has arrived, waiting up to wait_s for a first byte; rx_ns: when it was read.

        The port's timeout is set only when it changes (pyserial reconfigures the port for each
        change), and bytes already waiting are read at once, so rx_ns follows the arrival closely.
        """
        if self.port is None:  # lost, and not back within reconnect_s
            raise RisConnectionError(f"RIS controller at {self.url}: not connected (the port was lost); check the "
                                     f"cable or the bridge, then reconnect")
        timeout = min(wait_s, POLL_S)
        if self.port.timeout != timeout:
            self.port.timeout = timeout
        data = self.port.read(max(1, self.port.in_waiting))
        while data and self.port.in_waiting:  # socket:// says 1 for "some", a serial port the count
            data += self.port.read(self.port.in_waiting)
        self.rx_ns = time.monotonic_ns()
        for msg in self._decoder.feed(data):
            if isinstance(msg, fp.Latched):
                self._follow(msg)
                self.events.append(msg)
            else:
                self._inbox.append(msg)

    def poll_events(self, wait_s: float = 0.0) -> list[fp.Latched]:
        """Read what has arrived (waiting up to wait_s for something) and return the LATCHED events."""
        deadline = time.monotonic() + wait_s
        while True:
            self._receive(max(0.0, deadline - time.monotonic()))
            if self.events or time.monotonic() >= deadline:
                events = list(self.events)
                self.events.clear()
                return events

    # ------------------------------------------------------------------ table helpers
    def _shape(self) -> tuple[int, int]:
        return self.info.rows, self.info.cols

    def check_table(self, table) -> np.ndarray:
        table = np.asarray(table)
        if table.shape != self._shape():
            raise RisError(f"table of shape {table.shape} for a {self._shape()[0]} x {self._shape()[1]} surface")
        if table.size and (table.min() < 0 or table.max() >= 1 << self.info.bits):
            raise RisError(f"table holds states outside 0..{(1 << self.info.bits) - 1}")
        return table.astype(np.uint8)

    def packed_rows(self, table: np.ndarray) -> list[bytes]:
        return [fp.pack_row(row, self.info.bits) for row in table]

    def crc_of(self, table: np.ndarray) -> int:
        return fp.table_crc(self.packed_rows(table))

    def _chunks(self, rows: list[int]) -> list[list[int]]:
        per = max(1, (self.info.max_payload - 3) // (2 + fp.row_bytes(self.info.cols, self.info.bits)))
        return [rows[i:i + per] for i in range(0, len(rows), per)] or [[]]

    # ------------------------------------------------------------------ commands
    def status(self) -> fp.StatusReply:
        return self.request(fp.Status(), fp.StatusReply)

    def time_us(self) -> int:
        return self.request(fp.Time(), fp.TimeReply).t_us

    def reset(self) -> None:
        self.request(fp.Reset())
        self.table = np.zeros(self._shape(), dtype=np.uint8)

    def write_row(self, m: int, states, latch: bool = False) -> fp.Ack:
        row = np.asarray(states)
        data = fp.pack_row(row, self.info.bits)
        ack = self.request(fp.WriteRow(row=m, data=data, latch=latch))
        if latch and self.table is not None:
            self.table = self.table.copy()
            self.table[m] = row  # plus whatever else was staged: verify to know for sure
        return ack

    def latch(self) -> fp.Ack:
        return self.request(fp.Latch())

    def table_crc(self, staged: bool = False) -> int:
        return self.request(fp.TableCrc(staged=staged), fp.CrcReply).crc

    def read_row(self, m: int, staged: bool = False) -> np.ndarray:
        reply = self.request(fp.ReadRow(row=m, staged=staged), fp.RowData)
        try:
            return np.array(fp.unpack_row(reply.data, self.info.cols, self.info.bits), dtype=np.uint8)
        except ValueError as exc:
            raise RisError(f"RIS controller at {self.url} sent a malformed row {m}: {exc}") from None

    def read_table(self, staged: bool = False) -> np.ndarray:
        table = np.stack([self.read_row(m, staged) for m in range(self.info.rows)])
        if not staged:
            self.table = table
        return table

    def write_table(self, table, verify: bool = True) -> int:
        """Stage every row that differs from what the surface shows, latch them at one instant, and
        verify by TABLE_CRC. Returns the device time of the latch (us).

        If the surface turns out to hold something else (a reset, a brown-out mid-write), the
        table is read back and written once more; if it still differs, RisStateError says what
        the surface holds. Until the latch, nothing staged is visible on the surface.
        """
        table = self.check_table(table)
        for attempt in range(2):
            t_us = self._stage_and_latch(table)
            if not verify:
                self.table = table
                return t_us
            crc = self.table_crc()
            if crc == self.crc_of(table):
                self.table = table
                return t_us
            actual = self.read_table()
            self.log.warning("ris table differs after write; rewriting", attempt=attempt + 1,
                             wrong_rows=[int(m) for m in np.flatnonzero((actual != table).any(axis=1))])
        raise RisStateError(f"RIS controller at {self.url}: the surface does not hold the table written "
                            f"(rows {np.flatnonzero((actual != table).any(axis=1)).tolist()} differ); "
                            f"check the controller's supply", actual)

    def _stage_and_latch(self, table: np.ndarray) -> int:
        known = self.table
        rows = list(range(table.shape[0])) if known is None else [int(m) for m in np.flatnonzero((known != table).any(axis=1))]
        packed = self.packed_rows(table)
        chunks = self._chunks(rows)
        ack = None
        for i, chunk in enumerate(chunks):
            last = i == len(chunks) - 1
            if not chunk:
                ack = self.latch()
                continue
            ack = self.request(fp.WriteRows(rows=tuple((m, packed[m]) for m in chunk), latch=last))
        return ack.t_us

    # ------------------------------------------------------------------ timed latches
    def latch_at(self, t_us: int) -> fp.Ack:
        """Latch the staging area when the device clock reaches t_us. What the surface then shows
        is known only from a read: `table` is forgotten when LATCHED reports it."""
        ack = self.request(fp.LatchAt(t_us=int(t_us)))
        self._timed[ack.seq] = None
        return ack

    def schedule(self, t_us: int, rows: dict[int, np.ndarray]) -> fp.Ack:
        """Queue rows to be latched when the device clock reaches t_us; the LATCHED report (with
        the ack's seq) applies them to `table`, so `table` says what the surface shows."""
        rows = {int(m): np.asarray(s, dtype=np.uint8).copy() for m, s in rows.items()}
        entries = tuple((m, fp.pack_row(s, self.info.bits)) for m, s in sorted(rows.items()))
        ack = self.request(fp.Schedule(t_us=int(t_us), rows=entries))
        self._timed[ack.seq] = rows
        return ack

    def cancel_schedule(self) -> fp.Ack:
        ack = self.request(fp.CancelSchedule())
        self._timed.clear()  # what latched before the cancel was reported before its ack
        return ack

    def _follow(self, event: fp.Latched) -> None:
        """What a timed latch did to the surface, from its LATCHED report."""
        if event.seq not in self._timed:
            return
        rows = self._timed.pop(event.seq)
        if rows is None or self.table is None:
            self.table = None  # a LATCH_AT of the staging area: read it to know
            return
        table = self.table.copy()
        for m, states in rows.items():
            table[m] = states
        self.table = table

    def sync_clock(self, samples: int = 16) -> ClockFit:
        """Add `samples` TIME round trips to the clock history (its last CLOCK_WINDOW_S) and fit it.

        A sample is (host clock just before the write, host clock at the read that delivered
        the reply, device reading): bounds of the reading's instant even if the write is
        preempted or the link is faster than its baud. The fit adds the request's wire time to
        the first. ClockHistory holds back readings at odds with the history.
        """
        replies = accepted = 0
        for _ in range(samples):
            seq = self.next_seq()
            frame = fp.encode(fp.Time(seq=seq))
            try:
                written = time.monotonic_ns()
                self.port.write(frame)
                reply = self._wait_reply(seq, self.timeout_for(frame))
            except (serial.SerialException, OSError) as exc:
                self._reconnect(exc)
                continue
            if not isinstance(reply, fp.TimeReply):
                continue
            replies += 1
            outcome = self.clock_history.add((written, self.rx_ns, reply.t_us))
            accepted += outcome != "held"
            if outcome == "restarted":
                self.log.warning("ris clock restarted, clock history dropped", device_us=reply.t_us)
            elif outcome == "held":
                self.log.info("ris clock reading at odds with its history, held back", device_us=reply.t_us)
        if samples and not replies:
            raise RisTimeoutError(f"RIS controller at {self.url}: no reply to {samples} TIME requests; check the link")
        if samples and not accepted:
            raise RisStateError(f"RIS controller at {self.url}: its clock readings disagree with their history (the "
                                f"device may have restarted); synchronise again to confirm")
        try:
            lead_ns = len(fp.encode(fp.Time(seq=0))) * 10e9 / self.baudrate
            self.clock = self.clock_history.fit(time.monotonic_ns(), lead_ns)
        except ValueError:
            raise RisTimeoutError(f"RIS controller at {self.url}: too few TIME replies to estimate its clock; "
                                  f"synchronise with more samples") from None
        return self.clock

    # ------------------------------------------------------------------ plans
    def prepare(self, plan) -> PreparedPlan:
        """Encode every step of a plan as one WRITE_ROWS-and-latch frame with its own seq."""
        prepared = PreparedPlan()
        table = self.check_table(plan.start_table)
        for step in plan.steps:
            new = self.check_table(step.table)
            rows = [int(m) for m in np.flatnonzero((new != table).any(axis=1))]
            if rows:
                if len(self._chunks(rows)) > 1:
                    raise RisError(f"step at {step.t_s:g} s changes {len(rows)} rows, more than one frame holds")
                packed = self.packed_rows(new)
                seq = self.next_seq()
                frame = fp.encode(fp.WriteRows(rows=tuple((m, packed[m]) for m in rows), latch=True, seq=seq))
                prepared.steps.append(PreparedStep(step.t_s, seq, frame, self.crc_of(new), rows))
            table = new
        return prepared
