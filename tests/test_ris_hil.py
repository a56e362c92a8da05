"""The RIS driver against the emulated chamber in its own process, over a pty and TCP.

Every fault is survived: the driver recovers or raises a clear error, and the surface never
ends in a state the host did not command without the host knowing.
"""

import os
import time

import numpy as np
import pytest

import firmware_protocol as fp
from emulator_process import emulator
from rishw import plans
from rishw.drivers.clock_keeper import ClockKeeper
from rishw.drivers.ris import RisConnectionError, RisController, RisNakError, RisStateError
from rishw.emulators.backdoor import BackdoorClient
from rishw.model import Surface

RNG = np.random.default_rng(42)
TABLES = [RNG.integers(0, 2, (16, 16)).astype(np.uint8) for _ in range(4)]


@pytest.fixture
def chamber():
    with emulator() as (endpoints, proc):
        with BackdoorClient(endpoints["backdoor"]) as backdoor:
            yield endpoints, backdoor


def true_table(backdoor) -> np.ndarray:
    return np.array(backdoor.call("state")["true_table"], dtype=np.uint8)


def host_knows_the_truth(ris, backdoor) -> None:
    np.testing.assert_array_equal(ris.table, true_table(backdoor))


@pytest.mark.parametrize("transport", ["ris", "ris_tcp"])
def test_write_all_rows_and_read_back(chamber, transport):
    endpoints, backdoor = chamber
    with RisController(endpoints[transport], expect_shape=(16, 16), expect_bits=1) as ris:
        for m in range(16):
            ris.write_row(m, TABLES[0][m])
        assert not true_table(backdoor).any(), "staged only"
        assert ris.status().dirty_rows() == list(range(16))
        np.testing.assert_array_equal(np.stack([ris.read_row(m, staged=True) for m in range(16)]), TABLES[0])
        ris.latch()
        np.testing.assert_array_equal(ris.read_table(), TABLES[0])
        np.testing.assert_array_equal(true_table(backdoor), TABLES[0])
        ris.write_table(TABLES[1])
        host_knows_the_truth(ris, backdoor)
        latches = backdoor.call("latches")["latches"]
        assert len(latches) == 2, "one latch per table: all rows at one instant"


