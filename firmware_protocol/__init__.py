"""The wire contract between the host and the RIS controller firmware (see PROTOCOL.md).

Standard library only: it knows bytes and messages, nothing of sessions, time or numpy.
"""

from firmware_protocol.codec import (DELIMITER, MAX_ENCODED, MAX_FRAME, MAX_PAYLOAD, PROTOCOL_VERSION, ProtocolError,
                                     StreamDecoder, crc32, decode, decode_body, encode, frame_body, pack_row,
                                     row_bytes, table_crc, unpack_row)
from firmware_protocol.messages import (CAP_READ_STAGED, CAP_SCHEDULE, CAP_TIMED_LATCH, CAP_WRITE_ROWS, NAK_MEANING,
                                        NO_TIME, READS, REQUESTS, RESET_BROWN_OUT, RESET_COMMAND, RESET_POWER_ON,
                                        RESET_WATCHDOG, Ack, CancelSchedule, CrcReply, Info, InfoReply, Latch,
                                        LatchAt, Latched, Message, MsgType, Nak, NakCode, ReadRow, Reset, RowData,
                                        Schedule, Status, StatusReply, TableCrc, Time, TimeReply, WriteRow, WriteRows)

__all__ = [name for name in dir() if not name.startswith("_") and name not in ("codec", "messages", "cobs")]
