"""Every reader on small files the tests write, and bad files -> one-line LogReadError."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

from identification import LogReadError, fit_axis, read_log
from testkit.closedloop import RIG_B0, RIG_L, RIG_PID, simulate


@pytest.fixture(scope="module")
def rig():
    # 20 s of the rig in closed loop with a logged -5 V disturbance step at 12 s.
    return simulate(RIG_B0, RIG_L, t_end=20.0, noise_std=math.radians(0.02), d_step=-5.0, d_time=12.0, pid=RIG_PID, seed=11, period=5.0)


def _write_csv(path, data, names=("t", "u", "y", "r", "d")):
    cols = [data.t, data.u, data.y, data.r, data.d]
    with open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        for row in zip(*cols):
            fh.write(",".join(repr(float(v)) for v in row) + "\n")


def test_csv_roundtrip_and_fit(tmp_path, rig):
    path = tmp_path / "steps.csv"
    _write_csv(path, rig)
    data = read_log(path)["roll"]
    for name in ("t", "u", "y", "r", "d"):
        np.testing.assert_array_equal(getattr(data, name), getattr(rig, name))  # repr() round-trips floats exactly
    fit = fit_axis(data)
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.03)  # issue tolerance
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.010)


def test_csv_column_options(tmp_path, rig):
    path = tmp_path / "named.csv"
    _write_csv(path, rig, names=("time_s", "effort", "angle", "sp", "dist"))
    data = read_log(path, "pitch", time="time_s", input="effort", output="angle", setpoint="sp", disturbance="dist")
    assert list(data) == ["pitch"]
    np.testing.assert_array_equal(data["pitch"].u, rig.u)
    np.testing.assert_array_equal(data["pitch"].d, rig.d)


@pytest.mark.parametrize(
    "content, match",
    [
        ("", "empty"),
        ("a,b,c\n1,2,3\n2,3,4\n", "missing column"),
        ("t,u,y\n0,1,2\n0.01,x,3\n0.02,1,1\n", "line 3, column 'u'"),
        ("t,u,y\n0,1,2\n0.01,1\n0.02,1,1\n", "line 3 has no 'y'"),
        ("t,u,y\n0,1,2\n", "fewer than 2 data rows"),
        ("t,u,y\n0,1,2\n0,1,3\n", "not strictly increasing"),
        ("t,u,y\n0,1,2\n0.01,nan,3\n", "not finite"),
    ],
)
def test_bad_csv(tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(LogReadError, match=match) as info:
        read_log(path)
    assert "\n" not in str(info.value)


def test_random_bytes_and_missing_file(tmp_path):
    path = tmp_path / "noise.bin"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(LogReadError, match="not a recognised log format"):
        read_log(path)
    with pytest.raises(LogReadError, match="no such file"):
        read_log(tmp_path / "absent.csv")


AXIS_SCHEMA = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in ("t", "desired", "achieved", "u", "P", "I", "D", "FF", "d")},
}


def _write_mcap(path, data_by_axis, extra_topic=True):
    from mcap.writer import Writer

    with open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="", library="mavtune-tests")
        schema = writer.register_schema("mavtune.AxisControl", "jsonschema", json.dumps(AXIS_SCHEMA).encode())
        channels = {a: writer.register_channel(f"/pid/{a}", "json", schema) for a in data_by_axis}
        att_schema = writer.register_schema("mavtune.Attitude", "jsonschema", b'{"type": "object"}')
        att = writer.register_channel("/attitude", "json", att_schema)
        first = next(iter(data_by_axis.values()))
        for k in range(len(first)):
            t = float(first.t[k])
            ns = int(round(t * 1e9))
            for a, d in data_by_axis.items():
                msg = {"t": t, "desired": float(d.r[k]), "achieved": float(d.y[k]), "u": float(d.u[k]),
                       "P": float(d.u[k]), "I": 0.0, "D": 0.0, "FF": 0.0, "d": float(d.d[k]) if d.d is not None else 0.0}
                writer.add_message(channels[a], ns, json.dumps(msg).encode(), ns)
            if extra_topic:
                writer.add_message(att, ns, json.dumps({"t": t, "roll": 0.0}).encode(), ns)
        writer.finish()


def test_mcap_roundtrip_and_fit(tmp_path, rig):
    other = simulate(0.5, 0.05, t_end=20.0, seed=12, period=5.0)
    path = tmp_path / "run.mcap"
    _write_mcap(path, {"roll": rig, "pitch": other})
    data = read_log(path)
    assert sorted(data) == ["pitch", "roll"]
    np.testing.assert_array_equal(data["roll"].y, rig.y)
    np.testing.assert_array_equal(data["roll"].d, rig.d)
    np.testing.assert_allclose(data["roll"].t, rig.t, atol=1e-12)
    assert data["pitch"].d is None  # all-zero d: no known disturbance
    assert list(read_log(path, "pitch")) == ["pitch"]
    fit = fit_axis(data["roll"])
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.03)
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.010)


def test_bad_mcap(tmp_path, rig):
    path = tmp_path / "run.mcap"
    _write_mcap(path, {"roll": rig})
    raw = path.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(LogReadError, match="MCAP") as info:
        read_log(truncated)
    assert "\n" not in str(info.value)
    with pytest.raises(LogReadError, match="no /pid/yaw"):
        read_log(path, "yaw")
    with pytest.raises(LogReadError, match="axis must be"):
        read_log(path, "elevation")


def _tlog_bytes(data_by_axis, boot_offset_s=1000.0):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)  # another vehicle's ATTITUDE: must be ignored
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    out = bytearray()

    def put(t, msg, link):
        out.extend(struct.pack(">Q", int((t + boot_offset_s) * 1e6)) + msg.pack(link))

    first = data_by_axis["roll"]
    for k in range(len(first)):
        t = float(first.t[k])
        ms = int(round(t * 1000))
        angles = {a: float(data_by_axis[a].y[k]) if a in data_by_axis else 0.0 for a in ("roll", "pitch", "yaw")}
        put(t, vehicle.attitude_encode(ms, angles["roll"], angles["pitch"], angles["yaw"], 0, 0, 0), vehicle)
        put(t, other.attitude_encode(ms, 1.0, 1.0, 1.0, 0, 0, 0), other)
        for axis_id, a in ((1, "roll"), (2, "pitch"), (3, "yaw")):
            if a in data_by_axis:
                u = float(data_by_axis[a].u[k])
                # u = P + I + D + FF, split unevenly on purpose
                put(t, vehicle.pid_tuning_encode(axis_id, 0.0, angles[a], 0.0, 0.5 * u, 0.25 * u, 0.25 * u, 0.0), vehicle)
        r = float(first.r[k])
        q = [math.cos(r / 2), math.sin(r / 2), 0.0, 0.0]  # roll-only set-point
        put(t, vehicle.attitude_target_encode(ms, 0, q, 0, 0, 0, 0.5), vehicle)
        put(t, gcs.set_attitude_target_encode(ms, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5), gcs)
    return bytes(out)


def test_tlog_roundtrip(tmp_path, rig):
    path = tmp_path / "flight.tlog"
    path.write_bytes(_tlog_bytes({"roll": rig}))
    data = read_log(path)
    assert list(data) == ["roll"]
    d = data["roll"]
    np.testing.assert_allclose(d.t, rig.t, atol=1e-9)  # time_boot_ms: exact for 10 ms steps
    np.testing.assert_allclose(d.y, rig.y, atol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(d.u, rig.u, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(d.r, rig.r, atol=1e-6)
    fit = fit_axis(d, window=(0.0, 11.9))  # a tlog does not carry the -5 V d step at 12 s: fit before it
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.03)
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.010)


def test_truncated_tlog_reads_what_is_there(tmp_path, rig):
    raw = _tlog_bytes({"roll": rig})
    path = tmp_path / "cut.tlog"
    path.write_bytes(raw[: len(raw) // 2 + 7])  # cut mid-record
    d = read_log(path)["roll"]
    assert 0.4 * len(rig) < len(d) < 0.6 * len(rig)


def _dataflash_bytes(data_by_axis):
    def fmt(type_id, length, name, form, cols):
        return b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", type_id, length, name.encode(), form.encode(), cols.encode())

    out = bytearray(fmt(0x80, 89, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    out += fmt(200, 3 + 8 + 24, "ANG", "Qffffff", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw")
    out += fmt(201, 3 + 8 + 12, "RATE", "Qfff", "TimeUS,ROut,POut,YOut")
    roll = data_by_axis["roll"]
    for k in range(len(roll)):
        us = int(round(roll.t[k] * 1e6))
        deg = math.degrees
        out += b"\xa3\x95" + bytes([200]) + struct.pack("<Qffffff", us, deg(roll.r[k]), deg(roll.y[k]), 0, 0, 350.0, 350.0 + 20 * roll.t[k])
        out += b"\xa3\x95" + bytes([201]) + struct.pack("<Qfff", us, roll.u[k], 0.0, 0.0)
    return bytes(out)


def test_dataflash_roundtrip(tmp_path, rig):
    path = tmp_path / "flight.BIN"
    path.write_bytes(_dataflash_bytes({"roll": rig}))
    data = read_log(path)
    assert sorted(data) == ["pitch", "roll", "yaw"]
    d = data["roll"]
    np.testing.assert_allclose(d.t, rig.t, atol=1e-9)
    np.testing.assert_allclose(d.y, rig.y, atol=1e-6)  # float32 degrees
    np.testing.assert_allclose(d.u, rig.u, rtol=1e-6, atol=1e-5)
    # yaw runs 350 + 20 t deg: unwrapped through 360 deg, continuous
    np.testing.assert_allclose(np.diff(data["yaw"].y), math.radians(20 * 0.01), atol=1e-4)


def test_bad_dataflash(tmp_path):
    path = tmp_path / "header_only.BIN"
    path.write_bytes(b"\xa3\x95\x80" + bytes(86))
    with pytest.raises(LogReadError) as info:
        read_log(path)
    assert "\n" not in str(info.value)


def test_csv_with_byte_order_mark_and_directory(tmp_path, rig):
    path = tmp_path / "excel.csv"
    _write_csv(path, rig)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # spreadsheet exports often start with a BOM
    np.testing.assert_array_equal(read_log(path)["roll"].y, rig.y)
    with pytest.raises(LogReadError, match="directory"):
        read_log(tmp_path)
