"""Turntables against the emulated chamber in its own process, over the real transports:
python-can's slcan interface (read in chunks, rishw.drivers.slcan; one test a stock canopen
master) on a pty (and TCP) to the emulated CiA 402 drive, and the
ASCII positioner on a pty."""

import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from emulator_process import emulator
from rishw import logs
from rishw.drivers.turntable import TurntableError, TurntableFault, TurntableLimitError
from rishw.drivers.turntable.ascii_positioner import AsciiPositioner
from rishw.drivers.turntable.base import STILL_CHECK_S
from rishw.drivers.turntable.cia402 import Cia402Turntable
from rishw.emulators.backdoor import BackdoorClient
from rishw.emulators.motion import MotionLimits


@pytest.fixture
def chamber():
    with emulator() as (endpoints, proc):
        with BackdoorClient(endpoints["backdoor"]) as backdoor:
            yield endpoints, backdoor


def can_turntable(endpoints, channel_key="channel_tcp", **kwargs):
    """By the adapter's socket endpoint: the emulator's pty is delivered by a kernel worker that a
    busy host delays by hundreds of ms (false heartbeat trips, docs/turntable.md); one test below
    reads the drive over the pty, as a USB adapter's serial port."""
    can = endpoints["turntable_can"]
    return Cia402Turntable(can[channel_key], bitrate=can["bitrate"], node_id=can["node_id"],
                           counts_per_deg=can["counts_per_deg"], **kwargs)


def trapezoid(t: float, distance: float, speed: float, accel: float) -> float:
    """Position along a trapezoidal profile at time t after its start (equal accel and decel)."""
    t_ramp = speed / accel
    if distance < speed * t_ramp:  # triangular
        t_ramp = (distance / accel) ** 0.5
        speed = accel * t_ramp
    t_total = distance / speed + t_ramp
    if t <= 0:
        return 0.0
    if t < t_ramp:
        return 0.5 * accel * t * t
    if t < t_total - t_ramp:
        return 0.5 * accel * t_ramp ** 2 + speed * (t - t_ramp)
    if t < t_total:
        r = t_total - t
        return distance - 0.5 * accel * r * r
    return distance


def check_move_against_model(tt, start_deg: float, stop_deg: float, speed: float, tolerance_deg: float,
                             velocity_tolerance: float = 0.05):
    samples = []
    tt.add_listener(samples.append)
    tt.move_to(stop_deg, speed)
    tt.wait_for(lambda s: abs(s.angle_deg - stop_deg) < 1e-3, timeout=5)
    tt.wait_until_stopped(5)
    tt.remove_listener(samples.append)
    assert all(b.t_ns > a.t_ns for a, b in zip(samples, samples[1:])), "timestamps strictly increase"
    moving = [s for s in samples if abs(s.angle_deg - start_deg) > 1e-3]
    t0 = moving[0].t_ns
    limits = MotionLimits()
    # fit the start instant (the first moving sample is somewhere in the first sample period)
    best = min((max(abs(s.angle_deg - start_deg - trapezoid((s.t_ns - t0) / 1e9 + dt, stop_deg - start_deg, speed,
                                                        limits.accel_deg_s2)) for s in moving), dt)
               for dt in [i * 1e-3 for i in range(0, 60)])
    assert best[0] < tolerance_deg, f"stream departs from the motion model by {best[0]:.3f} deg"
    mid = [s.velocity_deg_s for s in moving if 0.3 < (s.t_ns - t0) / 1e9 < 0.8 and s.velocity_deg_s is not None]
    assert mid and all(abs(v - speed) < velocity_tolerance * speed for v in mid)
    return samples


def test_cia402_over_the_pty_as_a_usb_adapters_serial_port(chamber):
    """The slcan adapter's pty, read only: nothing here waits on a heartbeat, which a busy host's
    pty worker delays (a move over the pty tripped the drive's consumer under two CPU hogs)."""
    endpoints, backdoor = chamber
    with can_turntable(endpoints, "channel", enable=False) as tt:
        status = tt.status()
        assert status.state == backdoor.call("drive")["state"]
        assert status.angle_deg == pytest.approx(backdoor.call("turntable")["position_deg"], abs=1e-3)


