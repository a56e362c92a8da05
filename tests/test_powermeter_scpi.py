"""The emulated power meter's SCPI parser and trigger system, without a network."""

import time

import pytest

from rishw.emulators.powermeter import PowerMeter
from rishw.emulators.world import World


@pytest.fixture
def meter():
    return PowerMeter(World(), seed=1)


def ask(meter, line):
    reply = meter.execute_line(line)
    return reply.decode().strip() if reply is not None else None


def errors(meter):
    out = []
    while (e := ask(meter, "SYST:ERR?")) != '+0,"No error"':
        out.append(int(e.split(",")[0]))
    return out


@pytest.mark.parametrize("line", ["SENS:FREQ 5.8E9", "sense:frequency 5.8e9", "FREQ 5.8GHZ", "SENS1:FREQ 5800 MHz",
                                  ":SENSe:FREQuency 5.8e9"])
def test_header_forms(meter, line):
    assert ask(meter, line) is None and errors(meter) == []
    assert ask(meter, "FREQ?") == "+5.800000E+09"


def test_compound_messages_continue_the_path(meter):
    assert ask(meter, "SENS:MRAT FAST;AVER:COUN 8;:TRIG:COUN 10;SOUR BUS") is None
    assert ask(meter, "MRAT?;:TRIG:COUN?;SOUR?;*OPC?") == "FAST;+10;BUS;1"
    assert ask(meter, "AVER:COUN?;COUN:AUTO?") == "+8;0", "setting a count turns auto averaging off"
    assert errors(meter) == []


@pytest.mark.parametrize("line, code", [("FREQ:BOGUS 3", -113), ("SENS:FREQ 1", -222), ("SENS:FREQ", -109),
                                        ("SENS:MRAT SLOW", -224), ("TRIG:COUN 0", -222), ("SENS:FREQ 5,6", -108),
                                        ("SENS2:FREQ 5e9", -113), ("SENS:FREQ 5 PARSECS", -131), ("READ?", -213),
                                        ("FETC?;", None), ("*XYZ", -113), ("SWE:APER 1", -222), ("!!", -101)])
def test_errors_land_in_the_queue(meter, line, code):
    ask(meter, line)
    assert errors(meter) == ([] if code is None else [code])


def test_error_text_names_the_command(meter):
    ask(meter, "SENS:AVER:COUN 5000")
    assert ask(meter, "SYST:ERR?") == '-222,"Data out of range;SENS:AVER:COUN 5000"'


def test_error_queue_overflows_into_minus_350(meter):
    for _ in range(40):
        ask(meter, "NOPE")
    codes = errors(meter)
    assert len(codes) == 30 and codes[-1] == -350


def test_buffered_measurement_and_timing(meter):
    ask(meter, "*RST;:INIT:CONT OFF;:SENS:MRAT FAST;:SWE:APER 1ms;:TRIG:COUN 20")
    assert ask(meter, "FETC?") is None and errors(meter) == [-230], "nothing measured yet"
    t0 = time.monotonic_ns()
    ask(meter, "INIT")
    values = ask(meter, "FETC?").split(",")
    elapsed = (time.monotonic_ns() - t0) / 1e9
    assert len(values) == 20 and elapsed >= 0.020, "20 apertures of 1 ms"
    ask(meter, "INIT")
    ask(meter, "INIT")
    assert errors(meter) == [-213], "INIT while measuring is ignored"
    ask(meter, "SENS:MRAT NORM;AVER:COUN 4;STAT ON")
    assert meter.period_s() == pytest.approx(0.2), "NORM is 20 readings/s, divided by the averaging"


def test_bus_trigger(meter):
    ask(meter, "*RST;:INIT:CONT OFF;:TRIG:SOUR BUS;COUN 2;:SENS:MRAT FAST")
    ask(meter, "INIT")
    assert not meter.complete()
    ask(meter, "*TRG")
    assert len(ask(meter, "FETC?").split(",")) == 2


def test_free_run_fetch_and_real_format(meter):
    assert float(ask(meter, "FETC?")) < -30
    ask(meter, "INIT:CONT OFF;:TRIG:COUN 3;:SENS:MRAT FAST;:FORM REAL")
    ask(meter, "INIT")
    reply = meter.execute_line("FETC?")
    assert reply.startswith(b"#224") and len(reply) == 4 + 24 + 1
