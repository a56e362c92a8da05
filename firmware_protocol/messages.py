"""The messages of the RIS controller protocol, field by field (PROTOCOL.md section 4)."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum


class MsgType(IntEnum):
    # host -> device
    INFO = 0x01
    WRITE_ROW = 0x02
    WRITE_ROWS = 0x03
    LATCH = 0x04
    READ_ROW = 0x05
    TABLE_CRC = 0x06
    STATUS = 0x07
    RESET = 0x08
    TIME = 0x09
    LATCH_AT = 0x0A
    SCHEDULE = 0x0B
    CANCEL_SCHEDULE = 0x0C
    # device -> host
    ACK = 0x80
    INFO_REPLY = 0x81
    ROW_DATA = 0x82
    CRC_REPLY = 0x83
    STATUS_REPLY = 0x84
    TIME_REPLY = 0x85
    LATCHED = 0x90
    NAK = 0xFF


class NakCode(IntEnum):
    UNKNOWN_TYPE = 0x01
    BAD_LENGTH = 0x02
    BAD_VERSION = 0x03
    ROW_OUT_OF_RANGE = 0x04
    BAD_ROW_DATA = 0x05
    NOTHING_STAGED = 0x06
    TIME_PAST = 0x07
    QUEUE_FULL = 0x08
    INVALID_ARGUMENT = 0x09
    BUSY = 0x0A


NAK_MEANING = {
    NakCode.UNKNOWN_TYPE: "the device does not know this message type",
    NakCode.BAD_LENGTH: "the payload length does not fit the message type",
    NakCode.BAD_VERSION: "the device does not speak this protocol version",
    NakCode.ROW_OUT_OF_RANGE: "row index beyond the surface",
    NakCode.BAD_ROW_DATA: "row data has the wrong size or sets padding bits or states beyond 2^bits",
    NakCode.NOTHING_STAGED: "a timed latch with no staged rows",
    NakCode.TIME_PAST: "the requested device time has already passed; nothing was applied",
    NakCode.QUEUE_FULL: "the queue of scheduled latches is full",
    NakCode.INVALID_ARGUMENT: "a field holds a value the protocol does not allow (reserved bits, selector)",
    NakCode.BUSY: "the device cannot take the request now; send it again (same sequence number)",
}

CAP_TIMED_LATCH = 1 << 0
CAP_SCHEDULE = 1 << 1
CAP_READ_STAGED = 1 << 2
CAP_WRITE_ROWS = 1 << 3

RESET_POWER_ON = 0
RESET_COMMAND = 1
RESET_BROWN_OUT = 2
RESET_WATCHDOG = 3

NO_TIME = 0xFFFF_FFFF_FFFF_FFFF  # last_latch_us before any latch


@dataclass(frozen=True)
class Message:
    seq: int = field(default=0, kw_only=True)
    TYPE = None


# ---------------------------------------------------------------- host -> device
@dataclass(frozen=True)
class Info(Message):
    TYPE = MsgType.INFO


@dataclass(frozen=True)
class WriteRow(Message):
    row: int
    data: bytes
    latch: bool = False
    TYPE = MsgType.WRITE_ROW


@dataclass(frozen=True)
class WriteRows(Message):
    rows: tuple  # ((row, data), ...), every data of the same length
    latch: bool = True
    TYPE = MsgType.WRITE_ROWS


@dataclass(frozen=True)
class Latch(Message):
    TYPE = MsgType.LATCH


@dataclass(frozen=True)
class ReadRow(Message):
    row: int
    staged: bool = False
    TYPE = MsgType.READ_ROW


@dataclass(frozen=True)
class TableCrc(Message):
    staged: bool = False
    TYPE = MsgType.TABLE_CRC


@dataclass(frozen=True)
class Status(Message):
    TYPE = MsgType.STATUS


@dataclass(frozen=True)
class Reset(Message):
    TYPE = MsgType.RESET


@dataclass(frozen=True)
class Time(Message):
    TYPE = MsgType.TIME


@dataclass(frozen=True)
class LatchAt(Message):
    t_us: int
    TYPE = MsgType.LATCH_AT


@dataclass(frozen=True)
class Schedule(Message):
    t_us: int
    rows: tuple  # ((row, data), ...)
    TYPE = MsgType.SCHEDULE


@dataclass(frozen=True)
class CancelSchedule(Message):
    TYPE = MsgType.CANCEL_SCHEDULE


# ---------------------------------------------------------------- device -> host
@dataclass(frozen=True)
class Ack(Message):
    acked_type: int
    t_us: int
    queue_free: int = 0
    TYPE = MsgType.ACK


@dataclass(frozen=True)
class Nak(Message):
    nak_type: int
    code: int
    detail: int = 0
    TYPE = MsgType.NAK

    @property
    def meaning(self) -> str:
        try:
            return NAK_MEANING[NakCode(self.code)]
        except ValueError:
            return f"unknown error code 0x{self.code:02x}"


@dataclass(frozen=True)
class InfoReply(Message):
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    rows: int
    cols: int
    bits: int
    queue_depth: int
    capabilities: int
    max_baud: int
    max_payload: int
    TYPE = MsgType.INFO_REPLY


@dataclass(frozen=True)
class RowData(Message):
    row: int
    staged: bool
    data: bytes
    TYPE = MsgType.ROW_DATA


@dataclass(frozen=True)
class CrcReply(Message):
    staged: bool
    crc: int
    TYPE = MsgType.CRC_REPLY


@dataclass(frozen=True)
class StatusReply(Message):
    uptime_us: int
    last_latch_us: int
    rx_frames: int
    crc_errors: int
    framing_errors: int
    naks: int
    latches: int
    retransmits: int
    queue_len: int
    queue_depth: int
    reset_cause: int
    dirty_mask: bytes  # bit m of byte m // 8 set: row m staged and not latched
    TYPE = MsgType.STATUS_REPLY

    def dirty_rows(self) -> list[int]:
        return [i for i in range(len(self.dirty_mask) * 8) if self.dirty_mask[i // 8] >> (i % 8) & 1]


@dataclass(frozen=True)
class TimeReply(Message):
    t_us: int
    TYPE = MsgType.TIME_REPLY


@dataclass(frozen=True)
class Latched(Message):
    """Unsolicited: a timed latch ran. seq is that of the LATCH_AT or SCHEDULE that set it."""

    t_us: int
    crc: int
    queue_len: int
    TYPE = MsgType.LATCHED


# fixed-size fields of each type, in order; the types with a trailing variable part are coded
# by hand in codec.py
FIXED = {
    MsgType.INFO: ("", ()),
    MsgType.LATCH: ("", ()),
    MsgType.STATUS: ("", ()),
    MsgType.RESET: ("", ()),
    MsgType.TIME: ("", ()),
    MsgType.CANCEL_SCHEDULE: ("", ()),
    MsgType.READ_ROW: ("<HB", ("row", "staged")),
    MsgType.TABLE_CRC: ("<B", ("staged",)),
    MsgType.LATCH_AT: ("<Q", ("t_us",)),
    MsgType.ACK: ("<BQB", ("acked_type", "t_us", "queue_free")),
    MsgType.NAK: ("<BBH", ("nak_type", "code", "detail")),
    MsgType.INFO_REPLY: ("<BBBBHHBBIIH", ("protocol_version", "fw_major", "fw_minor", "fw_patch", "rows", "cols",
                                          "bits", "queue_depth", "capabilities", "max_baud", "max_payload")),
    MsgType.CRC_REPLY: ("<BI", ("staged", "crc")),
    MsgType.TIME_REPLY: ("<Q", ("t_us",)),
    MsgType.LATCHED: ("<QIB", ("t_us", "crc", "queue_len")),
}
STATUS_FIXED = struct.Struct("<QQIIIIIIBBB")

CLASSES = {cls.TYPE: cls for cls in (Info, WriteRow, WriteRows, Latch, ReadRow, TableCrc, Status, Reset, Time,
                                     LatchAt, Schedule, CancelSchedule, Ack, Nak, InfoReply, RowData, CrcReply,
                                     StatusReply, TimeReply, Latched)}
REQUESTS = frozenset(t for t in MsgType if t < 0x80)
# requests that change nothing: executed afresh every time, never answered from the dedup cache
# (a cached TIME reply would be a stale reading of the clock)
READS = frozenset({MsgType.INFO, MsgType.READ_ROW, MsgType.TABLE_CRC, MsgType.STATUS, MsgType.TIME})
