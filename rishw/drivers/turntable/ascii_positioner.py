"""A positioner controller with the ETS-Lindgren 2090 ASCII command set, on RS-232 (or a pyserial URL).

CR-terminated commands, LF-terminated replies, 9600 8N1 by default. The position is polled as
fast as the controller answers (`CP?`), each reading stamped with the midpoint of its query's
round trip: the controller sampled it somewhere in between.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import serial

from rishw.drivers.turntable.base import PositionSample, Turntable, TurntableError, TurntableStatus

SPEED_PRESETS_DEG_S = (0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 15.0, 20.0)  # S0 .. S7, per the controller's set-up
# readings come in 0.1 deg steps: velocity is taken over this window, not between two readings
VELOCITY_WINDOW_NS = 250_000_000


class AsciiPositioner(Turntable):
    def __init__(self, url: str, baudrate: int = 9600, timeout_s: float = 0.5, poll: bool = True,
                 speed_presets=SPEED_PRESETS_DEG_S, **limits) -> None:
        super().__init__(**limits)
        self.url, self.baudrate, self.timeout_s, self.poll = url, baudrate, timeout_s, poll
        self.speed_presets = tuple(speed_presets)
        self.name = f"positioner at {url}"
        self.port: serial.SerialBase | None = None
        self._io = threading.Lock()
        self._running = False
        self._poller: threading.Thread | None = None
        self._recent: deque = deque()  # (t_ns, angle) over the velocity window
        self._min_rtt = 10**12

    def open(self) -> None:
        try:
            self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise TurntableError(f"{self.name}: cannot open the port ({exc}); check the cable and the adapter") from None
        self.port.reset_input_buffer()
        self.identity = self.query("*IDN?")
        self.command("N2")  # one decimal
        # our soft limits become the controller's, so CW, CC and SK stop at them too
        self.command(f"LL {self.min_deg:.1f}")
        self.command(f"UL {self.max_deg:.1f}")
        limits = (self._number("LL?"), self._number("UL?"))
        if limits != (round(self.min_deg, 1), round(self.max_deg, 1)):
            raise TurntableError(f"{self.name}: the controller keeps limits {limits}, not {self.min_deg:g} .. "
                                 f"{self.max_deg:g}; narrow min_deg/max_deg to what it can reach")
        if self.poll:
            self._running = True
            self._poller = threading.Thread(target=self._poll, name="positioner-poll", daemon=True)
            self._poller.start()
        self.log.info("positioner connected", port=self.url, identity=self.identity)

    def close(self) -> None:
        self._running = False
        if self._poller is not None:
            self._poller.join(timeout=2)
        if self.port is not None:
            self.port.close()
            self.port = None

    # ------------------------------------------------------------------ line protocol
    def command(self, text: str) -> None:
        with self._io:
            self._write(text)

    def query(self, text: str) -> str:
        with self._io:
            return self._query(text)[0]

    def _write(self, text: str) -> None:
        try:
            self.port.write(text.encode("ascii") + b"\r")
        except (serial.SerialException, OSError) as exc:
            raise TurntableError(f"{self.name}: write of {text!r} failed ({exc}); check the cable") from None

    def _query(self, text: str) -> tuple[str, int, int]:
        self.port.reset_input_buffer()
        sent = time.monotonic_ns()
        self._write(text)
        try:
            line = self.port.read_until(b"\n")
        except (serial.SerialException, OSError) as exc:
            raise TurntableError(f"{self.name}: read failed ({exc}); check the cable") from None
        received = time.monotonic_ns()
        if not line.endswith(b"\n"):
            raise TurntableError(f"{self.name}: no answer to {text!r} within {self.timeout_s:g} s; "
                                 f"check power, the cable and the baud rate ({self.baudrate})")
        return line.decode("ascii", "replace").strip(), sent, received

    def _poll(self) -> None:
        while self._running:
            try:
                with self._io:
                    text, sent, received = self._query("CP?")
                angle = float(text)
            except (TurntableError, ValueError) as exc:
                self.log.warning("positioner poll failed", error=str(exc))
                time.sleep(0.05)
                continue
            t = (sent + received) // 2
            rtt = received - sent
            self._min_rtt = min(self._min_rtt, rtt)
            if rtt <= 2 * self._min_rtt + 5_000_000:  # a slow round trip says little about when: not for velocity
                self._recent.append((t, angle))
            while self._recent and self._recent[0][0] < t - VELOCITY_WINDOW_NS:
                self._recent.popleft()
            velocity = None
            if len(self._recent) > 1 and self._recent[-1][0] - self._recent[0][0] > VELOCITY_WINDOW_NS // 2:
                (t0, a0), (t1, a1) = self._recent[0], self._recent[-1]
                velocity = (a1 - a0) / ((t1 - t0) / 1e9)
            self._publish(PositionSample(t, angle, velocity, received))

    # ------------------------------------------------------------------ interface
    def _preset_for(self, speed: float) -> int:
        """The fastest preset not above the speed asked (never faster than asked or allowed)."""
        allowed = [i for i, s in enumerate(self.speed_presets) if s <= min(abs(speed), self.max_speed_deg_s) + 1e-9]
        if not allowed:
            raise TurntableError(f"{self.name}: no speed preset at or below {abs(speed):g} deg/s "
                                 f"(presets {self.speed_presets})")
        chosen = allowed[-1]
        if abs(self.speed_presets[chosen] - abs(speed)) > 1e-9:
            self.log.warning("turntable speed preset differs from the speed asked", asked=abs(speed),
                             preset=self.speed_presets[chosen])
        return chosen

    def move_to(self, angle_deg: float, speed_deg_s: float | None = None) -> None:
        angle = self.check_angle(angle_deg)
        speed = self.check_speed(speed_deg_s if speed_deg_s is not None else self.max_speed_deg_s)
        self.command(f"S{self._preset_for(speed)}")
        self.command(f"SK {angle:.1f}")

    def run(self, velocity_deg_s: float) -> None:
        self.check_speed(velocity_deg_s)
        if velocity_deg_s == 0:
            return self.stop()
        self.command(f"S{self._preset_for(velocity_deg_s)}")
        self.command("CW" if velocity_deg_s > 0 else "CC")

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

    quick_stop = stop  # the controller has one stop

    def set_position(self, angle_deg: float = 0.0) -> None:
        self.command(f"CP {float(angle_deg):.1f}")

    def fault(self) -> str | None:
        return None  # the 2090 reports no drive faults over its command set

    def _number(self, query: str) -> float:
        text = self.query(query)
        try:
            return float(text)
        except ValueError:
            raise TurntableError(f"{self.name}: answer {text!r} to {query} is not a number; "
                                 f"check the baud rate and the controller's numeric mode") from None

    def status(self) -> TurntableStatus:
        angle = self._number("CP?")
        moving = self.query("*OPC?") == "0"
        direction = self._number("DIR?")
        preset = int(self._number("S?"))
        speed = self.speed_presets[preset] * direction if 0 <= preset < len(self.speed_presets) else float("nan")
        return TurntableStatus(angle, speed, moving, None, "moving" if moving else "stopped")
