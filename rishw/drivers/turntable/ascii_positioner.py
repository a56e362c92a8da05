"""A positioner controller with the ETS-Lindgren 2090 ASCII command set, on RS-232 (or a pyserial URL).

CR-terminated commands, LF-terminated replies, 9600 8N1 by default. The position is polled as
fast as the controller answers (`CP?`), each reading stamped with the midpoint of its query's
round trip: the controller sampled it somewhere in between (a reading whose round trip was slow
is not published: it cannot be timed). Speeds are the controller's presets
S1 .. S8 (2090 GPIB reference, `S#`; `S?` answers 1 .. 8), whose speeds are part of its set-up
and so of our configuration.

The protocol has no tags to pair a reply with its query, so after a query that timed out or got
an answer of the wrong form, the line is resynchronised by `*IDN?` (replies come in order, and
only that one has commas); the first identification is preceded by a bare CR (ending whatever
another program left in the controller's line buffer), drained and retried. The controller has no watchdog: if this host dies the
table keeps its last command (docs/turntable.md).

Faults are the controller's front-panel errors, its Device Dependent Error Register (2090
manual, `ERR?`, p. 112: motor not moving, hard limit hit, ...). Reading `ERR?` clears it, so the
driver watches it without reading it: `ERE 65535` at open makes any error set bit 0 (DDE) of the
Status Byte, which `*STB?` reads without clearing (p. 135), polled beside the position; which
bits are set is found the same way, one enable bit at a time. A fault found is latched and
reported until `reset_fault()`, the one place `ERR?` is read (and so cleared), logged with its bits.
"""

from __future__ import annotations

import re
import termios
import threading
import time
from collections import deque

import serial

from rishw.drivers.turntable.base import PositionSample, Turntable, TurntableError, TurntableFault, TurntableStatus
from rishw.priority import raise_thread_priority

SPEED_PRESETS_DEG_S = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 15.0, 20.0)  # S1 .. S8, per the controller's set-up
# readings come in 0.1 deg steps: velocity is taken over this window, not between two readings
READING_STEP_DEG = 0.1
VELOCITY_WINDOW_NS = 250_000_000
LINK_ERRORS = (serial.SerialException, OSError, termios.error)
NUMBER = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)")
QUIET_S = 0.1  # a drained line has been silent this long
STATUS_EVERY = 8  # a *STB? after this many CP? polls (about 8 a second at 9600 baud)
STB_DDE = 0x01
ERR_BITS = {1: "parameters lost", 2: "motor not moving (the controller stopped it)", 3: "motor not stopping",
            4: "moving the wrong direction", 5: "hard limit hit", 6: "polarization limit violation",
            7: "communication with the device lost", 8: "flotation violation", 9: "encoder failure"}