def test_cia402_operation_enabled_and_move(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        assert tt.status().state == "OPERATION ENABLED"
        assert backdoor.call("drive")["state"] == "OPERATION ENABLED"
        samples = check_move_against_model(tt, 0.0, 10.0, 10.0, tolerance_deg=0.1)
        rate = len(samples) / ((samples[-1].t_ns - samples[0].t_ns) / 1e9)
        assert 80 < rate < 120, "TPDOs on SYNC at about 100 Hz"
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(10.0, abs=1e-6)
        tt.run(-5.0)
        tt.wait_for(lambda s: s.angle_deg < 9.0, timeout=3)
        tt.stop()
        tt.wait_until_stopped(3)
        assert backdoor.call("turntable")["velocity_deg_s"] == 0


def test_cia402_over_tcp_and_soft_limits(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints, "channel_tcp", min_deg=-20, max_deg=20) as tt:
        with socket.socket(fileno=os.dup(tt.network.bus.serialPortOrig.fileno())) as sock:
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY), "SYNC, heartbeat, SDO: each sent at once"
        with pytest.raises(TurntableLimitError, match="outside the soft limits -20 .. 20"):
            tt.move_to(30)
        with pytest.raises(TurntableLimitError, match="at most 20 deg/s"):
            tt.run(100)
        assert backdoor.call("drive")["mode"] == 0, "nothing was sent"
        tt.run(20)  # the drive's own software limit (0x607D, set from ours) stops it at 20 deg
        tt.wait_until_stopped(5)
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(20.0, abs=0.05)


