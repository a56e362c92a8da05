"""The RIS controller firmware, emulated: exactly as strict as firmware_protocol/PROTOCOL.md.

Transport-free: `handle(msg, host_ns)` returns the replies to send; `due(host_ns)`
runs timed latches whose device time has come and returns their LATCHED events. The front-end
(ris_frontend.py) paces bytes and decides when these are called.
"""

from __future__ import annotations

import bisect
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

import firmware_protocol as fp
from rishw.emulators.clock import DeviceClock
from rishw.emulators.world import World

FIRMWARE_VERSION = (1, 0, 0)
DEDUP_DEPTH = 16
ALL_CAPABILITIES = fp.CAP_TIMED_LATCH | fp.CAP_SCHEDULE | fp.CAP_READ_STAGED | fp.CAP_WRITE_ROWS
NEEDS = {fp.MsgType.LATCH_AT: fp.CAP_TIMED_LATCH, fp.MsgType.SCHEDULE: fp.CAP_SCHEDULE,
         fp.MsgType.CANCEL_SCHEDULE: fp.CAP_SCHEDULE, fp.MsgType.WRITE_ROWS: fp.CAP_WRITE_ROWS}


@dataclass(order=True)
class Scheduled:
    t_us: int
    order: int
    seq: int = field(compare=False)
    rows: dict | None = field(compare=False)  # row -> states; None: latch the staging area (LATCH_AT)


