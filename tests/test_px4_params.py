"""PX4 parameters: the table against PX4's metadata, bytewise integers, and a verified read/write on the real firmware.

The firmware (PX4 SIH, a process on UDP loopback; nothing mocked) is found at $MAVTUNE_PX4 or
<repo>/../shared/peers/px4; without it the tests that need it skip with the reason.
"""

from __future__ import annotations

import json
import lzma
import math
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from assistant.link import Link
from assistant.params import ParamClient, ParamError, decode_value, encode_value
from assistant.vehicles.px4.parameters import PARAMS, is_px4_multirotor, param_names
from assistant.vehicles.px4.peer import Px4NotFound, Px4Peer, find_px4
from testkit.px4 import PEER, requires_px4

_INT32 = 6


def _echo(value_field: float, param_type: int) -> object:
    """A PARAM_VALUE as the vehicle sends it: packed and parsed by pymavlink, so the bytes are the wire's."""
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = tx.param_value_encode(b"SDLOG_PROFILE", value_field, param_type, 898, 3).pack(tx)
    return mavlink2.MAVLink(None, srcSystem=255, srcComponent=190).parse_buffer(bytearray(frame))[0]


@pytest.mark.parametrize("value", [0, 24, 131, 4095, -1, -8_388_608, 2_147_483_647, -2_147_483_648])
def test_bytewise_integer_round_trip(value):
    field = encode_value("SDLOG_PROFILE", value, _INT32, bytewise=True)
    assert struct.pack("<f", field) == struct.pack("<i", value)  # the int32 bit pattern in the float field
    assert decode_value(_echo(field, _INT32), bytewise=True) == value


def test_c_cast_vehicles_keep_the_float():
    assert encode_value("SYSID_MYGCS", 255, _INT32, bytewise=False) == 255.0
    assert decode_value(_echo(255.0, _INT32), bytewise=False) == 255.0


def test_bytewise_refuses_what_it_cannot_carry():
    with pytest.raises(ParamError, match="not an integer"):
        encode_value("SDLOG_PROFILE", 2.5, _INT32, bytewise=True)
    with pytest.raises(ParamError, match="signalling NaN"):  # 0x7f800001: Python's float cannot carry it unchanged
        encode_value("SDLOG_PROFILE", 0x7F800001, _INT32, bytewise=True)


def test_tuned_names_per_axis():
    assert param_names("roll") == ("MC_ROLL_P", "MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLLRATE_FF",
                                   "MC_ROLLRATE_K", "MC_RR_INT_LIM", "MC_ROLLRATE_MAX")
    assert param_names("yaw")[-2:] == ("MC_YR_INT_LIM", "MC_YAWRATE_MAX")


@requires_px4
def test_table_is_pxs_metadata():
    assert PEER is not None
    doc = json.loads(lzma.open(PEER / "etc" / "extras" / "parameters.json.xz").read())
    meta = {p["name"]: p for p in doc["parameters"]}
    for name, p in PARAMS.items():
        m = meta[name]
        assert p.default == pytest.approx(float(m["default"])), name
        assert p.min == (float(m["min"]) if m.get("min") is not None else -math.inf), name
        assert p.max == (float(m["max"]) if m.get("max") is not None else math.inf), name
        assert p.kind == ("int32" if m["type"] == "Int32" else "float"), name


@requires_px4
def test_read_and_write_on_px4(tmp_path):
    with Px4Peer(1.0, run_dir=tmp_path) as peer, Link(peer.connect_url) as link:
        link.wait_vehicle(15.0)
        hb = link.vehicle_heartbeat
        assert is_px4_multirotor(hb.autopilot, hb.type) and link.target_system == peer.instance + 1
        client = ParamClient(link)
        assert client.bytewise  # from the HEARTBEAT (MAV_AUTOPILOT_PX4) ...
        assert client.detect_encoding()  # ... and from AUTOPILOT_VERSION's PARAM_ENCODE_BYTEWISE
        # an integer set at boot (PX4_PARAM_SDLOG_PROFILE=24) reads as 24, not as the float 3.4e-44 of its bits
        assert client.get("SDLOG_PROFILE") == 24.0 and client.types["SDLOG_PROFILE"] == _INT32
        assert client.set("SDLOG_PROFILE", 27) == 27.0  # read only at boot: harmless in flight
        assert client.get("SDLOG_PROFILE") == 27.0
        assert client.get("MC_ROLLRATE_P") == pytest.approx(0.15, abs=1e-7)  # the firmware default
        assert client.set("MC_ROLLRATE_P", 0.16) == pytest.approx(0.16, abs=1e-7)
        assert client.get("MC_ROLLRATE_P") == pytest.approx(0.16, abs=1e-7)
        with pytest.raises(ParamError):  # a float for an integer parameter is refused here, not sent as bits
            client.set("SDLOG_PROFILE", 2.5)


@requires_px4
def test_two_peers_get_their_own_instances(tmp_path):
    # instances are machine-global (/tmp/px4_lock-N): the second start must pick another free one
    with Px4Peer(1.0, run_dir=tmp_path / "a") as a, Px4Peer(1.0, run_dir=tmp_path / "b") as b:
        assert a.instance != b.instance and a.connect_url != b.connect_url
        for peer in (a, b):
            with Link(peer.connect_url) as link:
                assert link.wait_vehicle(15.0) == (peer.instance + 1, 1)
    assert a.proc is not None and a.proc.returncode == 0 and b.proc is not None and b.proc.returncode == 0


def test_absent_peer_is_a_clear_error(tmp_path):
    with pytest.raises(Px4NotFound, match="MAVTUNE_PX4"):
        find_px4(tmp_path)
