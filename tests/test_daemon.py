"""`rishw daemon` end to end against the emulated chamber: the API, the queue, abort and the
emergency stop judged by the emulator's truth (its backdoor), validation, auth, SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from emulator_process import emulator
from rishw.client import Client, DaemonError
from rishw.daemon.instruments import InstrumentMonitor
from rishw.daemon.service import tcp_listener, unix_listener
from rishw.emulators.backdoor import BackdoorClient
from rishw.errors import ConfigError
from rishw.store import read_run

from daemon_process import SESSION, ready, run_daemon, start_daemon, stop, turning


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("daemon")
    proc = start_daemon(tmp)
    try:
        client = ready(proc, tmp / "d.sock")
        with BackdoorClient(client.status()["emulated"]["backdoor"]) as backdoor:
            yield client, backdoor, tmp, proc
        client.close()
    finally:
        stop(proc)


def test_the_unix_socket_is_private(daemon):
    _, _, tmp, _ = daemon
    assert stat.S_IMODE(os.stat(tmp / "d.sock").st_mode) == 0o600


def test_a_submitted_session_runs_and_is_in_the_history(daemon):
    client, backdoor, tmp, _ = daemon
    item = client.submit(session=SESSION)
    assert client.queue()["items"][0]["id"] == item["id"] and client.queue()["state"] == "stopped"
    client.start()
    done = client.wait(item["id"], timeout_s=120)
    assert done["ended"] == "done", done
    name = Path(done["run"]).name
    run = client.run(name)
    assert run["finished"] and run["summary"]["steps_latched"] == 16 and run["summary"]["collapse_events"] == 0
    assert "summary.json" in run["files"]
    assert client.http.get(f"/runs/{name}/summary.json").json()["ended"] == "done"
    assert not backdoor.call("turntable")["moving"]
    assert client.queue()["state"] == "running" and not client.queue()["items"]
    client.stop()


@pytest.mark.parametrize("how", ["abort", "estop"])
def test_abort_and_emergency_stop_mid_run_stop_the_table(daemon, how):
    client, backdoor, _, _ = daemon
    item = client.submit(session=SESSION | {"to_deg": 60.0})
    client.start()
    turning(client, backdoor)
    t0 = time.monotonic()
    answer = getattr(client, how)()
    done = client.wait(item["id"], timeout_s=60)
    stopped_s = time.monotonic() - t0
    assert not backdoor.call("turntable")["moving"], "the emulator's truth: the table stands"
    assert client.queue()["state"] == "stopped"
    if how == "abort":
        assert answer == {"aborted": True} and done["ended"].startswith("aborted"), done
    else:
        assert done["ended"].startswith("emergency stop") and "quick stop" in answer["how"], (answer, done)
        assert answer["elapsed_s"] < 5.0
    assert done["run"], done
    run = client.run(Path(done["run"]).name)
    assert run["finished"], "the run's files are complete"
    assert stopped_s < 30


def test_an_emergency_stop_after_an_abort_says_what_stopped_the_table(daemon):
    """The run is already stopping (abort): its stop becomes a quick stop, or, if it was
    confirmed before the e-stop came, the answer says so; never a quick stop that was not sent."""
    client, backdoor, _, _ = daemon
    item = client.submit(session=SESSION | {"to_deg": 60.0})
    client.start()
    turning(client, backdoor)
    client.abort()
    answer = client.estop()
    done = client.wait(item["id"], timeout_s=60)
    assert not backdoor.call("turntable")["moving"]
    assert done["ended"].startswith(("aborted", "emergency stop")), done
    run = read_run(Path(done["run"]))
    assert run["finished"], "the run's files are complete"
    (stop,) = [e for e in run["streams"]["events"] if e.get("event") == "turntable stopped" and "why" in e]
    if stop["quick_stop"]:
        assert answer["how"].startswith("quick stop by the run's process"), answer
    else:
        assert "had already stopped the table (aborted)" in answer["how"], answer


def test_bad_submissions_get_one_clear_4xx_and_nothing_is_queued(daemon):
    client, _, _, _ = daemon
    cases = [({"preset": "no-such"}, 422, "no such preset"),
             ({"session": SESSION | {"speed": 3}}, 422, "unknown key 'speed'"),
             ({"session": SESSION | {"plan": "zigzag"}}, 422, "plan"),
             ({"session": SESSION | {"to_deg": 5000.0}}, 422, "to_deg"),
             ({"toml": "plan = "}, 422, "not valid TOML"),
             ({"toml": "a = " + "[" * 100_000}, 422, "nested too deep"),
             ({"session": SESSION | {"name": "a\nb"}}, 422, "printable characters"),
             ({"preset": "paper-direct", "toml": "x"}, 422, "exactly one")]
    for body, status, text in cases:
        with pytest.raises(DaemonError) as err:
            client.submit(**body)
        assert err.value.status == status and text in str(err.value), (body, str(err.value))
    r = client.http.post("/queue", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 400 and "JSON" in r.json()["error"]
    for nested in (b"[" * 100_000, b'{"session": {"steps": ' + b"9" * 5000 + b"}}"):  # too deep; too long
        r = client.http.post("/queue", content=nested, headers={"content-type": "application/json"})
        assert r.status_code == 400 and "JSON" in r.json()["error"]
    r = client.http.post("/queue", content=b" " * (300 * 1024), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert client.http.get("/runs/..%2F..%2Fetc").status_code == 404
    for path in ("/runs/r1%00", "/runs/r1%00/summary.json"):  # a NUL was a plain-text 500
        r = client.http.get(path)
        assert r.status_code == 404 and "no run" in r.json()["error"], r.text
    assert client.http.get("/openapi.json").json()["info"]["title"] == "rishw daemon"
    assert client.queue()["items"] == []


def test_the_listeners_refuse_a_file_that_is_not_a_socket_and_ports_out_of_range(tmp_path):
    precious = tmp_path / "chamber.toml"
    precious.write_text("[ris]\n")
    with pytest.raises(ConfigError, match="not a socket is there; give another path"):
        unix_listener(str(precious))
    assert precious.read_text() == "[ris]\n", "never deleted"
    for port in ("0", "99999", "-1"):
        with pytest.raises(ConfigError, match="give ADDRESS:PORT"):
            tcp_listener(f"127.0.0.1:{port}", allow_remote=False)


def test_a_session_taken_before_the_first_probes_waits_for_them():
    """`submit --start` just after the daemon started: not refused as "not checked yet"."""
    monitor = InstrumentMonitor({})
    assert set(InstrumentMonitor({}).missing().values()) == {"not checked yet"}

    def first_probes():
        time.sleep(0.2)
        with monitor.lock:
            for state in monitor.state.values():
                state.update(connected=True, checked=time.time())

    threading.Thread(target=first_probes, daemon=True).start()
    assert monitor.missing(first_probe_s=10.0) == {}


def test_the_soft_limits_are_checked_at_submission(daemon):
    client, _, _, _ = daemon
    limits = client.status()["instruments"]["turntable"]["limits"]
    with pytest.raises(DaemonError) as err:
        client.submit(session=SESSION | {"to_deg": limits["max_deg"]})
    assert err.value.status == 422 and "soft limits" in str(err.value)


def test_tcp_needs_the_token_and_loopback(tmp_path):
    token = tmp_path / "token"
    token.write_text("s3cret-token-0123456789\n")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = subprocess.run([sys.executable, "-m", "rishw", "daemon", "--emulated", "--listen", f"0.0.0.0:{port}",
                          "--token-file", str(token)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "not a loopback address" in out.stderr and "Traceback" not in out.stderr
    proc = start_daemon(tmp_path, "--listen", f"127.0.0.1:{port}", "--token-file", str(token))
    try:
        ready(proc, tmp_path / "d.sock")
        url = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{url}/status").status_code == 401
        assert httpx.get(f"{url}/status", headers={"Authorization": "Bearer wrong"}).status_code == 401
        with Client(url=url, token="s3cret-token-0123456789") as c:
            assert c.status()["healthy"]
    finally:
        stop(proc)


@contextmanager
def _turning_apart(tmp_path: Path):
    """A daemon against a chamber started apart (as a real one is), so its truth outlives the
    daemon, with a session turning: (the daemon's process, its client, the backdoor, the item)."""
    config = tmp_path / "chamber.toml"
    with emulator("--chamber-config", str(config)) as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        proc = run_daemon("--config", str(config), "--socket", str(tmp_path / "d.sock"), "--runs",
                          str(tmp_path / "runs"))
        try:
            client = ready(proc, tmp_path / "d.sock")
            item = client.submit(session=SESSION | {"to_deg": 60.0})
            client.start()
            turning(client, backdoor)
            yield proc, client, backdoor, item
        finally:
            stop(proc)


def test_sigterm_mid_run_stops_the_table_completes_the_run_and_exits_0(tmp_path):
    with _turning_apart(tmp_path) as (proc, client, backdoor, _):
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        assert proc.returncode == 0, proc.stderr_text()
        assert time.monotonic() - t0 < 5.0
        assert not backdoor.call("turntable")["moving"]
    (run,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    assert (run / "summary.json").exists(), "the run's files are complete"
    assert not (tmp_path / "d.sock").exists()


def _run_process(daemon_pid: int) -> int:
    """The daemon's `rishw run` process (from /proc: no pgrep needed)."""
    for status in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(status.read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (status.parent / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue  # ended meanwhile
        if ppid == daemon_pid and b"run" in cmdline[1:4]:
            return int(status.parent.name)
    raise AssertionError("no run process")


def test_an_abort_of_a_hung_run_kills_it_and_the_daemon_says_how_the_table_stands(tmp_path):
    """A run's process that no longer answers (stopped, as a deadlock would leave it) neither
    stops the table nor ends on an abort: it is killed after ABORT_WAIT_S, the daemon reads the
    drive (its heartbeat consumer stopped it) and the history says so (the item stayed running
    and the queue blocked for good)."""
    from rishw.daemon.worker import ABORT_WAIT_S

    with _turning_apart(tmp_path) as (proc, client, backdoor, item):
        os.kill(_run_process(proc.pid), signal.SIGSTOP)
        t0 = time.monotonic()
        assert client.abort() == {"aborted": True}
        done = client.wait(item["id"], timeout_s=ABORT_WAIT_S + 30)
        assert ABORT_WAIT_S <= time.monotonic() - t0 < ABORT_WAIT_S + 15
        assert done["ended"].startswith("aborted (failed: rishw run exited -9; turntable standing at"), done
        assert "0x8130" in done["ended"] or "heartbeat" in done["ended"], done
        assert not backdoor.call("turntable")["moving"]
        assert "its process killed" in proc.stderr_text()


def test_the_client_commands(daemon, tmp_path):
    _, _, tmp, _ = daemon
    sock = str(tmp / "d.sock")

    def rishw(*args):
        return subprocess.run([sys.executable, "-m", "rishw", *args], capture_output=True, text=True, timeout=60)
    out = rishw("status", "--socket", sock, "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["healthy"]
    session = tmp_path / "s.toml"
    session.write_text('plan = "row-by-row"\nspeed = 3\n')
    out = rishw("submit", str(session), "--socket", sock)
    assert out.returncode == 2 and "unknown key 'speed'" in out.stderr and "Traceback" not in out.stderr
    out = rishw("submit", "paper-direct", "--socket", sock)
    assert out.returncode == 0 and out.stdout.startswith("queued q")
    out = rishw("queue", "clear", "--socket", sock, "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["removed"] == 1
    out = rishw("runs", "list", "--socket", sock, "--json")
    assert out.returncode == 0, out.stderr
    names = [r["name"] for r in json.loads(out.stdout)]
    assert names == sorted(p.name for p in (tmp / "runs").glob("*") if (p / "events.jsonl").exists())
    for name in names[-1:]:  # the module's earlier tests ran sessions (none if this one runs alone)
        out = rishw("runs", "show", name, "--socket", sock)
        assert out.returncode == 0 and "ended" in out.stdout, out.stderr
    out = rishw("runs", "show", "no-such-run", "--socket", sock)
    assert out.returncode != 0 and "no run 'no-such-run'" in out.stderr and "Traceback" not in out.stderr
    out = rishw("status", "--socket", str(tmp_path / "none.sock"))
    assert out.returncode == 2 and "is it running?" in out.stderr and "Traceback" not in out.stderr


def test_watch_follows_a_session_to_its_end(daemon):
    client, _, tmp, _ = daemon
    # unbuffered: readline takes one line and no more, so communicate() gets all the rest
    watch = subprocess.Popen([sys.executable, "-m", "rishw", "watch", "--socket", str(tmp / "d.sock"), "--json",
                              "--until-finished"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0)
    try:
        first = watch.stdout.readline()
        assert json.loads(first)["id"] >= 1, "subscribed: the recent events come first"
        item = client.submit(session=SESSION)
        client.start()
        rest, err = watch.communicate(timeout=120)
    finally:
        watch.kill()
        client.stop()
    assert watch.returncode == 0, err
    out = (first + rest).decode()
    assert all(line.startswith("{") for line in out.splitlines()), out[:2000]
    events = [json.loads(line) for line in out.splitlines()]
    assert [e["id"] for e in events] == sorted(e["id"] for e in events)
    started = next(i for i, e in enumerate(events) if e["type"] == "started" and e["item"] == item["id"])
    events = events[started:]  # the recent events replayed first may hold earlier sessions'
    assert {e["type"] for e in events} >= {"started", "step", "level", "angle", "table", "finished"}
    assert sum(e["type"] == "step" for e in events) == 16
    assert events[-1]["type"] == "finished" and events[-1]["item"] == item["id"] and events[-1]["ended"] == "done"


def test_a_start_with_instruments_unplugged_reports_them_and_picks_them_up(tmp_path):
    """As after a restart with the cables out: the daemon comes up, says which are missing, starts
    no session, and finds them when they are plugged back (the monitor's backoff: 1, 2, 5 s...)."""
    config = tmp_path / "chamber.toml"
    with emulator("--chamber-config", str(config)) as (ep, _), BackdoorClient(ep["backdoor"]) as backdoor:
        backdoor.call("unplug")
        backdoor.call("can_unplug")
        proc = run_daemon("--config", str(config), "--socket", str(tmp_path / "d.sock"), "--runs",
                           str(tmp_path / "runs"))
        try:
            client = Client(socket=str(tmp_path / "d.sock"))
            instruments = _until(lambda: _probed(client), "every instrument probed")
            assert not instruments["ris"]["connected"] and instruments["ris"]["last_error"]
            assert not instruments["turntable"]["connected"] and instruments["turntable"]["last_error"]
            assert instruments["powermeter"]["connected"]
            item = client.submit(session=SESSION)
            client.start()
            queue = _until(lambda: (q := client.queue())["state"] == "stopped" and q, "the queue stopped")
            assert "instruments missing" in queue["stopped_because"] and "ris" in queue["stopped_because"]
            assert [i["id"] for i in queue["items"]] == [item["id"]] and not client.history(), "nothing ran"
            backdoor.call("plug")
            backdoor.call("can_plug")
            _until(lambda: all(s["connected"] for s in client.status()["instruments"].values()), "found again")
            client.start()
            assert client.wait(item["id"], timeout_s=120)["ended"] == "done"
        finally:
            stop(proc)


def _probed(client: Client) -> dict | None:
    try:
        instruments = client.status()["instruments"]
    except DaemonError:
        return None  # not listening yet
    return instruments if all(s["connected"] is not None for s in instruments.values()) else None


def _until(fn, what: str, timeout_s: float = 60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = fn()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"not {what} within {timeout_s:g} s")