def test_corrupted_bytes_are_retried(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        backdoor.call("corrupt", n=6)
        ris.write_table(TABLES[1])
        host_knows_the_truth(ris, backdoor)
        counters = backdoor.call("state")["counters"]
        assert counters["crc_errors"] + counters["framing_errors"] >= 1


def test_lost_acks_never_apply_twice(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        before = backdoor.call("latches")["count"]
        backdoor.call("drop_acks", n=2)
        ris.write_table(TABLES[1])
        host_knows_the_truth(ris, backdoor)
        assert backdoor.call("latches")["count"] == before + 1, "the retransmitted write latched once"
        assert backdoor.call("state")["counters"]["retransmits"] == 2


def test_late_answers_are_matched_by_seq(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"], timeout_s=0.05) as ris:
        backdoor.call("delay", seconds=0.08, count=1)
        ris.write_table(TABLES[2])
        assert ris.time_us() > 0 and ris.table_crc() == ris.crc_of(TABLES[2])
        host_knows_the_truth(ris, backdoor)


@pytest.mark.parametrize("transport", ["ris", "ris_tcp"])
def test_unplug_and_replug(chamber, transport):
    endpoints, backdoor = chamber
    with RisController(endpoints[transport], reconnect_s=5.0) as ris:
        ris.write_table(TABLES[0])
        backdoor.call("unplug", for_s=0.3)
        ris.write_table(TABLES[1])
        host_knows_the_truth(ris, backdoor)


def test_port_that_stays_away_is_a_clear_error(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"], reconnect_s=0.3) as ris:
        ris.write_table(TABLES[0])
        backdoor.call("unplug")
        with pytest.raises(RisConnectionError, match=f"{endpoints['ris']}.*vanished.*check"):
            ris.write_table(TABLES[1])
        backdoor.call("plug")
        ris.open()
        assert ris.table_crc() == ris.crc_of(TABLES[0]), "the failed write left the old table, and the host knows it"


def test_a_port_lost_while_failing_fast_is_an_error_at_once_for_every_caller(chamber):
    """A run fails fast: the clock keeper's TIME exchanges (its thread, under the port lock) and
    the run's requests and polls each raise at once, where the keeper reopened the port for
    reconnect_s holding the lock the run waited for; afterwards the port is reopened again."""
    endpoints, backdoor = chamber
    # retries: a busy emulator may be slow to answer on the new connection after the plug
    with RisController(endpoints["ris_tcp"], reconnect_s=5.0, retries=10) as ris, ClockKeeper(ris) as keeper:
        keeper.wait_ready(0.2, 10.0)
        with keeper.port_lock:  # the keeper's thread uses the port too: one user at a time
            ris.write_table(TABLES[0])
        with ris.failing_fast():
            unplugged = time.monotonic()
            backdoor.call("unplug")
            # it tries at 20 Hz (a TIME in flight as the link went may first time out); reconnect_s is 5
            while "lost" not in (keeper.error or "") and time.monotonic() - unplugged < 3.0:
                time.sleep(0.01)
            assert "lost" in (keeper.error or ""), keeper.error
            for call in (lambda: ris.write_table(TABLES[1]), lambda: ris.poll_events(0.1)):
                started = time.monotonic()
                with pytest.raises(RisConnectionError, match=f"{endpoints['ris_tcp']}.*lost.*check"):
                    with keeper.port_lock:
                        call()
                assert time.monotonic() - started < 1.0
        backdoor.call("plug")
        with keeper.port_lock:
            ris.write_table(TABLES[1])  # reopened within reconnect_s, as outside a run
        host_knows_the_truth(ris, backdoor)


def test_brown_out_is_detected_and_repaired(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        backdoor.call("reset")
        assert ris.table_crc() != ris.crc_of(ris.table), "the host can see the surface lost its table"
        ris.write_table(TABLES[1])  # only changed rows are sent; verification catches the rest
        host_knows_the_truth(ris, backdoor)
        assert ris.status().reset_cause == 2


def test_refusals_are_clear(chamber):
    endpoints, _ = chamber
    with RisController(endpoints["ris"]) as ris:
        with pytest.raises(RisNakError, match="row index beyond the surface"):
            ris.write_row(16, TABLES[0][0])
        with pytest.raises(RisNakError, match="already passed"):
            ris.write_row(0, TABLES[0][0])
            ris.latch_at(1)
    with pytest.raises(RisConnectionError, match="drives 16 x 16.*says 8 x 8"):
        RisController(endpoints["ris"], expect_shape=(8, 8)).open()


def test_state_error_when_the_surface_will_not_take_the_table(chamber, monkeypatch):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        monkeypatch.setattr(ris, "_stage_and_latch", lambda table: ris.time_us())  # a write that never lands
        with pytest.raises(RisStateError, match="does not hold the table") as err:
            ris.write_table(TABLES[1])
        np.testing.assert_array_equal(err.value.actual, TABLES[0])
        host_knows_the_truth(ris, backdoor)


def test_scheduled_plan_runs_on_the_device_clock(chamber):
    endpoints, backdoor = chamber
    surface = Surface()
    plan = plans.build("row-by-row", surface, plans.Move(0, 10, 0.4))
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(plan.start_table)
        fit = ris.sync_clock(8)
        t0 = ris.time_us() + 100_000
        for step in plan.steps:
            if not step.noop:
                rows = {int(m): step.table[m] for m in np.unique(step.flips[:, 0])}
                ris.schedule(t0 + int(step.t_s * 1e6), rows)
        expected = sum(not s.noop for s in plan.steps)
        events = []
        while len(events) < expected:
            got = ris.poll_events(2.0)
            assert got, "LATCHED events stopped coming"
            events += got
        assert [e.t_us >= t0 for e in events] == [True] * expected
        assert events[-1].crc == ris.crc_of(plan.final_table())
        np.testing.assert_array_equal(true_table(backdoor), plan.final_table())
        assert abs(fit.drift_ppm) < 2000


def test_prepared_frames_apply_the_plan(chamber):
    endpoints, backdoor = chamber
    plan = plans.build("flip-budget", Surface(), plans.Move(0, 10, 1))
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(plan.start_table)
        prepared = ris.prepare(plan)
        assert len(prepared.steps) == sum(not s.noop for s in plan.steps)
        for step in prepared.steps:
            ris.exchange(step.frame, step.seq, fp.Ack, "step")
            assert ris.table_crc() == step.crc
        np.testing.assert_array_equal(true_table(backdoor), plan.final_table())


def test_busy_device_is_retried_with_the_same_frame(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"], timeout_s=0.05) as ris:
        backdoor.call("busy", n=2)
        ris.write_table(TABLES[3])
        host_knows_the_truth(ris, backdoor)
        assert backdoor.call("state")["counters"]["naks"] == 2


def test_brown_out_between_staging_and_latch(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        ris.write_row(3, TABLES[1][3])  # staged only
        backdoor.call("reset")  # the staged row is lost with the brown-out
        ris.latch()  # acknowledged: nothing is staged any more
        assert ris.status().dirty_rows() == []
        assert ris.table_crc() != ris.crc_of(TABLES[0]), "the surface is all 0 now, and the host can tell"
        np.testing.assert_array_equal(ris.read_table(), np.zeros((16, 16)))
        host_knows_the_truth(ris, backdoor)


def test_cancel_schedule(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        t = ris.time_us() + 500_000
        ris.schedule(t, {0: TABLES[1][0]})
        ris.schedule(t + 1000, {1: TABLES[1][1]})
        assert ris.status().queue_len == 2
        assert ris.cancel_schedule().queue_free == ris.info.queue_depth
        assert ris.poll_events(0.7) == [], "nothing ran"
        host_knows_the_truth(ris, backdoor)


def test_a_window_of_schedules_latches_each_once_in_order_through_lost_frames_replies_and_busy(chamber):
    """SCHEDULEs sent back to back, their replies read after: a frame lost on the way goes again
    after the ones behind it, a lost ACK's frame is answered from the device's memory, a BUSY
    one is sent again; each latches once, at its instant, and the driver knows the surface."""
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        before, status = backdoor.call("latches")["count"], ris.status()
        t0 = ris.time_us() + 1_500_000
        bookings = [(t0 + 10_000 * m, {m: TABLES[1][m]}) for m in range(12)]
        replies = []
        for fault, window in (("corrupt", bookings[:4]), ("drop_replies", bookings[4:8]), ("busy", bookings[8:])):
            backdoor.call(fault, n=2 if fault == "busy" else 3)
            replies += ris.schedule_window(window)
        assert all(isinstance(r, fp.Ack) for r in replies) and len({r.seq for r in replies}) == 12
        deadline = time.monotonic() + 10
        while len(backdoor.call("latches", since=before)["latches"]) < 12 and time.monotonic() < deadline:
            time.sleep(0.05)
        ris.poll_events(0.1)
        latches = backdoor.call("latches", since=before)["latches"]
        assert [e["device_us"] for e in latches] == [t for t, _ in bookings], "each once, at its instant"
        assert [e["seq"] for e in latches] == [r.seq for r in replies]
        after = ris.status()
        assert after.crc_errors + after.framing_errors > status.crc_errors + status.framing_errors, "a frame lost"
        assert after.retransmits - status.retransmits == 3, "the lost ACKs' frames answered from memory"
        assert after.naks - status.naks == 2, "BUSY twice"
        host_knows_the_truth(ris, backdoor)
        np.testing.assert_array_equal(ris.table[:12], TABLES[1][:12])


def test_a_far_future_schedule_leaves_the_controller_answering(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        ris.schedule(2**63, {0: TABLES[1][0]})  # valid, and never due
        assert ris.status().queue_len == 1, "the controller still answers"
        ris.cancel_schedule()
        host_knows_the_truth(ris, backdoor)


def test_the_driver_follows_latched_reports(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        ris.schedule(ris.time_us() + 100_000, {3: TABLES[1][3]})
        assert len(ris.poll_events(2.0)) == 1
        np.testing.assert_array_equal(ris.table, true_table(backdoor)), "what the driver says the surface shows"
        ris.write_table(TABLES[0], verify=False)  # trusts ris.table: row 3 must be written back
        np.testing.assert_array_equal(true_table(backdoor), TABLES[0])


def test_the_driver_follows_a_timed_latch_whose_ack_was_lost(chamber):
    """The ACK lost, the latch due sooner than the retransmission: its LATCHED report comes
    before the ACK does, and is the driver's (it was dropped as unknown: `table` kept the old row)."""
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        t_us = ris.time_us() + 40_000  # the retransmission waits 66 ms (115200 baud)
        backdoor.call("drop_acks", n=1)
        ris.schedule(t_us, {3: TABLES[1][3]})
        ris.poll_events(0.2)
        np.testing.assert_array_equal(ris.table, true_table(backdoor))
        assert not true_table(backdoor)[3].tolist() == TABLES[0][3].tolist(), "it latched"


def test_a_write_trusting_the_table_also_writes_what_a_timed_latch_changed(chamber):
    """write_table(verify=False) after a timed latch whose LATCHED report nobody has read yet
    (it ran; the report waits in the port), and before one that has not run yet."""
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_table(TABLES[0])
        ris.schedule(ris.time_us() + 100_000, {3: TABLES[1][3]})
        time.sleep(0.5)  # it latched; its report is unread
        ris.write_table(TABLES[0], verify=False)
        np.testing.assert_array_equal(true_table(backdoor), TABLES[0])
        ris.schedule(ris.time_us() + 300_000, {5: TABLES[1][5]})
        written_us = ris.write_table(TABLES[2], verify=False)  # before it runs (on a host not too busy)
        [latched] = ris.poll_events(2.0)
        wanted = TABLES[2].copy()
        if latched.t_us > written_us:  # whichever latched last holds row 5
            wanted[5] = TABLES[1][5]
        np.testing.assert_array_equal(true_table(backdoor), wanted)
        host_knows_the_truth(ris, backdoor)


def test_a_far_future_latch_at_leaves_the_controller_answering(chamber):
    endpoints, backdoor = chamber
    with RisController(endpoints["ris"]) as ris:
        ris.write_row(0, TABLES[1][0])  # staged: a timed latch needs something to latch
        ris.latch_at(2**63)  # valid, and never due
        assert ris.status().latches == 0 and ris.time_us() > 0, "the controller still answers"


def test_clock_fit_tracks_the_device_and_starts_afresh_after_a_restart():
    with emulator("--drift-ppm", "50") as (endpoints, _), BackdoorClient(endpoints["backdoor"]) as backdoor, \
            RisController(endpoints["ris"]) as ris:
        def error_us(fit) -> float:
            truth = backdoor.call("clock")
            now = truth["host_ns"]
            return fit.device_us(now) - (truth["offset_us"] + (now - truth["epoch_ns"]) * (1 + truth["drift_ppm"] * 1e-6) / 1e3)

        fit = ris.sync_clock(32)
        assert fit.samples == 32
        assert -20 < error_us(fit) < 400, "never early (the bounds are true), late by the link's delay floor"
        backdoor.call("reset")  # a brown-out: the device clock counts from its offset again
        fit = ris.sync_clock(8)
        assert fit.samples == 8, "the history from before the restart is dropped"
        assert -20 < error_us(fit) < 400


def test_clock_sync_survives_a_link_faster_than_its_baud():
    """A USB-CDC device ignores the baud: the wire time the host assumes is too long."""
    with emulator("--baud", "1000000") as (endpoints, _), RisController(endpoints["ris"], 115200) as ris:
        assert ris.sync_clock(16).samples == 16, "no reading held back as impossible"


def test_the_clock_keeper_counts_only_the_history_a_fit_keeps(chamber):
    """A host-timed run holds the port for minutes, longer than the clock history's window:
    what came before is no history any more, so the next device-timed run waits for a new one
    (and the keeper's first exchange after it asks for the two replies a fit needs)."""
    from rishw.drivers.clock_keeper import ClockKeeper
    from rishw.drivers.clock_sync import ClockHistory

    endpoints, _ = chamber
    with RisController(endpoints["ris_tcp"]) as ris:
        ris.clock_history = ClockHistory(window_s=1.0)  # the session's is 60 s
        with ClockKeeper(ris) as keeper:
            keeper.wait_ready(0.5, 10)
            with keeper.port_lock:  # as the step process's run does
                time.sleep(1.5)
                assert keeper.history_s == 0.0
            keeper.wait_ready(0.3, 10)
            assert keeper.error is None and 0.3 <= keeper.history_s < 0.8


def test_the_clock_fit_wait_says_how_far_it_is_and_ends_in_time(chamber):
    """A device-timed run waits for the fit's history, saying how far it is (the progress line),
    and a wait that cannot end in time is one clear error, not an endless wait."""
    from rishw.drivers.clock_keeper import ClockKeeper
    from rishw.drivers.ris import RisError

    endpoints, _ = chamber
    with RisController(endpoints["ris_tcp"]) as ris, ClockKeeper(ris) as keeper:
        said, t0 = [], time.monotonic()
        with pytest.raises(RisError, match=r"clock fit has [0-9.]+ s of history after 2 s, 30 s needed .*RIS link"):
            keeper.wait_ready(30.0, 2.0, on_wait=said.append)
        assert time.monotonic() - t0 < 3.0, "bounded by its timeout"
        assert len(said) >= 2 and said == sorted(said), f"about once a second, growing: {said}"


def test_a_bridge_link_sends_each_frame_at_once(chamber):
    """Over socket:// the driver turns Nagle's algorithm off (the kernel says so): with it a
    host-timed frame waited for the ACK of the one before, milliseconds late."""
    import socket

    endpoints, _ = chamber
    with RisController(endpoints["ris_tcp"]) as ris:
        with socket.socket(fileno=os.dup(ris.port_fd())) as sock:
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
