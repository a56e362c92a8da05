"""What the end of a command or a run stands on, without an instrument: a log line or a run
file that cannot be written, a signal while stopping, an emergency stop with no session
process, and settings that would have failed only when used."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import pytest
import structlog
import structlog.testing

from rishw import logs
from rishw.daemon.events import EventHub
from rishw.daemon.queue import Item, SessionQueue
from rishw.daemon.worker import Worker
from rishw.drivers.turntable.cia402 import Cia402Turntable
from rishw.errors import ConfigError
from rishw.interrupts import ESTOP, Interrupted, estop_asked, held, signals_raise, stopping
from rishw.session import SessionSpec
from rishw.session.finalize import Finalizer
from rishw.session.host_timing import step_cpus
from rishw.session.instruments import make_ris
from rishw.store import RunWriter


class _HungUp:
    """A terminal after its hang-up: every write fails with EIO."""

    def write(self, text):
        raise OSError(5, "Input/output error")

    def flush(self):
        raise OSError(5, "Input/output error")


def test_a_console_that_is_gone_or_a_full_disk_never_raises_from_a_log_line(monkeypatch, capsys):
    logs.configure()
    log = structlog.get_logger("test")
    written = []

    def full_disk(record):
        raise OSError(28, "No space left on device")

    logs.add_sink(full_disk)
    logs.add_sink(written.append)
    try:
        log.info("turntable stop sent")  # a sink that fails: said once, the others still fed
        log.info("turntable stopped")
        monkeypatch.setattr(sys, "stderr", _HungUp())
        log.error("turntable stop failed; quick stop sent")
    finally:
        logs.remove_sink(full_disk)
        logs.remove_sink(written.append)
    assert [r["event"] for r in written] == ["turntable stop sent", "turntable stopped",
                                             "turntable stop failed; quick stop sent"]
    monkeypatch.undo()
    assert capsys.readouterr().err.count("the run's event log could not be written (OSError") == 1


def test_a_signal_while_stopping_does_not_raise_and_an_emergency_stop_is_remembered():
    with signals_raise(signals=(signal.SIGINT, ESTOP)):
        assert not estop_asked()
        with stopping():
            os.kill(os.getpid(), ESTOP)
            os.kill(os.getpid(), signal.SIGINT)
        assert estop_asked()
        with pytest.raises(Interrupted):  # not stopping: the first signal raises, as before
            os.kill(os.getpid(), signal.SIGINT)  # the handler runs at the next bytecode, here
            pytest.fail("not raised")


def test_a_signal_during_a_held_read_raises_as_the_read_ends_and_only_in_the_main_thread():
    """What a port read has taken is kept before the signal raises (a Ctrl-C between a read and
    its decoding lost a switch's LATCHED report); while stopping it does not raise at all."""
    kept = []
    with signals_raise(signals=(signal.SIGINT,)):
        with pytest.raises(Interrupted):
            with held():
                with held():  # nested: raised as the outer one ends
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.01)  # the handler runs here, and does not raise
                kept.append("decoded")
        assert kept == ["decoded"]
    with signals_raise(signals=(signal.SIGINT,)):
        with pytest.raises(Interrupted) as raised:  # a read that fails as well: the signal still ends it
            with held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)
                raise OSError("port lost")
        assert isinstance(raised.value.failure, OSError), "said by the run once the turntable is stopped"
        with stopping(), held():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)  # said, not raised, also as the read ends
    other_thread_held, release = threading.Event(), threading.Event()

    def read_in_a_thread():
        with held():
            other_thread_held.set()
            release.wait(5)

    reader = threading.Thread(target=read_in_a_thread)
    try:
        with signals_raise(signals=(signal.SIGINT,)):
            reader.start()
            assert other_thread_held.wait(5)
            with pytest.raises(Interrupted):  # a thread's held read holds nothing of the main thread's
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1)
                pytest.fail("not raised")
    finally:
        release.set()
        reader.join(5)


def test_a_signal_as_the_instruments_close_does_not_turn_a_run_into_an_abort(monkeypatch, capsys):
    """After a run, its instruments close (the turntable stopped again, the emulator ended): a
    Ctrl-C then is said, not raised (it made a finished run exit 130 "run aborted"). An abort
    during the run learns whether the turntable stopped as they closed."""
    import types

    import rishw.session as session

    class Instruments:
        turntable = types.SimpleNamespace(how_it_stands="turntable stopped")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)  # the handler runs here, as the turntable's stop waits
            self.closed = True

    monkeypatch.setattr(session, "sections_of", lambda cfg: {})
    monkeypatch.setattr(session, "connect", lambda sections: Instruments())
    with signals_raise(signals=(signal.SIGINT,)):
        with session.chamber(None) as (inst, _, _):
            pass
        assert inst.closed
        assert "SIGINT: still closing the instruments" in capsys.readouterr().err
        with pytest.raises(Interrupted) as raised:
            with session.chamber(None) as (inst, _, _):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
    assert inst.closed and raised.value.stopped == "turntable stopped"


