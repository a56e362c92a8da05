"""`rishw turntable` against the emulated chamber, both controllers."""

import json

import pytest

from emulator_process import emulator
from rishw.cli import main


@pytest.fixture(scope="module")
def endpoints():
    with emulator() as (ep, _):
        yield ep


def test_status_is_read_only(endpoints, capsys):
    from rishw.emulators.backdoor import BackdoorClient

    can = endpoints["turntable_can"]
    with BackdoorClient(endpoints["backdoor"]) as backdoor:
        before = backdoor.call("drive")["state"]
        assert main(["turntable", "--can", can["channel"], "--node-id", str(can["node_id"]), "status", "--json"]) == 0
        assert backdoor.call("drive")["state"] == before, "status changed nothing on the drive"
        assert backdoor.call("drive")["consumer"] is None
    # CiA 301's identity objects, as the emulated drive answers them (docs/turntable.md)
    assert json.loads(capsys.readouterr().out)["identity"] == {
        "device_type": "0x00020192", "vendor_id": "0x00000000", "product_code": "0x00000402",
        "revision": "0x00010000", "serial": "0x00000001", "name": "rishw emulated CiA 402 drive"}


def test_can_status_move_jog(endpoints, capsys):
    can = endpoints["turntable_can"]
    base = ["turntable", "--can", can["channel_tcp"], "--node-id", str(can["node_id"])]  # see test_turntable_hil
    assert main(base + ["status", "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["moving"] is False and status["fault"] is None
    assert main(base + ["move", "--to", "2", "--speed", "10"]) == 0
    out = capsys.readouterr().out
    assert "deg/s" in out and out.strip().splitlines()[-1] == "at 2.000 deg"
    assert main(base + ["jog", "--velocity", "-5", "--for", "0.3"]) == 0
    capsys.readouterr()
    assert main(base + ["status", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["angle_deg"] < 2.0


def test_serial_and_errors(endpoints, capsys):
    base = ["turntable", "--serial", endpoints["turntable_serial"]]
    assert main(base + ["move", "--to", "1"]) == 0
    assert capsys.readouterr().out.strip().endswith("at 1.000 deg")
    assert main(base + ["move", "--to", "500"]) == 2
    assert "outside the soft limits" in capsys.readouterr().err
    assert main(["turntable", "status"]) == 2
    assert "no turntable" in capsys.readouterr().err
    assert main(["turntable", "--can", "/dev/nope", "status"]) == 2
    assert "cannot open the CAN adapter" in capsys.readouterr().err
