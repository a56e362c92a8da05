"""The power meter driver (pyvisa, pyvisa-py) against the emulated chamber in its own process."""

import json
import subprocess
import sys

import numpy as np
import pytest

from emulator_process import emulator
from rishw.drivers.powermeter import PowerMeter, PowerMeterError
from rishw.drivers.ris import RisController
from rishw.emulators.backdoor import BackdoorClient
from rishw.model import Link, Surface


@pytest.fixture(scope="module")
def chamber():
    with emulator() as (endpoints, proc):
        with BackdoorClient(endpoints["backdoor"]) as backdoor:
            yield endpoints, backdoor


def test_identity_and_configuration(chamber):
    endpoints, backdoor = chamber
    with PowerMeter(endpoints["powermeter"]) as pm:
        assert pm.identity.startswith("Keysight Technologies,U2044XA")
        pm.configure(5.8e9, "FAST", aperture_s=1e-3, count=10)
        assert pm.period_s == pytest.approx(1e-3)
        assert backdoor.call("powermeter")["settings"]["freq_hz"] == pytest.approx(5.8e9)
        pm.configure(5.8e9, "NORM", averages=2)
        assert pm.period_s == pytest.approx(0.1)


def test_bad_commands_are_reported_with_their_command(chamber):
    endpoints, _ = chamber
    with PowerMeter(endpoints["powermeter"]) as pm:
        with pytest.raises(PowerMeterError, match=r"'SENS:FREQ 1\.000000E\+00': -222 Data out of range"):
            pm.configure(1.0)
        with pytest.raises(PowerMeterError, match=r"refused 'SENS:BOGUS 1': -113 Undefined header"):
            pm.send("SENS:BOGUS 1")
        assert pm.errors() == []


def test_reading_follows_the_world(chamber):
    endpoints, backdoor = chamber
    surface, link = Surface(), Link()
    with PowerMeter(endpoints["powermeter"]) as pm, RisController(endpoints["ris"]) as ris:
        pm.configure(5.8e9, "NORM", averages=4)
        for az in (0.0, 10.0, 25.0):
            table, _ = surface.synthesize(az)
            ris.write_table(table)
            predicted = float(surface.level_db(table, 0.0)) + link.offset_db(surface)  # the terminal is at 0 deg
            measured = np.mean([pm.read() for _ in range(3)])
            assert measured == pytest.approx(predicted, abs=0.1), f"table for {az} deg"


def true_instants(backdoor, acq, burst):
    """The middle of each reading's aperture, from the emulated meter's own trigger instants."""
    starts = np.array(backdoor.call("powermeter")["triggers"][-(len(acq.t_ns) // burst):], dtype=np.int64)
    return (starts[:, None] + ((np.arange(burst) + 0.5) * acq.period_s * 1e9)[None, :]).ravel()


def test_buffered_stream_with_measurement_timestamps(chamber, tmp_path):
    endpoints, backdoor = chamber
    surface = Surface()
    with PowerMeter(endpoints["powermeter"]) as pm, RisController(endpoints["ris"]) as ris:
        ris.write_table(surface.synthesize(20.0)[0])
        pm.configure(5.8e9, "FAST", aperture_s=0.5e-3)
        acq = pm.acquire(0.3, burst=100)
        assert len(acq.t_ns) >= 300 and np.all(np.diff(acq.t_ns) > 0)
        within = np.diff(acq.t_ns)[:99]
        np.testing.assert_allclose(within, 0.5e6, rtol=1e-9), "readings one aperture apart"
        assert acq.timestamp_uncertainty_s < 0.01
        error_ms = np.abs(acq.t_ns - true_instants(backdoor, acq, 100)) / 1e6
        assert error_ms.max() <= acq.timestamp_uncertainty_s * 1e3, "every timestamp within the uncertainty stated"
        # switch the table during an acquisition, from another process (as the step process will):
        # the step in the readings is where the latch was
        before = backdoor.call("latches")["count"]
        table_file = tmp_path / "broadside.json"
        table_file.write_text(json.dumps({"table": surface.broadside_table.tolist()}))
        ris.close()
        writer = subprocess.Popen([sys.executable, "-m", "rishw", "ris", "--port", endpoints["ris"], "write",
                                   "--table", str(table_file)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        acq = pm.acquire(3.0, burst=50)
        assert writer.wait(timeout=30) == 0
        assert acq.timestamp_uncertainty_s < 0.01
        error_ms = np.abs(acq.t_ns - true_instants(backdoor, acq, 50)) / 1e6
        assert error_ms.max() <= acq.timestamp_uncertainty_s * 1e3, "every timestamp within the uncertainty stated"
        latch_ns = backdoor.call("latches", since=before)["latches"][-1]["host_ns"]
        assert acq.t_ns[0] < latch_ns < acq.t_ns[-1], "the write fell inside the acquisition"
        jump = int(np.argmax(np.abs(acq.dbm - acq.dbm[0]) > 3.0))  # the first reading the switch disturbs
        # its aperture holds the latch, or the one before it did and the latch was too late in it
        # to move that reading's mean by 3 dB
        off_ms = (acq.t_ns[jump] - latch_ns) / 1e6
        slack_ms = acq.timestamp_uncertainty_s * 1e3 + 1.5 * acq.period_s * 1e3
        assert -slack_ms <= off_ms <= slack_ms, f"the level changed {off_ms:.2f} ms from the latch, by the timestamps"


def test_timeout_and_disconnect_recover(chamber):
    endpoints, backdoor = chamber
    with PowerMeter(endpoints["powermeter"], timeout_ms=300) as pm:
        pm.configure(5.8e9, "FAST", trigger="BUS", count=5)
        pm.write("INIT")
        with pytest.raises(PowerMeterError, match="FETC.*VI_ERROR_TMO.*trigger source"):
            pm._values("FETC?")  # nobody sends *TRG
        assert pm.query("*IDN?").startswith("Keysight"), "usable after the timeout"
        backdoor.call("powermeter_disconnect")
        with pytest.raises(PowerMeterError):
            pm.query("*IDN?")
        pm.reconnect()
        assert pm.query("*OPC?") == "1", "the timed-out measurement was aborted"


def test_closing_one_meter_leaves_another_open(chamber):
    """pyvisa shares one ResourceManager per process: a driver that closed it on its way out
    closed every other session too (a measured run's meter, while a second driver came and went)."""
    endpoints, _ = chamber
    with PowerMeter(endpoints["powermeter"]) as kept:
        with pytest.raises(PowerMeterError, match="no answer"):  # closed on its way out
            PowerMeter("TCPIP::127.0.0.1::9::SOCKET", timeout_ms=300).open()
        assert kept.query("*IDN?") == kept.identity


def test_no_instrument_is_a_clear_error():
    with pytest.raises(PowerMeterError, match="no answer to \\*IDN\\?.*resource string"):
        PowerMeter("TCPIP::127.0.0.1::9::SOCKET", timeout_ms=300).open()