class RisDevice:
    def __init__(self, world: World, clock: DeviceClock, queue_depth: int = 32, max_baud: int = 3_000_000,
                 capabilities: int = ALL_CAPABILITIES) -> None:
        g = world.surface.geometry
        self.world = world
        self.clock = clock
        self.rows, self.cols, self.bits = g.rows, g.cols, g.bits
        self.row_size = fp.row_bytes(self.cols, self.bits)
        self.queue_depth = queue_depth
        self.max_baud = max_baud
        self.capabilities = capabilities  # a smaller controller's: what it lacks is refused (PROTOCOL.md 3)
        self.reset_cause = fp.RESET_POWER_ON
        self.busy = 0  # the next requests answered BUSY (a fault through the backdoor)
        self.queue_full = 0  # the next SCHEDULEs refused QUEUE_FULL (the backdoor: a queue fuller than the host thinks)
        self._power_on(clock.epoch_ns, fp.RESET_POWER_ON)

    # ------------------------------------------------------------------ state
    def _power_on(self, host_ns: int, cause: int) -> None:
        """Power-on, reset or brown-out: drivers at 0, staging and queue lost, counters restart, and
        the clock from 0 after a reset or a brown-out (at power-on it reads what it was made with:
        the controller was on before the emulator began)."""
        if cause != fp.RESET_POWER_ON:
            self.clock.restart(host_ns)
        self.active = np.zeros((self.rows, self.cols), dtype=np.uint8)
        self.staged = self.active.copy()
        self.dirty: set[int] = set()
        self.queue: list[Scheduled] = []
        self.armed: Scheduled | None = None
        self._order = 0
        self.cache: OrderedDict[int, tuple[fp.Message, list]] = OrderedDict()
        self.counters = dict.fromkeys(("rx_frames", "crc_errors", "framing_errors", "naks", "latches", "retransmits"), 0)
        self.last_latch_us = fp.NO_TIME
        self.reset_cause = cause
        with self.world.lock:
            if not np.array_equal(self.world.table(), self.active):
                self.world.apply(self.active, self.world.earliest_switch_ns(host_ns),
                                 source="reset" if cause != fp.RESET_BROWN_OUT else "brown-out")

    def brown_out(self, host_ns: int) -> None:
        self._power_on(host_ns, fp.RESET_BROWN_OUT)

    def count_bad_frame(self, err: fp.ProtocolError) -> None:
        self.counters["crc_errors" if err.kind == "crc" else "framing_errors"] += 1

    def packed(self, table: np.ndarray) -> list[bytes]:
        return [fp.pack_row(row, self.bits) for row in table]

    def _latch(self, rows: dict[int, np.ndarray] | None, host_ns: int, source: str, seq: int, **info) -> int:
        """Apply rows (or every dirty staged row) to the drivers at one instant; device time of apply."""
        if rows is None:
            rows = {m: self.staged[m].copy() for m in sorted(self.dirty)}
            self.dirty.clear()
        if not rows:
            return self.clock.device_us(host_ns)
        for m, states in rows.items():
            self.active[m] = states
            if m not in self.dirty:
                self.staged[m] = states  # the staging view of a clean row is the active row
        self.counters["latches"] += 1
        with self.world.lock:
            host_ns = self.world.earliest_switch_ns(host_ns)
            t_us = self.last_latch_us = self.clock.device_us(host_ns)
            self.world.apply(self.active, host_ns, source=source, seq=seq, device_us=t_us,
                             crc=fp.table_crc(self.packed(self.active)), **info)
        return t_us

    # ------------------------------------------------------------------ requests
    def handle(self, msg: fp.Message, host_ns: int, arrival_ns: int | None = None) -> list[fp.Message]:
        """Replies to one well-formed frame that arrived (its last byte) at arrival_ns and is
        processed at host_ns; a retransmission (same seq, same content) of a request that changes
        state is answered from the cache of the last DEDUP_DEPTH of them and not executed again."""
        self._arrival_ns = host_ns if arrival_ns is None else arrival_ns
        self.counters["rx_frames"] += 1
        cached = None if msg.TYPE in fp.READS else self.cache.get(msg.seq)
        if cached is not None and cached[0] == msg:
            self.counters["retransmits"] += 1
            return cached[1]
        if self.busy:
            self.busy -= 1
            return [self._nak(msg.TYPE, fp.NakCode.BUSY, msg.seq)]
        replies = self._execute(msg, host_ns)
        if msg.TYPE not in fp.READS and not (isinstance(replies[0], fp.Nak) and replies[0].code == fp.NakCode.BUSY):
            self.cache[msg.seq] = (msg, replies)
            self.cache.move_to_end(msg.seq)
            while len(self.cache) > DEDUP_DEPTH:
                self.cache.popitem(last=False)
        if isinstance(msg, fp.Reset):
            self._power_on(host_ns, fp.RESET_COMMAND)
        return replies

    def reject(self, err: fp.ProtocolError) -> list[fp.Message]:
        """A frame with a good CRC but bad content: NAK it (its seq is known)."""
        self.counters["rx_frames"] += 1
        return [self._nak(err.msg_type or 0, err.code or fp.NakCode.INVALID_ARGUMENT, err.seq or 0)]

    def _nak(self, msg_type: int, code: int, seq: int, detail: int = 0) -> fp.Nak:
        self.counters["naks"] += 1
        return fp.Nak(nak_type=msg_type, code=int(code), detail=detail, seq=seq)

    def _ack(self, msg: fp.Message, t_us: int) -> fp.Ack:
        return fp.Ack(acked_type=int(msg.TYPE), t_us=t_us, queue_free=self.queue_depth - len(self.queue), seq=msg.seq)

    def _rows(self, msg, entries) -> dict[int, np.ndarray] | fp.Nak:
        """Validate (row, data) entries all at once: nothing is staged unless every one is good."""
        out = {}
        if not entries:
            return self._nak(msg.TYPE, fp.NakCode.BAD_LENGTH, msg.seq)
        for row, data in entries:
            if row >= self.rows:
                return self._nak(msg.TYPE, fp.NakCode.ROW_OUT_OF_RANGE, msg.seq, row)
            if row in out:
                return self._nak(msg.TYPE, fp.NakCode.INVALID_ARGUMENT, msg.seq, row)
            try:
                out[row] = np.array(fp.unpack_row(data, self.cols, self.bits), dtype=np.uint8)
            except ValueError:
                return self._nak(msg.TYPE, fp.NakCode.BAD_ROW_DATA, msg.seq, row)
        return out

    def _execute(self, msg: fp.Message, host_ns: int) -> list[fp.Message]:
        now_us = self.clock.device_us(host_ns)
        if NEEDS.get(msg.TYPE, 0) & ~self.capabilities:
            return [self._nak(msg.TYPE, fp.NakCode.UNKNOWN_TYPE, msg.seq)]
        if getattr(msg, "staged", False) and not self.capabilities & fp.CAP_READ_STAGED:
            return [self._nak(msg.TYPE, fp.NakCode.INVALID_ARGUMENT, msg.seq)]
        if isinstance(msg, fp.Info):
            caps = self.capabilities
            return [fp.InfoReply(protocol_version=fp.PROTOCOL_VERSION, fw_major=FIRMWARE_VERSION[0],
                                 fw_minor=FIRMWARE_VERSION[1], fw_patch=FIRMWARE_VERSION[2], rows=self.rows,
                                 cols=self.cols, bits=self.bits, queue_depth=self.queue_depth, capabilities=caps,
                                 max_baud=self.max_baud, max_payload=fp.MAX_PAYLOAD, seq=msg.seq)]
        if isinstance(msg, (fp.WriteRow, fp.WriteRows)):
            entries = [(msg.row, msg.data)] if isinstance(msg, fp.WriteRow) else list(msg.rows)
            rows = self._rows(msg, entries)
            if isinstance(rows, fp.Nak):
                return [rows]
            for m, states in rows.items():
                self.staged[m] = states
                self.dirty.add(m)
            t_us = self._latch(None, host_ns, msg.TYPE.name.lower(), msg.seq) if msg.latch else now_us
            return [self._ack(msg, t_us)]
        if isinstance(msg, fp.Latch):
            return [self._ack(msg, self._latch(None, host_ns, "latch", msg.seq))]
        if isinstance(msg, fp.ReadRow):
            if msg.row >= self.rows:
                return [self._nak(msg.TYPE, fp.NakCode.ROW_OUT_OF_RANGE, msg.seq, msg.row)]
            source = self.staged if msg.staged else self.active
            return [fp.RowData(row=msg.row, staged=msg.staged, data=fp.pack_row(source[msg.row], self.bits), seq=msg.seq)]
        if isinstance(msg, fp.TableCrc):
            table = self.staged if msg.staged else self.active
            return [fp.CrcReply(staged=msg.staged, crc=fp.table_crc(self.packed(table)), seq=msg.seq)]
        if isinstance(msg, fp.Status):
            mask = bytearray((self.rows + 7) // 8)
            for m in self.dirty:
                mask[m // 8] |= 1 << (m % 8)
            return [fp.StatusReply(uptime_us=now_us, last_latch_us=self.last_latch_us, **self.counters,
                                   queue_len=len(self.queue), queue_depth=self.queue_depth,
                                   reset_cause=self.reset_cause, dirty_mask=bytes(mask), seq=msg.seq)]
        if isinstance(msg, fp.Reset):
            return [self._ack(msg, now_us)]
        if isinstance(msg, fp.Time):  # stamped at the arrival of the request's last byte
            return [fp.TimeReply(t_us=self.clock.device_us(self._arrival_ns), seq=msg.seq)]
        if isinstance(msg, fp.LatchAt):
            if not self.dirty:
                return [self._nak(msg.TYPE, fp.NakCode.NOTHING_STAGED, msg.seq)]
            if msg.t_us <= now_us:
                return [self._nak(msg.TYPE, fp.NakCode.TIME_PAST, msg.seq)]
            self.armed = Scheduled(msg.t_us, self._next_order(), msg.seq, None)
            return [self._ack(msg, now_us)]
        if isinstance(msg, fp.Schedule):
            rows = self._rows(msg, list(msg.rows))
            if isinstance(rows, fp.Nak):
                return [rows]
            if msg.t_us <= now_us:
                return [self._nak(msg.TYPE, fp.NakCode.TIME_PAST, msg.seq)]
            if len(self.queue) >= self.queue_depth:
                return [self._nak(msg.TYPE, fp.NakCode.QUEUE_FULL, msg.seq)]
            if self.queue_full:
                self.queue_full -= 1
                return [self._nak(msg.TYPE, fp.NakCode.QUEUE_FULL, msg.seq)]
            bisect.insort(self.queue, Scheduled(msg.t_us, self._next_order(), msg.seq, rows))
            return [self._ack(msg, now_us)]
        if isinstance(msg, fp.CancelSchedule):
            self.queue.clear()
            self.armed = None
            return [self._ack(msg, now_us)]
        return [self._nak(msg.TYPE, fp.NakCode.UNKNOWN_TYPE, msg.seq)]  # a reply type sent to the device

    def _next_order(self) -> int:
        self._order += 1
        return self._order

    # ------------------------------------------------------------------ timed latches
    def next_due_ns(self) -> int | None:
        """Host time of the next timed latch, if any."""
        times = [e.t_us for e in self.queue[:1]] + ([self.armed.t_us] if self.armed else [])
        return self.clock.host_ns(min(times)) if times else None

    def due(self, host_ns: int, now_ns: int | None = None) -> list[fp.Latched]:
        """Run every timed latch whose device time has come by host_ns; their events.

        The MCU's timer compare strobes the drivers at the entry's own device time, whenever the
        emulator gets round to it (at now_ns): how late it did (run_late_ns in the World's log)
        is the emulator's, not the device's. Only if a measurement has already seen the surface
        after that instant does the latch take effect later, and LATCHED says when. A LATCH_AT
        that finds nothing staged latches nothing and reports it all the same.
        """
        now_ns = host_ns if now_ns is None else now_ns
        now_us = self.clock.device_us(host_ns)
        events = []
        while True:
            candidates = self.queue[:1] + ([self.armed] if self.armed else [])
            ready = [e for e in candidates if e.t_us <= now_us]
            if not ready:
                return events
            entry = min(ready)
            if entry is self.armed:
                self.armed = None
                source = "latch_at"
            else:
                self.queue.pop(0)
                source = "schedule"
            at_ns = self.clock.host_ns(entry.t_us)
            t_us = self._latch(entry.rows, at_ns, source, entry.seq, run_late_ns=now_ns - at_ns)
            events.append(fp.Latched(t_us=t_us, crc=fp.table_crc(self.packed(self.active)),
                                     queue_len=len(self.queue), seq=entry.seq))
