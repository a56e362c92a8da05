"""The RIS controller's link: frames over any pyserial URL, stop-and-wait with retransmission.

A device path, a pty, `socket://host:port` (a serial-to-Ethernet bridge), `spy://...` for a
traffic dump: the transport is pyserial's `serial_for_url`. Requests are stop-and-wait: one
frame out, its reply back (or a window of them, `exchange_window`, their replies matched by
seq); on a timeout the very same frame (same sequence number) goes again, which the device
answers from its cache if it had already acted, so a lost ACK never applies a row twice or
skips one. A vanished port is reopened within reconnect_s. LATCHED reports, which come
unasked, are kept in `events`.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from contextlib import contextmanager
from urllib.parse import urlsplit

import numpy as np
import serial
import structlog

import firmware_protocol as fp
from rishw import interrupts
from rishw.drivers.bridge import send_at_once
from rishw.errors import RishwError

log = structlog.get_logger("rishw.drivers.ris")

POLL_S = 0.05  # longest single wait on the port, so a deadline is never overshot by more
REMEMBERED = 16  # the device's memory of executed requests (PROTOCOL.md section 5): the most in one window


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


class RisLink:
    def __init__(self, url: str, baudrate: int = 115200, *, timeout_s: float | None = None, retries: int = 3,
                 reconnect_s: float = 5.0) -> None:
        if isinstance(url, str) and url.startswith("socket://"):
            host, _, port = urlsplit(url).netloc.rpartition(":")
            if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
                raise RisError(f"RIS port {url}: give socket://HOST:PORT, the port from 1 to 65535")
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or not 50 <= baudrate <= 20_000_000:
            raise RisError(f"RIS baud rate {baudrate!r}: give a whole number from 50 to 20000000")
        if isinstance(retries, bool) or not isinstance(retries, int) or not 0 <= retries <= 100:
            raise RisError(f"RIS retries {retries!r}: give a whole number from 0 to 100")
        for name, value in (("timeout_s", timeout_s), ("reconnect_s", reconnect_s)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not 0 <= value <= 3600):
                raise RisError(f"RIS {name} {value!r}: give a number of seconds from 0 to 3600")
        self.url = url
        self.baudrate = baudrate
        self.retries = retries
        self.reconnect_s = reconnect_s
        self.fail_fast = False  # a lost port is an error at once, not reopened (failing_fast)
        self._timeout_s = timeout_s
        self.longest_reply = 64  # bytes on the wire; the controller's geometry sets it (RisController)
        self.port: serial.SerialBase | None = None
        self.events: deque[fp.Latched] = deque(maxlen=4096)  # LATCHED notifications, oldest first
        self._decoder = fp.StreamDecoder()
        self._inbox: list[fp.Message] = []
        self.foreign: set[int] = set()  # seqs of frames another process writes (host timing): replies kept
        self.rx_ns = 0  # CLOCK_MONOTONIC of the last read from the port
        self._seq = int(time.monotonic_ns() // 1000) & 0xFFFF  # not 0 after every restart of the host
        self.log = log.bind(port=url)

    # ------------------------------------------------------------------ connection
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
        send_at_once(self.port)
        self._decoder.reset()
        self._inbox.clear()
        try:
            self.port.write(fp.DELIMITER)  # ends any partial frame the device may hold
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise RisConnectionError(f"RIS controller at {self.url}: the port opened but cannot be written ({exc})") \
                from None

    @contextmanager
    def failing_fast(self):
        """Within the block a lost port is an error at once for every caller, never reopened
        within reconnect_s: a run cannot wait seconds on its link while the table turns (an
        unplug mid-run turned the table 5 s on: the clock keeper reopened the port under the
        lock the run's next booking waited for)."""
        was, self.fail_fast = self.fail_fast, True
        try:
            yield self
        finally:
            self.fail_fast = was

    def _lost(self, why: Exception) -> RisConnectionError:
        self.close()
        return RisConnectionError(f"RIS controller at {self.url}: the port was lost ({why}); check the cable or the "
                                  f"bridge")

    def _reconnect(self, why: Exception) -> None:
        if self.fail_fast:
            raise self._lost(why) from None
        self.log.warning("ris port lost, reconnecting", error=str(why), within_s=self.reconnect_s)
        self.close()
        deadline = time.monotonic() + self.reconnect_s
        while True:
            try:
                self._open_port()
                self.log.info("ris port back")
                return
            except RisConnectionError as exc:
                if self.fail_fast:  # a run began meanwhile
                    raise self._lost(why) from None
                if time.monotonic() >= deadline:
                    raise RisConnectionError(f"RIS controller at {self.url} vanished and did not come back within "
                                             f"{self.reconnect_s:g} s ({why}); check the USB cable or the bridge, "
                                             f"then reconnect") from exc
                time.sleep(0.05)

    # ------------------------------------------------------------------ requests
    def next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def timeout_for(self, frame: bytes, replies: int = 1) -> float:
        """Frame out, the longest replies back, the device's processing, and margin for the OS."""
        wire_s = (len(frame) + replies * self.longest_reply) * 10 / self.baudrate * 2
        if self._timeout_s is not None:  # as given for one request; a window's wire time added
            return self._timeout_s + (wire_s if replies > 1 else 0.0)
        return 0.05 + wire_s

    def request(self, msg: fp.Message, expect: type = fp.Ack):
        """Send msg (a fresh seq is assigned), return its reply of type `expect`."""
        seq = self.next_seq()
        msg = dataclasses.replace(msg, seq=seq)
        return self.exchange(fp.encode(msg), seq, expect, msg.TYPE.name)

    def exchange(self, frame: bytes, seq: int, expect: type, what: str):
        """Write an encoded frame, wait for the reply with its seq; retransmit the same frame on a
        timeout (a window of one)."""
        reply = self.exchange_window([(frame, seq)], what)[seq]
        if isinstance(reply, fp.Nak):
            raise self.refused(what, reply)
        if not isinstance(reply, expect):
            raise RisError(f"RIS controller at {self.url} answered {what} with {type(reply).__name__}, "
                           f"expected {expect.__name__}: firmware and host disagree on the protocol")
        return reply

    def exchange_window(self, frames: list[tuple[bytes, int]], what: str, replies: dict | None = None) -> dict:
        """Several encoded frames written back to back (one write), then their replies read, each
        matched by its seq (the device answers in the order the frames arrived): one round trip
        for the window instead of one per frame. The frames unanswered within the window's timeout
        go again, as the same bytes: the device answers a state-changing
        request it executed from its memory of the last REMEMBERED, so a window holds no more.
        BUSY is sent again, like a timeout. Returns {seq: reply}, NAKs included (the caller
        decides: a refusal in the middle of a window is the caller's to order); into `replies`
        if given, which then holds what came also when the window is cut short."""
        if not 0 < len(frames) <= REMEMBERED:
            raise ValueError(f"a window of {len(frames)} frames: from 1 to {REMEMBERED}")
        replies = {} if replies is None else replies
        todo = list(frames)
        for attempt in range(self.retries + 1):
            data = b"".join(frame for frame, _ in todo)
            try:
                if self.port is None:
                    raise serial.SerialException("port closed")
                self.port.write(data)
                self._wait_replies({seq for _, seq in todo}, self.timeout_for(data, len(todo)), replies)
            except (serial.SerialException, OSError) as exc:
                self._reconnect(exc)
                continue
            busy = [seq for seq, r in replies.items() if isinstance(r, fp.Nak) and r.code == fp.NakCode.BUSY]
            for seq in busy if attempt < self.retries else ():
                del replies[seq]
            todo = [(frame, seq) for frame, seq in todo if seq not in replies]
            if not todo:
                return replies
            if busy:
                time.sleep(self.timeout_for(data, len(todo)))
            else:
                self.log.warning("ris reply timeout, retransmitting", request=what, seqs=[q for _, q in todo],
                                 attempt=attempt + 1)
        raise RisTimeoutError(f"RIS controller at {self.url}: no reply to {what} after {self.retries + 1} tries of "
                              f"{self.timeout_for(data, len(todo)) * 1e3:.0f} ms; check power, the baud rate "
                              f"({self.baudrate}) and the cable")

    def restarted(self, seen: str) -> RisStateError:
        """The device restarted (PROTOCOL.md 5: a reset or a brown-out; table, staging and queue lost)."""
        return RisStateError(f"RIS controller at {self.url} restarted ({seen}): a reset or a brown-out lost its "
                             f"table and its timed latches; check its supply (`rishw ris status`: reset_cause)")

    def refused(self, what: str, reply: fp.Nak) -> RisNakError:
        return RisNakError(f"RIS controller at {self.url} refused {what}: {reply.meaning} "
                           f"(code 0x{reply.code:02x}, detail {reply.detail})", reply.code)

    def round_trip(self, frame: bytes, seq: int):
        """One try of an encoded frame: (host clock just before the write, the reply or None).
        The reply's arrival is `rx_ns`. A lost port is reopened (and the try gives None)."""
        written = time.monotonic_ns()
        try:
            if self.port is None:
                raise serial.SerialException("port closed")
            self.port.write(frame)
            return written, self._wait_reply(seq, self.timeout_for(frame))
        except (serial.SerialException, OSError) as exc:
            self._reconnect(exc)
            return written, None

    def _wait_reply(self, seq: int, timeout: float):
        replies: dict = {}
        self._wait_replies({seq}, timeout, replies)
        return replies.get(seq)

    def _wait_replies(self, seqs: set, timeout: float, replies: dict) -> None:
        """Into `replies` every reply to seqs that comes within timeout (until all have)."""
        deadline = time.monotonic() + timeout
        while True:
            for msg in self._inbox:
                if msg.seq in seqs and msg.seq not in replies:
                    replies[msg.seq] = msg
            self._forget_answered()
            remaining = deadline - time.monotonic()
            if seqs <= replies.keys() or remaining <= 0:
                return
            self._receive(remaining)

    def _forget_answered(self) -> None:
        """Drop what waits in the inbox but the replies to other writers' frames: anything else
        is a late duplicate of an answered request (a TIME exchange dropped the ACK of a step
        process's last write, which the end of a run then waited for in vain)."""
        self._inbox = [m for m in self._inbox if m.seq in self.foreign] if self.foreign else []

    def poll_replies(self, seqs) -> dict:
        """Read what has arrived and return the replies to the given seqs (frames another process
        wrote to this port: the step process of host timing); LATCHED reports go to `events`."""
        self._poll(0.0)
        wanted = set(seqs)
        found = {m.seq: m for m in self._inbox if m.seq in wanted}
        self._inbox = [m for m in self._inbox if m.seq not in wanted]
        return found

    def unread(self, replies) -> None:
        """Replies from poll_replies not handled after all (the caller was cut short): kept for
        the next."""
        self._inbox[:0] = list(replies)

    def _poll(self, wait_s: float) -> None:
        """_receive outside a request: a lost port is an error now, not a reconnection that keeps
        the caller (a run's step loop) waiting reconnect_s; the next request reopens it (but
        within failing_fast)."""
        try:
            self._receive(wait_s)
        except (serial.SerialException, OSError) as exc:
            raise self._lost(exc) from None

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
        with interrupts.held():  # bytes read are decoded and kept before a signal raises
            data = self.port.read(max(1, self.port.in_waiting))
            while data and self.port.in_waiting:  # socket:// says 1 for "some", a serial port the count
                data += self.port.read(self.port.in_waiting)
            self.rx_ns = time.monotonic_ns()
            for msg in self._decoder.feed(data):
                if isinstance(msg, fp.Latched):
                    self.on_latched(msg)
                    self.events.append(msg)
                else:
                    self._inbox.append(msg)

    def read_events(self) -> deque[fp.Latched]:
        """Read what has arrived; the LATCHED reports not yet taken, oldest first, in place: the
        caller pops and records each inside interrupts.held(), so a signal loses none
        (poll_events' list, taken at once, lost a latch to a Ctrl-C)."""
        self._poll(0.0)
        return self.events

    def poll_events(self, wait_s: float = 0.0) -> list[fp.Latched]:
        """Read what has arrived (waiting up to wait_s for something) and return the LATCHED events."""
        deadline = time.monotonic() + wait_s
        while True:
            self._poll(max(0.0, deadline - time.monotonic()))
            if self.events or time.monotonic() >= deadline:
                events = list(self.events)
                self.events.clear()
                return events

    def on_latched(self, event: fp.Latched) -> None:
        """A LATCHED report has arrived (before it is queued in `events`)."""