def test_an_emergency_stop_while_a_session_starts_has_no_process_to_signal(tmp_path):
    queue = SessionQueue()
    worker = Worker(queue, EventHub(), None, tmp_path / "chamber.toml", tmp_path, tmp_path)
    assert worker.estop()["session"] is None, "nothing queued or running"
    queue.running = Item("1", SessionSpec(name="t"))  # taken from the queue, its process not started
    answer = worker.estop()
    assert answer["session"] == "ending" and "gets the emergency stop as it starts" in answer["note"]
    assert worker._pending == ESTOP


@pytest.mark.parametrize("cpus", [[2.0], [[1]], ["0"], [True]])
def test_step_cpus_that_are_not_whole_cpu_numbers_are_refused(cpus):
    with pytest.raises(ConfigError, match=r"^\[ris\] step_cpus = .*: give a list of distinct CPUs"):
        step_cpus({"step_cpus": cpus})


@pytest.mark.parametrize("key, value", [("retries", 2.5), ("baud", 115200.0)])
def test_whole_number_ris_settings_are_refused_as_fractions(key, value):
    with pytest.raises(ConfigError, match=rf"^\[ris\] {key} = {value!r}: must be a whole number"):
        make_ris({"port": "socket://127.0.0.1:9", key: value})


def test_a_drive_whose_status_stream_stops_is_a_lost_link_though_positions_come():
    """The statusword and velocity (TPDO2) carry the drive's faults: positions alone are not a
    live drive."""
    tt = Cia402Turntable("unused")
    lost = []
    tt._link_lost = lost.append
    now = time.monotonic_ns()
    tt._sync_on, tt._stream_ns, tt._status_ns = True, now, now
    assert not tt._stream_stopped(now + 100_000_000)
    tt._stream_ns = now + 900_000_000  # positions keep coming, the status stopped at `now`
    assert tt._stream_stopped(now + 1_000_000_000)
    assert lost == ["no statusword and velocity (TPDO2) from the drive for 1000 ms"]


class _FullDisk:
    """A run file on a disk that is full for its first three flushes."""

    def __init__(self, fh) -> None:
        self.fh, self.flushes, self.closed = fh, 0, False

    def write(self, text):
        return self.fh.write(text)

    def flush(self):
        self.flushes += 1
        if self.flushes <= 3:
            raise OSError(28, "No space left on device")
        self.fh.flush()

    def close(self):
        self.closed = True
        self.fh.close()


def test_run_files_that_cannot_be_flushed_are_said_once_and_flushed_again(tmp_path):
    with structlog.testing.capture_logs() as logged:
        writer = RunWriter(tmp_path, "t")
        disk = writer._files["events"] = _FullDisk(writer._files["events"])
        writer.append("events", {"event": "kept"})
        deadline = time.monotonic() + 10
        while disk.flushes < 5:
            assert time.monotonic() < deadline and writer._flusher.is_alive(), "the flusher died"
            time.sleep(0.05)
        assert (writer.path / "events.jsonl").read_text() == '{"event": "kept"}\n'
        writer.close()
    said = [e for e in logged if e["event"].startswith("run files cannot be written")]
    assert len(said) == 1 and "No space left on device" in said[0]["error"]


def _await_ignored(pid: int, sig: int, timeout_s: float = 30.0) -> None:
    """Until the process ignores sig (its SigIgn mask in /proc)."""
    deadline = time.monotonic() + timeout_s
    while True:
        status = dict(line.split(":\t", 1) for line in open(f"/proc/{pid}/status").read().splitlines() if ":\t" in line)
        if int(status["SigIgn"], 16) >> (sig - 1) & 1:
            return
        assert time.monotonic() < deadline, "the finalize process never set its SIGTERM handler"
        time.sleep(0.01)


def test_the_finalize_process_started_ahead_says_what_failed_and_ends_when_not_needed(tmp_path):
    """Started with the run (its imports while the run prepares): it outlives the SIGTERM
    systemd's stop sends every process of the service; a run directory it cannot read is one
    line back, not an exception; one the run never needed is ended."""
    writer = RunWriter(tmp_path, "t")
    writer.append("events", {"event": "run started"})
    writer.close()
    finalizer = Finalizer()
    _await_ignored(finalizer.proc.pid, signal.SIGTERM)
    finalizer.proc.send_signal(signal.SIGTERM)
    assert finalizer.finish(writer.path, 0.0, "t") is None and (writer.path / "run.h5").exists()
    failed = Finalizer().finish(tmp_path / "no-such-run", 0.0, "t")
    assert failed and "Traceback" not in failed and "no-such-run" in failed
    unused = Finalizer()
    proc = unused.proc
    unused.close()
    assert proc.returncode is not None and unused.proc is None
