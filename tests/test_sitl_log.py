"""The SITL's on-board MCAP log (docs/interfaces.md section 4), from the real process, and the shipped example."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mcap.reader import make_reader

from sitl.process import SitlProcess
from test_sitl_mavlink import command, connect, mavlink, set_param, wait

ROOT = Path(__file__).resolve().parents[1]
TOPICS = {"/attitude", "/setpoint", "/pid/roll", "/pid/pitch", "/pid/yaw", "/params", "/disturbance", "/events"}


def read_log(path):
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert json.loads(schema.data)["type"] == "object"
            record = json.loads(message.data)
            # log_time = publish_time = vehicle time in integer ns; t is the same in s
            assert message.log_time == message.publish_time == round(record["t"] * 1e9)
            out.setdefault(channel.topic, []).append(record)
    return out


@pytest.mark.timeout(60)
def test_process_writes_the_on_board_log(tmp_path):
    with SitlProcess(["--speed", "max", "--log-dir", str(tmp_path), "--seed", "4"]) as sim:
        conn = connect(sim.port)
        assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
        assert set_param(conn, "HOV_RLL_KP", 35.0).param_value == 35.0
        assert set_param(conn, "HOV_RLL_KP", -1.0).param_value == 35.0
        assert command(conn, 31010, 2, -1.5, 0.5).result == mavlink.MAV_RESULT_ACCEPTED
        assert command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100000).result == 0
        t_now = wait(conn, "ATTITUDE").time_boot_ms  # vehicle time races at --speed max
        assert wait(conn, "ATTITUDE", 10, lambda m: m.time_boot_ms > t_now + 1000) is not None
        log_path = Path(sim.log)
        assert sim.stop() == 0  # SIGTERM: clean exit, log finalised
    assert log_path.parent == tmp_path and log_path.suffix == ".mcap"
    log = read_log(log_path)
    assert TOPICS <= set(log)
    params = log["/params"]
    assert [(p["name"], p["value"], p["previous"], p["accepted"]) for p in params] == [
        ("HOV_RLL_KP", 35.0, 30.0, True),
        ("HOV_RLL_KP", -1.0, 35.0, False),
    ]
    assert log["/disturbance"][0]["axis"] == "pitch" and log["/disturbance"][0]["volts"] == -1.5
    pitch = log["/pid/pitch"]
    d = [p["d"] for p in pitch]
    assert -1.5 in d and d[-1] == 0.0  # held 0.5 s, then released
    steps = [round(p["t"] * 100) for p in pitch]
    assert steps == list(range(steps[0], steps[0] + len(steps)))  # every 0.01 s step logged
    for p in pitch:  # u = P + I + D + FF, FF being the saturation clamp (0 in the linear range)
        # the log keeps 7 significant digits (float32): |u| <= 10 V, so the sum holds to 1e-6 V
        assert math.isclose(p["u"], p["P"] + p["I"] + p["D"] + p["FF"], abs_tol=1e-6)
        assert abs(p["u"]) <= 10.0
        assert p["FF"] == 0.0 or abs(p["u"]) == 10.0


def test_example_log_has_a_setpoint_step_and_a_disturbance():
    path = ROOT / "logs" / "example-hover.mcap"
    assert path.stat().st_size < 1_000_000
    log = read_log(path)
    assert TOPICS - {"/params"} <= set(log)
    roll_sp = [s["roll"] for s in log["/setpoint"]]
    assert roll_sp[0] == 0.0 and math.isclose(roll_sp[-1], math.radians(5), rel_tol=1e-6)  # 7 digits logged
    assert [d["volts"] for d in log["/disturbance"]] == [-2.0]
    assert len(log["/pid/roll"]) >= 500  # several seconds at 100 Hz
    assert len(log["/attitude"]) >= 50  # the same seconds at 10 Hz
    # /setpoint: at 10 Hz, and at the very step of each change
    changes = [s["t"] for prev, s in zip(log["/setpoint"], log["/setpoint"][1:]) if (prev["roll"], prev["pitch"]) != (s["roll"], s["pitch"])]
    assert changes == [1.0, 2.0]


def _messages(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]


def test_recording_is_deterministic_for_a_seed_and_the_shipped_example_is_current(tmp_path):
    from sitl.example import record

    record(tmp_path / "a.mcap", seed=0)
    record(tmp_path / "b.mcap", seed=0)
    record(tmp_path / "c.mcap", seed=1)
    a = _messages(tmp_path / "a.mcap")
    assert a == _messages(tmp_path / "b.mcap")
    assert a != _messages(tmp_path / "c.mcap")  # the seed drives the encoder noise
    # The committed example is what the current simulator records (else: re-run python -m sitl.example).
    assert a == _messages(ROOT / "logs" / "example-hover.mcap")


def test_process_runs_are_deterministic_for_a_seed(tmp_path):
    """Two processes, same seed, no client: the same on-board trace (the encoder noise is seeded)."""
    import subprocess
    import sys

    def run(seed, name):
        out = tmp_path / name
        proc = subprocess.run(
            [sys.executable, "-m", "sitl", "--link", "udpin:127.0.0.1:0", "--speed", "max", "--duration", "3", "--seed", str(seed), "--log-dir", str(out)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr
        (log,) = out.glob("*.mcap")
        return [(topic, t, data) for topic, t, data in _messages(log) if topic == "/pid/roll"]

    a, b, c = run(5, "a"), run(5, "b"), run(6, "c")
    assert len(a) == 300  # every control step (/attitude is logged at 10 Hz)
    assert a == b
    assert a != c


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_signal_stops_cleanly_with_a_readable_log(tmp_path, signame):
    import signal
    import time

    with SitlProcess(["--speed", "5", "--log-dir", str(tmp_path)]) as sim:
        time.sleep(0.3)  # some control steps get logged
        sim.proc.send_signal(getattr(signal, signame))
        assert sim.proc.wait(timeout=10) == 0
        log_path = Path(sim.log)
        sim.stop()
    with open(log_path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 10  # finalised: footer and summary written
    assert len(read_log(log_path)["/attitude"]) > 10