class AsciiPositioner(Turntable):
    def __init__(self, url: str, baudrate: int = 9600, timeout_s: float = 0.5, poll: bool = True,
                 speed_presets=SPEED_PRESETS_DEG_S, lost_after_s: float = 1.0, reset_fault: bool = False,
                 **limits) -> None:
        super().__init__(**limits)
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or not 50 <= baudrate <= 20_000_000:
            raise TurntableError(f"baud={baudrate!r}: give a whole number from 50 to 20000000")
        presets = tuple(speed_presets)
        if not (1 <= len(presets) <= 8 and all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0
                                               for v in presets)):
            raise TurntableError(f"speed_presets={list(presets)!r}: give 1 to 8 speeds > 0 in deg/s, "
                                 f"for the presets S1 .. S8 as the controller is set up")
        if not (isinstance(baudrate, int) and not isinstance(baudrate, bool) and baudrate > 0):
            raise TurntableError(f"baud={baudrate!r}: must be a whole number > 0")
        if not isinstance(url, str) or not url:
            raise TurntableError(f"port={url!r}: give the positioner's port or pyserial URL as a string")
        self.url, self.baudrate, self.timeout_s, self.poll = url, baudrate, timeout_s, poll
        self.speed_presets = presets
        self.lost_after_s = lost_after_s
        self.name = f"positioner at {url}"
        self.port: serial.SerialBase | None = None
        self._io = threading.Lock()
        self._running = False
        self._poller: threading.Thread | None = None
        self._recent: deque = deque()  # (t_ns, angle) over the velocity window
        self._min_rtt = 10**12
        self.lost: str | None = None
        self.imprecise_samples = 0  # readings not published: their round trip was too slow to time them
        self.identity = ""
        self._in_sync = True
        self.reset_fault_at_open = reset_fault
        self._fault: str | None = None  # latched until reset_fault()
        self._limits_set = False

    def open(self) -> None:
        try:
            self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise TurntableError(f"{self.name}: cannot open the port ({exc}); check the cable and the adapter") from None
        try:
            self.identity = self._identify()
            self.command("N2")  # one decimal
            self.command("ERE 65535")  # every front-panel error shows in the Status Byte (DDE)
            if self._device_fault() and self.reset_fault_at_open:
                self.reset_fault()  # asked for explicitly; logged with its bits; sets the limits
            if self._fault:  # reported, not cleared: stop and status still work, moves are refused
                self.log.error("turntable fault at open; moves refused until reset_fault() (--reset-fault)",
                               port=self.url, fault=self._fault)
            elif not self._limits_set:
                self._set_limits()
        except BaseException:
            self.close()
            raise
        if self.poll:
            self._running = True
            self._poller = threading.Thread(target=self._poll, name="positioner-poll", daemon=True)
            self._poller.start()
        self.log.info("positioner connected", port=self.url, identity=self.identity)

    def _set_limits(self) -> None:
        """Our soft limits become the controller's, so CW, CC and SK stop at them too."""
        self.command(f"LL {self.min_deg:.1f}")
        self.command(f"UL {self.max_deg:.1f}")
        limits = (self._number("LL?"), self._number("UL?"))
        if limits != (round(self.min_deg, 1), round(self.max_deg, 1)):
            raise TurntableError(f"{self.name}: the controller keeps limits {limits}, not {self.min_deg:g} .. "
                                 f"{self.max_deg:g}; narrow min_deg/max_deg to what it can reach")
        self._limits_set = True

    def _identify(self, attempts: int = 3) -> str:
        """*IDN?, after ending any partial line another program left, drained and retried."""
        with self._io:
            self._write("")  # a bare CR: whatever was half-sent becomes one (unknown) command
            for attempt in range(attempts):
                self._drain()
                try:
                    reply = self._query("*IDN?")[0]
                except TurntableError:
                    continue
                if "," in reply:
                    return reply
        raise TurntableError(f"{self.name}: no identification (*IDN?) after {attempts} tries; check power, the "
                             f"cable and the baud rate ({self.baudrate})")

    def close(self) -> None:
        self._running = False
        if self._poller is not None and self._poller is not threading.current_thread():
            self._poller.join(timeout=2)
        if self.port is not None:
            try:
                self.port.close()
            except LINK_ERRORS:
                pass
            self.port = None

    # ------------------------------------------------------------------ line protocol
    def command(self, text: str) -> None:
        with self._io:
            self._write(text)

    def query(self, text: str) -> str:
        with self._io:
            return self._query(text)[0]

    def _link_error(self, what: str, exc: Exception) -> TurntableError:
        self.lost = self.lost or f"{what} failed ({type(exc).__name__}: {exc})"
        return TurntableError(f"{self.name}: {what} failed ({exc}); check the cable and the adapter")

    def _write(self, text: str) -> None:
        if self.port is None:
            raise TurntableError(f"{self.name}: not open")
        try:
            self.port.write(text.encode("ascii") + b"\r")
        except LINK_ERRORS as exc:
            raise self._link_error(f"write of {text!r}", exc) from None

    def _drain(self) -> None:
        """Read and drop what arrives until the line has been quiet for QUIET_S (at most 2 s)."""
        deadline = time.monotonic() + 2.0
        try:
            self.port.reset_input_buffer()
            quiet_since = time.monotonic()
            while time.monotonic() - quiet_since < QUIET_S and time.monotonic() < deadline:
                if self.port.in_waiting:
                    self.port.read(self.port.in_waiting)
                    quiet_since = time.monotonic()
                else:
                    time.sleep(0.01)
        except LINK_ERRORS as exc:
            raise self._link_error("read", exc) from None

    def _resync(self) -> None:
        """Replies come in order: after `*IDN?` is answered (the only reply with commas), nothing
        late is left on the line. Until that is seen, every query starts by trying again."""
        self._in_sync = False
        self._write("*IDN?")
        deadline = time.monotonic() + 4 * self.timeout_s
        try:
            while time.monotonic() < deadline:
                if b"," in self.port.read_until(b"\n"):
                    self._in_sync = True
                    return
        except LINK_ERRORS as exc:
            raise self._link_error("read", exc) from None

    def _query(self, text: str, expect: re.Pattern | None = None) -> tuple[str, int, int]:
        if not self._in_sync:
            self._resync()
            if not self._in_sync:
                raise TurntableError(f"{self.name}: the controller does not answer *IDN? to resynchronise; "
                                     f"check power and the cable")
        try:
            self.port.reset_input_buffer()
        except LINK_ERRORS as exc:
            raise self._link_error("read", exc) from None
        sent = time.monotonic_ns()
        self._write(text)
        try:
            line = self.port.read_until(b"\n")
        except LINK_ERRORS as exc:
            raise self._link_error("read", exc) from None
        received = time.monotonic_ns()
        if not line.endswith(b"\n"):
            self._resync()  # a late reply must not be taken for the next query's
            raise TurntableError(f"{self.name}: no answer to {text!r} within {self.timeout_s:g} s; "
                                 f"check power, the cable and the baud rate ({self.baudrate})")
        reply = line.decode("ascii", "replace").strip()
        if expect is not None and not expect.fullmatch(reply):
            self._resync()
            raise TurntableError(f"{self.name}: answer {reply!r} to {text} is not what it asks for; "
                                 f"check the baud rate and that no other program uses the port")
        return reply, sent, received

    def check_link(self) -> None:
        if self.port is None:
            raise TurntableError(f"{self.name}: not open")
        if self.lost:
            raise TurntableError(f"{self.name}: link lost ({self.lost}); positions stopped. Check the cable, "
                                 f"then open it again")
        if self.poll and self._running and self._poller is not None and not self._poller.is_alive():
            raise TurntableError(f"{self.name}: the position poll stopped; open it again")

    def _poll(self) -> None:
        raise_thread_priority(why="positioner poll")
        last_answer, polls = time.monotonic(), 0
        while self._running and not self.lost:
            try:
                with self._io:
                    text, sent, received = self._query("CP?", NUMBER)
            except TurntableError as exc:
                if not self.lost and time.monotonic() - last_answer > self.lost_after_s:
                    self.lost = f"no position for {time.monotonic() - last_answer:.1f} s ({exc})"
                if self.lost:
                    self.log.error("positioner lost; polling stopped", port=self.url, why=self.lost)
                    return
                time.sleep(0.05)
                continue
            except Exception as exc:  # noqa: BLE001 - a dead poll is reported, never silent
                self.lost = f"position poll failed ({type(exc).__name__}: {exc})"
                self.log.error("positioner poll failed; polling stopped", port=self.url, why=self.lost)
                return
            last_answer = time.monotonic()
            polls += 1
            if polls % STATUS_EVERY == 0 and self._fault is None:
                try:
                    self._watch_faults()
                except Exception as exc:  # noqa: BLE001 - a dead watch is reported, never silent
                    self.lost = f"fault watch failed ({type(exc).__name__}: {exc})"
                    self.log.error("positioner fault watch failed; polling stopped", port=self.url, why=self.lost)
                    return
            sample = self._sample(float(text), sent, received)
            if sample is None:
                self.imprecise_samples += 1
            else:
                self._publish(sample)

    def _sample(self, angle: float, sent: int, received: int) -> PositionSample | None:
        """The reading at the midpoint of its round trip; None if the round trip was slow (the
        controller sampled it somewhere in a long interval: not a position to time anything by)."""
        t = (sent + received) // 2
        rtt = received - sent
        self._min_rtt = min(self._min_rtt, rtt)
        if rtt > 2 * self._min_rtt + 5_000_000:
            return None
        self._recent.append((t, angle))
        while self._recent and self._recent[0][0] < t - VELOCITY_WINDOW_NS:
            self._recent.popleft()
        velocity = None
        if len(self._recent) > 1 and self._recent[-1][0] - self._recent[0][0] > VELOCITY_WINDOW_NS // 2:
            (t0, a0), (t1, a1) = self._recent[0], self._recent[-1]
            velocity = (a1 - a0) / ((t1 - t0) / 1e9)
        return PositionSample(t, angle, velocity, received)

    # ------------------------------------------------------------------ interface
    velocity_noise_deg_s = READING_STEP_DEG / (VELOCITY_WINDOW_NS / 1e9)  # a reading's step over the window

    def _preset_for(self, speed: float) -> int:
        """The fastest preset (1-based, as S1 .. S8) not above the speed asked: never faster than asked or allowed."""
        allowed = [i for i, s in enumerate(self.speed_presets, 1) if s <= min(abs(speed), self.max_speed_deg_s) + 1e-9]
        if not allowed:
            raise TurntableError(f"{self.name}: no speed preset at or below {abs(speed):g} deg/s "
                                 f"(presets S1..S{len(self.speed_presets)}: {self.speed_presets} deg/s)")
        chosen = allowed[-1]
        if abs(self.speed_presets[chosen - 1] - abs(speed)) > 1e-9:
            self.log.warning("turntable speed preset differs from the speed asked", asked=abs(speed),
                             preset=f"S{chosen}", preset_deg_s=self.speed_presets[chosen - 1])
        return chosen

    def _motion(self, *commands: str) -> None:
        """Motion commands, sent only with no fault latched (checked under the line's lock: a fault
        found meanwhile is never overtaken by a move)."""
        self.check_link()
        if not self.poll and self._fault is None:
            self._device_fault()  # nothing watches it otherwise
        with self._io:
            if self._fault:
                raise TurntableFault(f"{self.name}: {self._fault}; nothing was sent. Clear it with reset_fault() "
                                     f"(--reset-fault)")
            for command in commands:
                self._write(command)

    def move_to(self, angle_deg: float, speed_deg_s: float | None = None) -> None:
        angle = self.check_angle(angle_deg)
        speed = self.check_speed(self.max_speed_deg_s if speed_deg_s is None else speed_deg_s)
        self._motion(f"S{self._preset_for(speed)}", f"SK {angle:.1f}")

    def run(self, velocity_deg_s: float) -> None:
        velocity = self.check_velocity(velocity_deg_s)
        angle = self.latest().angle_deg
        if (velocity > 0 and angle >= self.max_deg - 0.05) or (velocity < 0 and angle <= self.min_deg + 0.05):
            raise TurntableError(f"{self.name}: at the soft limit ({angle:.1f} deg); cannot turn "
                                 f"{'up' if velocity > 0 else 'down'}; nothing was sent")
        self._motion(f"S{self._preset_for(velocity)}", "CW" if velocity > 0 else "CC")

    def stop(self, confirm_s: float = 3.0) -> None:
        """ST, then DIR? until the controller reports it stands (it says so in the log)."""
        if self.port is None:
            return
        self.command("ST")
        self.log.info("turntable stop sent", port=self.url)
        deadline = time.monotonic() + confirm_s
        while self.query("DIR?") != "0":
            if time.monotonic() > deadline:
                self.log.critical("turntable did not stop", port=self.url)
                raise TurntableError(f"{self.name}: still moving {confirm_s:g} s after ST; stop it by hand")
            time.sleep(0.02)
        self.log.info("turntable stopped", port=self.url)

    quick_stop = stop  # the 2090 has one stop, ST: it does not distinguish a quick stop

    def set_position(self, angle_deg: float = 0.0) -> None:
        self.command(f"CP {float(angle_deg):.1f}")

    def fault(self) -> str | None:
        return self._fault

    def reset_fault(self) -> None:
        """Read ERR? (which clears the controller's errors: it takes motion commands again), logged;
        a TurntableFault if an error is set again at once (its cause is still there)."""
        was = self._fault
        with self._io:
            bits = self._int("ERR?")
        self.log.warning("turntable fault cleared by reset_fault", port=self.url, was=was, err_register=bits,
                         errors=_err_text(bits) if bits else "none")
        self._fault = self._device_fault()
        if self._fault:
            raise TurntableFault(f"{self.name}: the fault did not clear: {self._fault}")
        if was and not self._limits_set:
            self._set_limits()

    def _watch_faults(self) -> None:
        try:
            fault = self._device_fault()
        except TurntableError:
            return  # the position poll reports a dead link
        if fault:
            self.log.error("turntable fault", port=self.url, fault=fault)

    def _device_fault(self) -> str | None:
        """The controller's front-panel errors, found without reading (and clearing) ERR?. Latched
        as soon as DDE is seen (moves refused from then on); which bits, one enable bit at a time,
        the line free between two, so a stop is never held up by the search."""
        with self._io:
            if not self._int("*STB?") & STB_DDE:
                return None
        self._fault = "front-panel error (reading which)"
        bits = 0
        try:
            for bit in range(16):
                with self._io:
                    self._write(f"ERE {1 << bit}")
                    bits |= (1 << bit) if self._int("*STB?") & STB_DDE else 0
        finally:
            with self._io:
                self._write("ERE 65535")
        self._fault = f"front-panel error {_err_text(bits)} (ERR? 0x{bits:04X})"
        return self._fault

    def _int(self, query: str) -> int:
        return int(float(self._query(query, NUMBER)[0]))

    def _number(self, query: str) -> float:
        with self._io:
            return float(self._query(query, NUMBER)[0])

    def status(self) -> TurntableStatus:
        self.check_link()
        angle = self._number("CP?")
        moving = self.query("*OPC?") == "0"
        direction = self._number("DIR?")
        preset = int(self._number("S?"))
        speed = self.speed_presets[preset - 1] * direction if 1 <= preset <= len(self.speed_presets) else float("nan")
        return TurntableStatus(angle, speed, moving, self._fault, "fault" if self._fault else
                               "moving" if moving else "stopped")


def _err_text(bits: int) -> str:
    return ", ".join(f"{ERR_BITS.get(b, 'undefined')} (bit {b})" for b in range(16) if bits >> b & 1)

