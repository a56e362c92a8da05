"""The receiver power meter over VISA (pyvisa, pure-Python pyvisa-py backend by default).

Any VISA resource (TCPIP, USB, GPIB, ASRL) with the terminations set explicitly. An SCPI subset
of the Keysight U2000 / X-series and N1912A. Every configuration command is followed by a drain
of SYST:ERR?, so an error is reported with the command that caused it. The streaming acquisition
keeps the meter busy with buffered measurements (`FETC?;:INIT` re-arms as it fetches) and gives
each reading the instant it was measured: its burst's start plus its index times the measurement
period. The start is bracketed from both sides (`burst_times`): a burst cannot start before the
message that armed it was sent, nor before the burst ahead of it has ended; and it has started by
the time the answer to the previous burst arrives (that answer leaves as this burst starts), and
has ended by the time its own answer arrives. Each bound carries along the chain of bursts; the
timestamp is the middle of the bracket and its half-width the uncertainty reported. No one-way
delay is assumed: a meter's arming and answering latencies only widen the bracket.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyvisa
import structlog

from rishw.errors import RishwError

log = structlog.get_logger("rishw.drivers.powermeter")

BASE_PERIOD_S = {"NORM": 0.05, "DOUB": 0.025}  # the instruments' documented reading rates: 20/s, 40/s


class PowerMeterError(RishwError):
    pass


@dataclass
class Acquisition:
    t_ns: np.ndarray  # CLOCK_MONOTONIC instant of the middle of each reading's aperture
    dbm: np.ndarray
    period_s: float
    rate_per_s: float  # sustained, over the whole acquisition
    timestamp_uncertainty_s: float  # the widest half-bracket of any burst's timing (`burst_times`)
    lost: int = 0  # readings a burst should have held and did not


class PowerMeter:
    def __init__(self, resource: str, backend: str = "@py", timeout_ms: int = 2000) -> None:
        if not isinstance(resource, str) or not resource:
            raise PowerMeterError(f"power meter resource {resource!r}: give a VISA resource string (in quotes), "
                                  f"e.g. TCPIP::192.168.1.20::INSTR")
        if not isinstance(backend, str):
            raise PowerMeterError(f"power meter backend {backend!r}: give a pyvisa backend string, e.g. \"@py\"")
        if isinstance(timeout_ms, bool) or not isinstance(timeout_ms, int) or not 1 <= timeout_ms <= 3_600_000:
            raise PowerMeterError(f"power meter timeout_ms {timeout_ms!r}: give a whole number of ms from 1 to "
                                  f"3600000")
        self.resource = resource
        self.backend = backend
        self.timeout_ms = timeout_ms
        self.inst = None
        self.rm = None
        self.identity = ""
        self.rate = "NORM"
        self.aver_count = 4
        self.aver_state = True
        self.aperture_s = 0.5e-3
        self.count: int | None = None  # TRIG:COUN as configured
        self.fmt = "ASC"

    # ------------------------------------------------------------------ connection
    def __enter__(self) -> "PowerMeter":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        try:
            pyvisa.rname.parse_resource_name(self.resource)
        except (ValueError, TypeError):
            raise PowerMeterError(f"power meter resource {self.resource!r} is not a VISA resource name; give e.g. "
                                  f"TCPIP::HOST::5025::SOCKET or USB0::0x2A8D::...::INSTR") from None
        failed, hint = f"cannot load the VISA backend {self.backend!r}", "install it, or give the backend \"@py\""
        try:
            self.rm = pyvisa.ResourceManager(self.backend)
            failed, hint = "cannot open it", "check that it is on, the resource string and the network or cable"
            self.inst = self.rm.open_resource(self.resource, read_termination="\n", write_termination="\n",
                                              timeout=self.timeout_ms)
            failed = "no answer to *IDN?"
            self.identity = self.inst.query("*IDN?").strip()
        except Exception as exc:  # noqa: BLE001 - pyvisa-py raises a bare Exception for a host it cannot reach
            self.close()
            reason = " ".join(str(exc).split())  # one line: pyvisa-py's messages span several
            raise PowerMeterError(f"power meter at {self.resource}: {failed} ({reason}); {hint}") from None
        try:
            self.errors()  # start from an empty queue
        except BaseException:
            self.close()
            raise
        log.info("power meter connected", resource=self.resource, identity=self.identity)

    def close(self) -> None:
        """Closes this meter's session only: pyvisa shares one ResourceManager per VISA library in
        a process, and closing it closes every session opened through it (another meter's, the
        measured run's while a second driver came and went)."""
        if self.inst is not None:
            try:
                self.inst.close()
            except Exception:  # closing a dead session must not hide why it died
                pass
        self.inst = self.rm = None

    def reconnect(self) -> None:
        log.warning("power meter reconnecting", resource=self.resource)
        self.close()
        self.open()

    # ------------------------------------------------------------------ SCPI
    def _io(self, fn, what: str):
        if self.inst is None:
            raise PowerMeterError(f"power meter at {self.resource}: not connected")
        try:
            return fn()
        except pyvisa.errors.VisaIOError as exc:
            self._drain()
            raise PowerMeterError(f"power meter at {self.resource}: {what} failed ({exc.abbreviation}); "
                                  f"check the trigger source and the timeout ({self.timeout_ms} ms)") from None
        except OSError as exc:  # pyvisa-py reports a dropped connection as a raw OSError
            raise PowerMeterError(f"power meter at {self.resource}: connection lost during {what} ({exc}); "
                                  f"reconnect() or check the network") from None

    def _drain(self) -> None:
        """After a timeout: end a query still waiting in the meter (a new message interrupts it,
        ABOR ends the measurement, *CLS empties the queue) and read
        away any late answer, so it cannot become the answer to the next query. (pyvisa-py's
        clear() loops forever on a socket the peer has closed, so it is not used.)"""
        old = self.inst.timeout
        try:
            self.inst.write("ABOR;*CLS")
            self.inst.timeout = 50
            for _ in range(100):
                self.inst.read_raw()
        except (pyvisa.errors.VisaIOError, OSError):
            pass
        finally:
            try:
                self.inst.timeout = old
            except Exception:
                pass

    def write(self, command: str) -> None:
        self._io(lambda: self.inst.write(command), command)

    def query(self, command: str) -> str:
        return self._io(lambda: self.inst.query(command), command).strip()

    def errors(self) -> list[tuple[int, str]]:
        """Drain the error queue."""
        out = []
        for _ in range(64):
            code, _, text = self.query("SYST:ERR?").partition(",")
            if int(code) == 0:
                return out
            out.append((int(code), text.strip().strip('"')))
        return out

    def send(self, command: str) -> None:
        """Write a command and check the error queue for it."""
        self.write(command)
        errors = self.errors()
        if errors:
            raise PowerMeterError(f"power meter at {self.resource} refused {command!r}: "
                                  + "; ".join(f"{c} {t}" for c, t in errors))

    # ------------------------------------------------------------------ configuration
    def configure(self, freq_hz: float = 5.8e9, rate: str = "FAST", averages: int | None = None,
                  aperture_s: float | None = None, trigger: str = "IMM", count: int = 1, fmt: str = "ASC") -> None:
        """Preset, then each setting in turn, each checked; every refusal is reported with its command."""
        commands = ["SYST:PRES", "*CLS", f"SENS:FREQ {freq_hz:.6E}", f"SENS:MRAT {rate}"]
        if averages is not None:
            commands += [f"SENS:AVER:COUN {averages}", "SENS:AVER:STAT ON"]
        if aperture_s is not None:
            commands.append(f"SWE:APER {aperture_s:.6E}")
        commands += [f"TRIG:SOUR {trigger}", f"TRIG:COUN {count}", "INIT:CONT OFF", f"FORM {fmt}"]
        problems = []
        for command in commands:
            self.write(command)
            problems += [f"{command!r}: {c} {t}" for c, t in self.errors()]
        if problems:
            raise PowerMeterError(f"power meter at {self.resource}: configuration refused: " + "; ".join(problems))
        self.rate = self.query("SENS:MRAT?").upper()[:4]
        self.aver_count = int(float(self.query("SENS:AVER:COUN?")))
        self.aver_state = self.query("SENS:AVER:STAT?") in ("1", "ON")
        self.aperture_s = float(self.query("SWE:APER?"))
        self.count = int(float(self.query("TRIG:COUN?")))
        self.fmt = fmt

    @property
    def period_s(self) -> float:
        """Time per reading, from the instrument's timing (NORM 20/s, DOUB 40/s, FAST one aperture)."""
        if self.rate == "FAST":
            return self.aperture_s
        return BASE_PERIOD_S[self.rate] * (self.aver_count if self.aver_state else 1)

    # ------------------------------------------------------------------ readings
    def _values(self, command: str) -> np.ndarray:
        if self.fmt == "REAL":
            return np.array(self._io(lambda: self.inst.query_binary_values(command, datatype="d", is_big_endian=True),
                                     command))
        return np.array(self._io(lambda: self.inst.query_ascii_values(command), command))

    def read(self) -> float:
        """One reading (an immediate trigger), in dBm."""
        return float(self._values("READ?")[0])

    def acquire(self, duration_s: float, burst: int = 200, on_burst=None, stop=None) -> Acquisition:
        """Buffered readings for duration_s (or until the threading.Event `stop` is set), the meter
        never idle between bursts; on_burst(dbm values, armed_ns, answered_ns, period_s) after each
        burst, for a live display and for a run file that keeps every burst as it comes
        (`burst_times` dates them)."""
        self.configure_burst(burst)
        period = self.period_s
        armed, answered, values = [], [], []
        armed.append(time.monotonic_ns())
        self.write("INIT")
        end = time.monotonic_ns() + int(duration_s * 1e9)
        while True:
            last = time.monotonic_ns() + burst * period * 1e9 >= end or (stop is not None and stop.is_set())
            sent = time.monotonic_ns()  # the next burst is armed by this message: it starts no earlier
            values.append(self._values("FETC?" if last else "FETC?;:INIT"))
            answered.append(time.monotonic_ns())
            if on_burst is not None:
                on_burst(values[-1], armed[-1], answered[-1], period)
            if last:
                break
            armed.append(sent)
        t, uncertainty_s = burst_times(armed, answered, [len(v) for v in values], period, burst)
        rate = len(t) / ((t[-1] - t[0]) / 1e9 + period)
        lost = sum(max(0, burst - len(v)) for v in values)
        return Acquisition(t, np.concatenate(values), period, rate, uncertainty_s, lost)

    def configure_burst(self, burst: int) -> None:
        if self.count != burst:
            self.send(f"TRIG:COUN {burst}")
            self.count = burst


def burst_times(armed: list[int | None], answered: list[int], counts: list[int], period_s: float,
                burst: int) -> tuple[np.ndarray, float]:
    """The instant of each reading (the middle of its aperture) and the uncertainty of them all.

    Burst k starts no earlier than armed[k] (when the message that armed it was sent) nor than
    burst k-1's end, and no later than answered[k-1] (the answer to burst k-1 leaves as burst k
    starts: the INIT after FETC? runs once the FETC? has its readings) nor than answered[k] less
    its span. The earliest starts carry forward and the latest back, a span a burst, so the
    tightest bound anywhere in a run of contiguous bursts dates all of them; each start is the
    middle of its bracket. `armed` None (a run file from before it was kept): the latest starts
    alone, as then."""
    span_ns = burst * period_s * 1e9
    n = len(answered)
    late = [answered[k] - span_ns for k in range(n)]
    for k in range(1, n):
        late[k] = min(late[k], answered[k - 1])
    for k in range(n - 2, -1, -1):
        late[k] = min(late[k], late[k + 1] - span_ns)
    if any(a is None for a in armed):
        early = list(late)
    else:
        early = [float(a) for a in armed]
        for k in range(1, n):
            early[k] = max(early[k], early[k - 1] + span_ns)
    starts = [(e + l) / 2 for e, l in zip(early, late)]
    uncertainty_s = max((max(0.0, l - e) / 2 for e, l in zip(early, late)), default=0.0) / 1e9
    times = [s + (np.arange(c) + 0.5) * period_s * 1e9 for s, c in zip(starts, counts)]
    return (np.concatenate(times).astype(np.int64) if times else np.zeros(0, dtype=np.int64)), uncertainty_s
