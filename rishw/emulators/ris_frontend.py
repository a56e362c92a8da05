"""The RIS controller's UART, emulated: bytes paced at the configured baud, faults on demand.

One thread runs an event loop over the ports: a frame is acted on only when its last byte
would have arrived on a real wire (10 bit times a byte, 8N1) plus the processing delay, a
reply reaches the host only when its last byte would have, and timed latches run at their
device time. The device acts at these modelled instants even when the loop gets to them late
(the VM took the CPU, the garbage collector held the GIL); the loop wakes a little early and
spins the last stretch so that it rarely does, and replies never leave before they are made.
"""

from __future__ import annotations

import heapq
import itertools
import os
import queue
import random
import select
import time
from concurrent.futures import Future

import firmware_protocol as fp
from rishw.emulators.loop import SelectLoop
from rishw.emulators.ris_device import RisDevice

SPIN_NS = 1_500_000  # wake this early for a timed latch, then spin
ACTION_SPIN_NS = 300_000  # and this early for any other action (frame processing, a reply due)


def realtime_priority(priority: int = 10) -> bool:
    """SCHED_FIFO for the calling thread where permitted (a real MCU's timer does not wait for the
    OS); every spin in this loop is bounded, so the kernel's RT throttling is never needed."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


class RisFrontend(SelectLoop):
    def __init__(self, device: RisDevice, ports: list, baud: int = 115200, processing_delay_s: float = 100e-6,
                 seed: int = 0) -> None:
        super().__init__()
        self.device = device
        self.ports = ports
        self.baud = baud
        self.byte_ns = int(10e9 / baud)
        self.processing_ns = int(processing_delay_s * 1e9)
        self._rng = random.Random(seed)
        self._actions: list = []  # heap of (due_ns, order, kind, port, payload)
        self._order = itertools.count()
        self._decoders = {id(p): fp.StreamDecoder(on_error=self._bad_frame, accept=fp.REQUESTS) for p in ports}
        self._rx_busy = {id(p): 0 for p in ports}
        self._tx_busy = {id(p): 0 for p in ports}
        self._pending_errors: list = []
        self._commands: queue.Queue = queue.Queue()
        # faults, set through the backdoor
        self.corrupt_bytes = 0
        self.drop_replies = 0
        self.garble_latched: set[int] = set()  # LATCHED reports to send with a CRC error (0: the next), every port
        self.latched_sent = 0  # LATCHED reports sent since garble_latched was set
        self.extra_delay_ns = 0
        self.extra_delay_count = 0

    # ------------------------------------------------------------------ control (any thread)
    def start(self) -> None:
        self.device.world.input_waiting = self._input_waiting
        self.start_threads((self._loop, "ris-frontend"))

    def stop(self) -> None:
        self.stop_threads()
        for p in self.ports:
            p.close()

    def call(self, fn, *args):
        """Run fn(*args) on the front-end's thread (so it never races the device) and return its result."""
        fut: Future = Future()
        self._commands.put((fut, fn, args))
        self.wake()
        return fut.result(timeout=5)

    # ------------------------------------------------------------------ loop
    def _loop(self) -> None:
        realtime_priority()
        while self.running:
            now = time.monotonic_ns()
            deadline = self._next_deadline()
            # at most a second: a valid far-future latch (t_us = 2**63) must not overflow select
            timeout = 1.0 if deadline is None else min(1.0, max(0.0, (deadline - now) / 1e9))
            readable = self.wait([fd for p in self.ports for fd in p.fds()], timeout)
            woke = time.monotonic_ns()  # bytes became readable no later than this
            if readable:
                with self.device.world.taking_input():
                    for p in self.ports:
                        for fd in p.fds():
                            if fd in readable:
                                self._receive(p, fd, woke)
                    self.device.world.announce_switch(self._next_switch_ns())
            self._run_due()
            self._run_commands()  # a backdoor request happens now, after everything due before it
            self.device.world.announce_switch(self._next_switch_ns())

    def _run_commands(self) -> None:
        while True:
            try:
                fut, fn, args = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                fut.set_result(fn(*args))
            except Exception as exc:  # reported to the caller, never kills the loop
                fut.set_exception(exc)

    def _next_switch_ns(self) -> int | None:
        """The soonest instant this controller may switch the surface: its next timed latch, or a
        frame received and not yet acted on (it may latch), for the World's measurements to wait for."""
        times = [due for due, _, kind, _, _ in self._actions if kind == "frame"]
        latch = self.device.next_due_ns()
        if latch is not None:
            times.append(latch)
        return min(times) if times else None

    def _input_waiting(self) -> bool:
        """Whether bytes from the host wait unread (any thread: the World's measurements ask)."""
        try:
            return bool(select.select([fd for p in self.ports for fd in p.input_fds()], [], [], 0)[0])
        except (OSError, ValueError):  # a port closed meanwhile
            return False

    def _next_deadline(self) -> int | None:
        """When the loop must be awake: early enough to spin to the next action or latch."""
        times = [self._actions[0][0] - ACTION_SPIN_NS] if self._actions else []
        latch = self.device.next_due_ns()
        if latch is not None:
            times.append(latch - SPIN_NS)
        return min(times) if times else None

    def _schedule(self, due_ns: int, kind: str, port, payload) -> None:
        heapq.heappush(self._actions, (due_ns, next(self._order), kind, port, payload))

    def _receive(self, port, fd: int, now: int) -> None:
        data = port.read(fd)
        key = id(port)
        if data is None:  # the host went away: a half-received frame is lost
            self._decoders[key].reset()
            return
        if not data:
            return
        if self.corrupt_bytes:
            n = min(self.corrupt_bytes, len(data))
            self.corrupt_bytes -= n
            data = bytes(b ^ self._rng.randrange(1, 256) for b in data[:n]) + data[n:]
        start = max(min(now, port.rx_ns), self._rx_busy[key])  # from the arrival (the kernel's stamp over TCP)
        self._rx_busy[key] = start + len(data) * self.byte_ns
        decoder = self._decoders[key]
        pos = 0
        while pos < len(data):
            end = data.find(0, pos)
            end = len(data) - 1 if end < 0 else end
            arrival = start + (end + 1) * self.byte_ns
            self._pending_errors = []
            for msg in decoder.feed(data[pos:end + 1]):
                self._schedule(arrival + self.processing_ns, "frame", port, (msg, arrival))
            for err in self._pending_errors:
                self._schedule(arrival + self.processing_ns, "reject", port, err)
            pos = end + 1

    def _bad_frame(self, err: fp.ProtocolError) -> None:
        if err.seq is not None:
            self._pending_errors.append(err)
        else:
            self.device.count_bad_frame(err)

    def _run_due(self) -> None:
        """Do what is due in the order of its modelled instants, spinning the last stretch to each."""
        while True:
            now = time.monotonic_ns()
            latch = self.device.next_due_ns()
            action = self._actions[0][0] if self._actions else None
            latch_next = latch is not None and (action is None or latch <= action)
            due = latch if latch_next else action
            if due is None or due - now > (SPIN_NS if latch_next else ACTION_SPIN_NS):
                return
            while time.monotonic_ns() < due:
                pass
            now = time.monotonic_ns()
            if latch_next:
                for event in self.device.due(due, now):
                    garble, self.latched_sent = self.latched_sent in self.garble_latched, self.latched_sent + 1
                    for p in self.ports:
                        if p.fds():
                            self._transmit(p, event, now, garble)
                continue
            _, _, kind, port, payload = heapq.heappop(self._actions)
            if kind == "write":
                port.write(payload)
            elif kind == "frame":  # the device acts at its modelled instant, however late the loop is
                msg, arrival = payload
                for reply in self.device.handle(msg, due, arrival):
                    self._transmit(port, reply, now)
            elif kind == "reject":
                for reply in self.device.reject(payload):
                    self._transmit(port, reply, now)

    def _transmit(self, port, reply: fp.Message, now: int, garble: bool = False) -> None:
        if self.drop_replies and not isinstance(reply, fp.Latched):
            self.drop_replies -= 1
            return
        delay = 0
        if self.extra_delay_count:
            self.extra_delay_count -= 1
            delay = self.extra_delay_ns
        data = fp.encode(reply)
        if garble:  # the CRC's last byte changed, never to the 0 delimiter
            data = data[:-2] + bytes([data[-2] % 255 + 1]) + data[-1:]
        key = id(port)
        start = max(now + delay, self._tx_busy[key])
        done = start + len(data) * self.byte_ns
        self._tx_busy[key] = done
        self._schedule(done, "write", port, data)

    # ------------------------------------------------------------------ faults (front-end thread)
    def unplug(self) -> None:
        for p in self.ports:
            p.unplug()
            self._decoders[id(p)].reset()
        self._actions = [a for a in self._actions if a[2] != "write"]
        heapq.heapify(self._actions)

    def plug(self) -> None:
        for p in self.ports:
            p.plug()

    def brown_out(self) -> None:
        """The MCU loses its RAM: frames received and not yet processed go with it."""
        self._actions = [a for a in self._actions if a[2] == "write"]
        heapq.heapify(self._actions)
        for decoder in self._decoders.values():
            decoder.reset()
        self.device.brown_out(time.monotonic_ns())
