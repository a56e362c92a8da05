"""Host driver for the RIS controller (firmware_protocol): what the surface shows, and how to change it.

The link (rishw.drivers.ris_link) carries the frames; this class knows the surface: its shape
and bits from INFO, tables written and latched at one instant and verified by TABLE_CRC, timed
latches followed through their LATCHED reports, so the driver always knows what the surface
shows or says that it does not. The device clock (ris_clock) and a plan's frames encoded ahead
(ris_plan) have modules of their own.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

import firmware_protocol as fp
from rishw.drivers import ris_clock, ris_plan
from rishw.drivers.clock_sync import ClockFit, ClockHistory
from rishw.drivers.ris_link import (RisConnectionError, RisError, RisLink, RisNakError, RisStateError,  # noqa: F401
                                    RisTimeoutError)
from rishw.drivers.ris_plan import PreparedPlan, PreparedStep  # noqa: F401

CLOCK_WINDOW_S = 60.0  # clock fit history: long enough to find the link's delay floor often, short
                       # against a crystal's temperature drift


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


class RisController(RisLink):
    def __init__(self, url: str, baudrate: int = 115200, *, timeout_s: float | None = None, retries: int = 3,
                 reconnect_s: float = 5.0, expect_shape: tuple[int, int] | None = None,
                 expect_bits: int | None = None) -> None:
        super().__init__(url, baudrate, timeout_s=timeout_s, retries=retries, reconnect_s=reconnect_s)
        self.expect_shape = expect_shape
        self.expect_bits = expect_bits
        self.info: RisInfo | None = None
        self.table: np.ndarray | None = None  # what the surface shows, as far as the host knows
        self._timed: dict[int, dict | None] = {}  # seq -> rows of a pending SCHEDULE (None: a LATCH_AT)
        self.window: list[int | None] = []  # the last window of SCHEDULEs: seqs, None where refused
        self.clock_history = ClockHistory(CLOCK_WINDOW_S)  # TIME round trips, see sync_clock
        self.clock: ClockFit | None = None  # the latest fit of the device clock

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

    def _handshake(self) -> None:
        reply = self.request(fp.Info(), fp.InfoReply)
        if reply.protocol_version != fp.PROTOCOL_VERSION:
            raise RisConnectionError(f"RIS controller at {self.url} speaks protocol {reply.protocol_version}, "
                                     f"this host {fp.PROTOCOL_VERSION}: update the firmware or rishw")
        self.info = RisInfo(reply.rows, reply.cols, reply.bits, reply.protocol_version,
                            f"{reply.fw_major}.{reply.fw_minor}.{reply.fw_patch}", reply.queue_depth,
                            reply.capabilities, reply.max_baud, reply.max_payload)
        mask = bytes((reply.rows + 7) // 8)
        status = fp.StatusReply(uptime_us=0, last_latch_us=0, rx_frames=0, crc_errors=0, framing_errors=0, naks=0,
                                latches=0, retransmits=0, queue_len=0, queue_depth=0, reset_cause=0, dirty_mask=mask)
        row = fp.RowData(row=0, staged=False, data=bytes(fp.row_bytes(reply.cols, reply.bits)))
        self.longest_reply = max(64, *(len(fp.encode(m)) + 2 for m in (status, row)))  # + COBS's worst case
        if self.expect_shape is not None and (reply.rows, reply.cols) != tuple(self.expect_shape):
            raise RisConnectionError(f"RIS controller at {self.url} drives {reply.rows} x {reply.cols} elements, "
                                     f"the configuration says {self.expect_shape[0]} x {self.expect_shape[1]}")
        if self.expect_bits is not None and reply.bits != self.expect_bits:
            raise RisConnectionError(f"RIS controller at {self.url} has {reply.bits} bit(s) per element, "
                                     f"the configuration says {self.expect_bits}")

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

    def chunks(self, rows: list[int]) -> list[list[int]]:
        per = max(1, (self.info.max_payload - 3) // (2 + fp.row_bytes(self.info.cols, self.info.bits)))
        return [rows[i:i + per] for i in range(0, len(rows), per)] or [[]]

    # ------------------------------------------------------------------ commands
    def status(self) -> fp.StatusReply:
        return self.request(fp.Status(), fp.StatusReply)

    def time_us(self) -> int:
        return self.request(fp.Time(), fp.TimeReply).t_us

    def reset(self) -> None:
        """RESET, then INFO until the controller answers again (it may drop bytes for 100 ms)."""
        self.request(fp.Reset())
        self.table = np.zeros(self._shape(), dtype=np.uint8)
        self._timed.clear()  # a reset empties the queue and disarms LATCH_AT
        self.request(fp.Info(), fp.InfoReply)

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
        """Every row that differs from `table` as known, and every row a timed latch not yet
        reported may have changed (its LATCHED report unread, or still to come): written too,
        what the surface shows after this latch is `table` whichever came first."""
        known = None if None in self._timed.values() else self.table  # a pending LATCH_AT: anything
        if known is None:
            rows = list(range(table.shape[0]))
        else:
            timed = {m for scheduled in self._timed.values() for m in scheduled}
            rows = sorted(timed | {int(m) for m in np.flatnonzero((known != table).any(axis=1))})
        packed = self.packed_rows(table)
        chunks = self.chunks(rows)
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
        return self._timed_request(fp.LatchAt(t_us=int(t_us)), None)

    def schedule(self, t_us: int, rows: dict[int, np.ndarray]) -> fp.Ack:
        """Queue rows to be latched when the device clock reaches t_us; the LATCHED report (with
        the ack's seq) applies them to `table`, so `table` says what the surface shows."""
        return self._timed_request(*self._schedule_of(t_us, rows))

    def _schedule_of(self, t_us: int, rows: dict) -> tuple[fp.Schedule, dict]:
        rows = {int(m): np.asarray(s, dtype=np.uint8).copy() for m, s in rows.items()}
        entries = tuple((m, fp.pack_row(s, self.info.bits)) for m, s in sorted(rows.items()))
        return fp.Schedule(t_us=int(t_us), rows=entries), rows

    def schedule_window(self, bookings: list[tuple[int, dict]]) -> list:
        """Several SCHEDULEs (t_us, rows) in one window of the link (exchange_window): booking 200
        steps a second one round trip each kept a step loop busy over half the time. Their replies
        in order, ACK or NAK: a refused one is forgotten, the others stand (the caller orders what
        follows a refusal). `window` holds their seqs in order, None where refused: what may
        latch, also when an error or a signal cut the window short."""
        self.window, msgs = [], []
        for t_us, rows in bookings:
            msg, rows = self._schedule_of(t_us, rows)
            msgs.append(replace(msg, seq=self.next_seq()))
            self._timed[msgs[-1].seq] = rows
            self.window.append(msgs[-1].seq)
        replies: dict = {}
        try:
            self.exchange_window([(fp.encode(m), m.seq) for m in msgs], "SCHEDULE", replies)
        except RisError:
            for m in msgs:
                self._timed.pop(m.seq, None)
            self.table = None  # they may have latched, or may yet: read it to know
            raise
        finally:
            self.window = [None if isinstance(replies.get(q), fp.Nak) else q for q in self.window]
        out = [replies[m.seq] for m in msgs]
        for m, reply in zip(msgs, out):
            if not isinstance(reply, fp.Ack):
                self._timed.pop(m.seq, None)
            if not isinstance(reply, (fp.Ack, fp.Nak)):
                raise RisError(f"RIS controller at {self.url} answered SCHEDULE with {type(reply).__name__}: "
                               f"firmware and host disagree on the protocol")
        return out

    def schedule_wire_s(self, rows: dict) -> float:
        """A SCHEDULE of these rows on the wire: in a window, the lead the frames after it need."""
        return len(fp.encode(self._schedule_of(0, rows)[0])) * 10 / self.baudrate

    def _timed_request(self, msg: fp.Message, rows: dict | None) -> fp.Ack:
        """A timed latch, known by its seq before it is sent: when its ACK is lost and the latch
        is due sooner than the retransmission, its LATCHED report comes first (and was dropped
        as unknown). Refused, it is forgotten; unanswered, what the surface shows is unknown."""
        seq = self.next_seq()
        self._timed[seq] = rows
        try:
            ack = self.exchange(fp.encode(replace(msg, seq=seq)), seq, fp.Ack, msg.TYPE.name)
        except RisError as exc:
            self._timed.pop(seq, None)
            if not isinstance(exc, RisNakError):
                self.table = None  # it may have latched, or may yet: read it to know
            raise
        return ack

    def cancel_schedule(self) -> fp.Ack:
        ack = self.request(fp.CancelSchedule())
        self._timed.clear()  # what latched before the cancel was reported before its ack
        return ack

    def on_latched(self, event: fp.Latched) -> None:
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
        """Add `samples` TIME round trips to the clock history (its last CLOCK_WINDOW_S) and fit it."""
        self.exchange_time(samples)
        return self.refit_clock()

    def exchange_time(self, samples: int) -> None:
        """Add `samples` TIME round trips to the clock history, without fitting it."""
        ris_clock.exchange(self, self.clock_history, samples)

    def refit_clock(self) -> ClockFit:
        """Fit the clock history (no use of the port)."""
        self.clock = ris_clock.fit(self, self.clock_history)
        return self.clock

    def prepare(self, plan) -> PreparedPlan:
        return ris_plan.prepare(self, plan)