def test_cia402_fault_mid_move_is_reported_and_cleared(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        tt.move_to(20, 10)
        tt.wait_for(lambda s: s.angle_deg > 2.0, timeout=3)
        backdoor.call("turntable_fault", jam=True)  # a jam: the following error trips the drive
        with pytest.raises(TurntableFault, match="following error"):
            tt.wait_until_stopped(5)
        assert "following error" in tt.fault()
        tt.stop()  # the caller can always stop
        with pytest.raises(TurntableFault, match="reset_fault"):
            tt.move_to(0)
        tt.reset_fault()
        assert tt.status().state == "OPERATION ENABLED" and tt.fault() is None
        tt.move_to(0, 10)
        tt.wait_until_stopped(5)


HOST = textwrap.dedent("""
    import sys, time
    from rishw import logs
    from rishw.drivers.turntable.cia402 import Cia402Turntable
    from rishw.emulators.backdoor import BackdoorClient
    logs.configure()
    channel, node_id, counts, backdoor, lose_link, can_link = sys.argv[1:7]
    tt = Cia402Turntable(channel, node_id=int(node_id), counts_per_deg=float(counts), can_link=can_link == "1")
    tt.open()
    if lose_link == "1":  # the drive's heartbeat missing for about 1 s, then back
        with BackdoorClient(backdoor) as bd:
            bd.call("can_faults", silence_s=1.0)
        deadline = time.monotonic() + 5
        while not (tt.lost and tt._heartbeat_on):
            assert time.monotonic() < deadline, "loss and return not seen"
            time.sleep(0.01)
        tt.reset_fault()
    tt.run(10.0)
    tt.wait_for(lambda s: s.angle_deg > 1.0, timeout=5)
    print("running", flush=True)
    sys.stdin.readline()
    deadline = time.monotonic() + 2  # what the link told meanwhile, read
    while tt.lost is None and time.monotonic() < deadline:
        time.sleep(0.01)
    print(tt.lost, flush=True)
    sys.stdin.read()
""")


@pytest.mark.parametrize("lose_link", [False, True], ids=["plain", "after-a-lost-link"])
def test_killed_host_stops_the_drive_within_its_consumer_time(chamber, lose_link):
    """Whatever happened before (here: the drive unheard for 1 s, then reset_fault() and run()),
    an enabled drive is supervised: a SIGKILL of the host stops it within 0.5 s."""
    endpoints, backdoor = chamber
    can = endpoints["turntable_can"]
    host = subprocess.Popen([sys.executable, "-c", HOST, can["channel_tcp"], str(can["node_id"]), str(can["counts_per_deg"]),
                             endpoints["backdoor"], "1" if lose_link else "0", "0"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert host.stdout.readline().strip() == "running"
        assert backdoor.call("turntable")["velocity_deg_s"] > 9
        os.kill(host.pid, signal.SIGKILL)
        killed = time.monotonic_ns()
        host.wait()
        while True:
            state = backdoor.call("turntable")
            if state["velocity_deg_s"] == 0:
                break
            assert state["host_ns"] - killed < 2e9, "the drive kept turning"
        stopped_after_ms = (state["host_ns"] - killed) / 1e6
        assert stopped_after_ms <= 500, f"stopped {stopped_after_ms:.0f} ms after the host died"
        assert backdoor.call("drive")["error_code"] == 0x8130
    finally:
        if host.poll() is None:
            host.kill()


def test_a_frozen_host_stops_the_drive_after_its_host_timeout(chamber):
    """With can_link, a host process stopped (SIGSTOP: frozen, as by a debugger or a swap storm) keeps its CAN
    link process sending the heartbeat for host_timeout_ms (1 s: a Python host starved that long
    is tolerated), then the link silences it and the drive's consumer stops the drive; the host,
    running again, is told why."""
    endpoints, backdoor = chamber
    can = endpoints["turntable_can"]
    host = subprocess.Popen([sys.executable, "-c", HOST, can["channel_tcp"], str(can["node_id"]), str(can["counts_per_deg"]),
                             endpoints["backdoor"], "0", "1"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert host.stdout.readline().strip() == "running"
        os.kill(host.pid, signal.SIGSTOP)
        frozen = time.monotonic_ns()
        while (state := backdoor.call("turntable"))["velocity_deg_s"] != 0:
            assert state["host_ns"] - frozen < 3e9, "the drive kept turning"
            time.sleep(0.01)
        stopped_after_ms = (state["host_ns"] - frozen) / 1e6
        assert 1000 + 400 - 100 <= stopped_after_ms <= 1000 + 400 + 500, f"stopped {stopped_after_ms:.0f} ms after"
        assert backdoor.call("drive")["error_code"] == 0x8130
        os.kill(host.pid, signal.SIGCONT)
        host.stdin.write("report\n")
        host.stdin.flush()
        assert "keepalive missing" in host.stdout.readline()
    finally:
        host.kill()
        host.wait()


@pytest.mark.parametrize("silence_s, confirmed", [(2.5, True), (10.0, False)], ids=["deaf-a-while", "deaf-for-good"])
def test_a_stop_the_host_cannot_hear_answered_is_confirmed_only_by_what_the_drive_says_after(chamber, silence_s,
                                                                                             confirmed):
    """The host hears nothing of the bus (to the driver, as a receive thread stalled on a busy
    machine): its stop is never answered, the link is lost, our heartbeat goes silent and the
    drive's consumer stops the drive. Heard again within STILL_CHECK_S, the table is seen standing
    still: the stop is confirmed, the loss still reported. Never heard: not confirmed, in bounded time."""
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        tt.run(10.0)
        tt.wait_for(lambda s: s.angle_deg > 1.0, timeout=5)
        backdoor.call("can_faults", silence_s=silence_s)
        began = time.monotonic()
        assert tt.stop_safely() is confirmed
        took = time.monotonic() - began
        assert tt.lost, "the loss is reported, never cleared behind the user's back"
        # stop and quick stop, each an SDO tried twice (and one behind the loss's own quick stop), then the check
        assert took < 9 * tt.sdo_timeout_s + STILL_CHECK_S + 1.0, f"the stop took {took:.1f} s"
        assert _stopped_within(backdoor, 2.0) and backdoor.call("drive")["error_code"] == 0x8130


def _stopped_within(backdoor, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while backdoor.call("turntable")["moving"]:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_lost_can_frames_recover_or_fail_clearly(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        backdoor.call("can_faults", drop_to_bus=1)  # an SDO request lost: the SDO client retries
        tt.move_to(3, 10)
        tt.wait_until_stopped(5)
        backdoor.call("can_faults", drop_to_host=1)  # a reply lost
        tt.move_to(0, 10)
        tt.wait_until_stopped(5)
        backdoor.call("can_faults", corrupt_from_host=4)  # garbled ASCII: the adapter refuses it (BEL)
        tt.move_to(2, 10)
        tt.wait_until_stopped(5)
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(2.0, abs=1e-6)
        backdoor.call("can_faults", drop_to_host=10**9)  # the bus goes silent toward the host
        deadline = time.monotonic() + 3
        while tt.lost is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert tt.lost and re.search("no (heartbeat|position) from the drive", tt.lost)
        with pytest.raises(TurntableError, match="link lost|stale"):
            tt.move_to(5)


def test_ascii_positioner_move_and_commands(chamber):
    endpoints, backdoor = chamber
    with AsciiPositioner(endpoints["turntable_serial"]) as tt:
        assert tt.identity.startswith("EMCO,2090-")  # the 2090 manual, *IDN? (p. 133)
        # 0.1 deg readings over a 250 ms window: velocity to about 5 %
        samples = check_move_against_model(tt, 0.0, 10.0, 10.0, tolerance_deg=0.25, velocity_tolerance=0.1)
        assert len(samples) > 15
        assert tt.status().angle_deg == pytest.approx(10.0)
        tt.set_position(0.0)  # relabel: no motion
        assert tt.query("CP?") == "0.0" and backdoor.call("turntable")["position_deg"] == pytest.approx(10.0)
        with pytest.raises(TurntableLimitError):
            tt.move_to(181)
        tt.command("SK-5")  # the real controllers take SK-5 and SK -5 alike
        tt.wait_until_stopped(5)
        assert tt.query("CP?") == "-5.0"
        tt.command("LL -2")
        assert tt.query("LL?") == "-2.0"
        tt.command("SK -10")  # beyond the controller's lower limit: ignored, as the 2090 does
        assert tt.query("*OPC?") == "1" and tt.query("DIR?") == "0"
        tt.command("LL -180")
        tt.run(-3.0)
        tt.wait_for(lambda s: s.angle_deg < -5.5, timeout=3)
        tt.stop()
        tt.wait_until_stopped(3)
        assert backdoor.call("turntable")["velocity_deg_s"] == 0


def test_quick_stop_then_move_again(chamber):
    endpoints, backdoor = chamber
    with can_turntable(endpoints) as tt:
        tt.run(10.0)
        tt.wait_for(lambda s: s.angle_deg > 1.0, timeout=3)
        tt.quick_stop()
        tt.wait_until_stopped(3)
        assert backdoor.call("turntable")["velocity_deg_s"] == 0
        tt.move_to(0.0, 10.0)  # re-enabled by the driver
        tt.wait_until_stopped(5)
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(0.0, abs=1e-6)


def test_a_plain_canopen_master_drives_it(chamber):
    """Raw SDO, NMT and the 402 controlword sequence, with no rishw code on the master side."""
    import canopen

    endpoints, backdoor = chamber
    can = endpoints["turntable_can"]
    network = canopen.Network()
    network.connect(interface="slcan", channel=can["channel_tcp"], bitrate=can["bitrate"], sleep_after_open=0)
    try:
        node = network.add_node(can["node_id"], canopen.ObjectDictionary())
        node.sdo.RESPONSE_TIMEOUT = 1.0
        node.nmt.send_command(0x01)  # start
        sdo = node.sdo
        sdo.download(0x6060, 0, bytes([3]))  # profile velocity
        sdo.download(0x60FF, 0, (5 * can["counts_per_deg"]).to_bytes(4, "little", signed=True))
        for controlword in (0x06, 0x07, 0x0F):
            sdo.download(0x6040, 0, controlword.to_bytes(2, "little"))
        statusword = int.from_bytes(sdo.upload(0x6041, 0), "little")
        assert statusword & 0x6F == 0x27, "Operation Enabled"
        deadline = time.monotonic() + 3
        while backdoor.call("turntable")["velocity_deg_s"] < 4.9:
            assert time.monotonic() < deadline, "the drive did not turn"
        sdo.download(0x6040, 0, (0x010F).to_bytes(2, "little"))  # halt
        while backdoor.call("turntable")["velocity_deg_s"] != 0:
            assert time.monotonic() < deadline + 3
        position = int.from_bytes(sdo.upload(0x6064, 0), "little", signed=True)
        assert position / can["counts_per_deg"] == pytest.approx(backdoor.call("turntable")["reading_deg"], abs=1e-3)
    finally:
        network.disconnect()


def test_a_move_is_waited_for_to_its_end_though_its_status_comes_after_its_position(chamber, monkeypatch):
    """A SYNC's status (TPDO2) comes after its position (TPDO1): a move seen starting by its
    position was judged by the status before it (target reached, no velocity), and
    wait_until_stopped returned with the table turning (a loaded suite run, in the zeroing test
    below, where after a homing the set-point acknowledge's bit 12 was homing attained's). Here
    the statuses are held 0.1 s as the move starts, the last one read the one before the move."""
    endpoints, backdoor = chamber
    can = endpoints["turntable_can"]
    on_status, flowing = Cia402Turntable._on_status, threading.Event()
    flowing.set()
    monkeypatch.setattr(Cia402Turntable, "_on_status",
                        lambda self, pdo_map: (flowing.wait(1.0), on_status(self, pdo_map)))
    with Cia402Turntable(can["channel_tcp"], node_id=can["node_id"], counts_per_deg=can["counts_per_deg"]) as tt:
        target = round(tt.latest().angle_deg, 3) + 2.0
        before = tt._statusword  # standing still: target reached
        tt.move_to(target, 10.0)
        flowing.clear()
        tt._statusword, tt._velocity = before, 0.0  # the status read last is the one before the move
        threading.Timer(0.1, flowing.set).start()
        status = tt.wait_until_stopped(5)
        assert not status.moving and not backdoor.call("turntable")["moving"]
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(target, abs=1e-6)


def test_set_points_reach_a_drive_that_takes_its_controlword_once_a_cycle(chamber, monkeypatch):
    """A real drive takes its controlword and its mode once a cycle (here 50 ms): a bit raised and
    cleared between two is no edge, and a set-point given before the mode changed is the old
    mode's. After a homing the stream's statusword has bit 12 set (homing attained), here kept
    as the move starts (the statuses dropped for 0.4 s, less than the stream's stale_after_s):
    the handshake reads the set-point acknowledge by SDO after the edge, so the move starts at
    the first trigger (before, the stale bit 12 cleared the edge at once: no move, a second
    trigger, the same, and an error). A homing holds its edge until the position shows it: in
    homing mode already, homing attained is high from the homing before."""
    endpoints, backdoor = chamber
    can = endpoints["turntable_can"]
    on_status, dropping = Cia402Turntable._on_status, threading.Event()
    monkeypatch.setattr(Cia402Turntable, "_on_status",
                        lambda self, pdo_map: None if dropping.is_set() else on_status(self, pdo_map))
    said = []
    logs.ensure_sinks_fed()
    logs.add_sink(said.append)
    try:
        with Cia402Turntable(can["channel_tcp"], node_id=can["node_id"], counts_per_deg=can["counts_per_deg"]) as tt:
            backdoor.call("drive_cycle", seconds=0.05)
            here = round(tt.latest().angle_deg, 3)
            tt.set_position(here)  # homing method 35
            deadline = time.monotonic() + 2
            while not tt._statusword & 0x1000:  # the stream shows the homing's bit 12, homing attained
                assert time.monotonic() < deadline, hex(tt._statusword)
                time.sleep(0.01)
            true_start = backdoor.call("turntable")["position_deg"]
            dropping.set()
            threading.Timer(0.4, dropping.clear).start()
            tt.move_to(here + 1.0, 10.0)
            tt.wait_until_stopped(5)
            true_end = backdoor.call("turntable")["position_deg"]
            assert true_end - true_start == pytest.approx(1.0, abs=2 / can["counts_per_deg"])
            for label in (2.5, 4.0):  # the second in homing mode already, homing attained high
                tt.set_position(label)
                assert tt.latest().angle_deg == pytest.approx(label, abs=2 / can["counts_per_deg"])
            assert backdoor.call("turntable")["position_deg"] == pytest.approx(true_end, abs=1e-9), "no motion"
    finally:
        dropping.clear()
        backdoor.call("drive_cycle", seconds=0)
        logs.remove_sink(said.append)
    assert not [e for e in said if e.get("event") == "turntable did not start, triggering again"]


def test_cia402_zeroing_and_gear_ratio(chamber):
    endpoints, backdoor = chamber
    can = endpoints["turntable_can"]
    # the same drive described as a 100-count-per-degree motor encoder behind a 100:1 gear
    with Cia402Turntable(can["channel_tcp"], node_id=can["node_id"], counts_per_deg=can["counts_per_deg"] / 100,
                         gear_ratio=100) as tt:
        tt.move_to(3.0, 10.0)
        tt.wait_until_stopped(5)
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(3.0, abs=1e-6)
        tt.set_position(0.0)  # homing method 35: here is zero now, no motion
        assert tt.latest().angle_deg == pytest.approx(0.0, abs=1e-3)
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(3.0, abs=1e-6)
        tt.move_to(1.0, 10.0)
        tt.wait_until_stopped(5)
        assert backdoor.call("turntable")["position_deg"] == pytest.approx(4.0, abs=1e-6)


def test_hard_limit_faults_and_nmt_reset_boots_again(chamber, capsys):
    endpoints, backdoor = chamber
    with can_turntable(endpoints, min_deg=-179, max_deg=179) as tt:
        backdoor.call("turntable_fault", reason="hard limit switch")  # as the limit switch would
        deadline = time.monotonic() + 3
        while tt.fault() is None:
            assert time.monotonic() < deadline, "the fault was not reported"
            time.sleep(0.01)
        assert "0x7320" in tt.fault() and backdoor.call("drive")["error_code"] == 0x7320
        tt.reset_fault()
        assert tt.status().state == "OPERATION ENABLED"
        seen = []
        tt.network.subscribe(0x700 + tt.node_id, lambda can_id, data, ts: seen.append(data[0]))
        tt.node.nmt.state = "RESET COMMUNICATION"  # the drive boots again: boot-up, then heartbeats
        deadline = time.monotonic() + 2
        while not (0 in seen and 0x7F in seen[seen.index(0):]):
            assert time.monotonic() < deadline, f"no boot-up then pre-operational heartbeat: {seen}"
            time.sleep(0.01)
        assert backdoor.call("drive")["nmt"] == "PRE-OPERATIONAL"
