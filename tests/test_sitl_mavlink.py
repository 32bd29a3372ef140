"""The SITL as a real process, reached by a pymavlink client over UDP on loopback."""

from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from sitl.process import SitlProcess  # noqa: E402

mavlink = mavutil.mavlink
PARAM_COUNT = 24  # 8 gains x 3 axes (docs/interfaces.md section 3)


@pytest.fixture()
def sim():
    with SitlProcess(["--speed", "max", "--no-log", "--seed", "1"]) as s:
        yield s


def connect(port: int, timeout: float = 10.0):
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190, dialect="ardupilotmega")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        if hb is not None and hb.get_srcComponent() == 1:
            return conn
    raise TimeoutError("no HEARTBEAT from the SITL")


def wait(conn, type_, timeout=5.0, cond=lambda m: True):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = conn.recv_match(type=type_, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
        if m is not None and cond(m):
            return m
    return None


def command(conn, cmd, *params, timeout=12.0, tries=6):
    """COMMAND_LONG with the retries a real client makes: UDP may drop the ACK in a telemetry flood
    (this raw client parses every 100 Hz frame; on a loaded machine 3 x 2 s lost one ACK in a CI-like run)."""
    p = list(params) + [0.0] * (7 - len(params))
    for confirmation in range(tries):
        conn.mav.command_long_send(1, 1, cmd, confirmation, *p)
        ack = wait(conn, "COMMAND_ACK", timeout / tries, lambda m: m.command == cmd and _answers(m, cmd, p))
        if ack is not None:
            return ack
    return None


def _answers(ack, cmd, params) -> bool:
    # A late ACK of an earlier, retried disturbance command must not pass for this one's:
    # an accepted disturbance ACK echoes its axis in result_param2 (docs/interfaces.md).
    return not (cmd == 31010 and ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.result_param2 != int(params[0]))


def set_param(conn, name, value, timeout=5.0):
    conn.mav.param_set_send(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
    return wait(conn, "PARAM_VALUE", timeout, lambda m: m.param_id == name)


def test_heartbeat_identity(sim):
    conn = connect(sim.port)
    hb = wait(conn, "HEARTBEAT", cond=lambda m: m.get_srcComponent() == 1)
    assert hb.get_srcSystem() == 1
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # starts disarmed
    assert conn.mavlink20()


def test_param_list_read_set(sim):
    conn = connect(sim.port)
    conn.mav.param_request_list_send(1, 1)
    seen = {}
    deadline = time.monotonic() + 5
    while len(seen) < PARAM_COUNT and time.monotonic() < deadline:
        m = wait(conn, "PARAM_VALUE", 1.0)
        if m is not None:
            assert m.param_count == PARAM_COUNT
            seen[m.param_index] = (m.param_id, m.param_value)
    assert sorted(seen) == list(range(PARAM_COUNT))
    names = {n for n, _ in seen.values()}
    assert {"HOV_RLL_KP", "HOV_PIT_TI", "HOV_YAW_TAU"} <= names
    # read by name and by index agree
    conn.mav.param_request_read_send(1, 1, b"HOV_PIT_KP", -1)
    by_name = wait(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_PIT_KP")
    conn.mav.param_request_read_send(1, 1, b"", by_name.param_index)
    by_index = wait(conn, "PARAM_VALUE", cond=lambda m: m.param_index == by_name.param_index)
    assert by_index.param_id == "HOV_PIT_KP" and by_index.param_value == by_name.param_value
    # set within bounds: echoed; out of bounds: refused, old value echoed
    assert set_param(conn, "HOV_RLL_KP", 45.5).param_value == 45.5
    assert set_param(conn, "HOV_RLL_KP", 2500.0).param_value == 45.5  # bound 0..2000
    assert set_param(conn, "HOV_RLL_KP", float("nan")).param_value == 45.5


def test_streams_arm_setpoint_and_disturbance(sim):
    conn = connect(sim.port)
    for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_PID_TUNING, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET):
        ack = command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 10000)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    q = [math.cos(0.05), math.sin(0.05), 0.0, 0.0]  # roll 0.1 rad
    conn.mav.set_attitude_target_send(0, 1, 1, 0b00000111, q, 0, 0, 0, 0.5)
    target = wait(conn, "ATTITUDE_TARGET", cond=lambda m: abs(m.q[1] - q[1]) < 1e-6)
    assert target is not None
    t_start = target.time_boot_ms
    # After 8 s of vehicle time the default gains hold roll near the set-point.
    att = wait(conn, "ATTITUDE", 10.0, lambda m: m.time_boot_ms > t_start + 8000)
    assert att is not None and abs(att.roll - 0.1) < 0.01  # 10 % of the step: settled
    pid = wait(conn, "PID_TUNING", cond=lambda m: m.axis == 1)
    assert abs(pid.desired - 0.1) < 1e-6
    # The streams are checked: stop them, so the ACKs below do not drown in a 100 Hz flood of vehicle
    # time at --speed max (a loaded run lost all six tries of one ACK in the socket's buffer).
    for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_PID_TUNING, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET):
        assert command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1).result == mavlink.MAV_RESULT_ACCEPTED
    ack = command(conn, 31010, 2, 2.0, 0.5)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.result_param2 == 2  # the axis, to match ACKs
    assert command(conn, 31010, 1, 2.0, 0.5).result == mavlink.MAV_RESULT_ACCEPTED
    assert command(conn, 31010, 7, 2.0, 0.5).result == mavlink.MAV_RESULT_DENIED
    assert command(conn, 31010, 1, float("inf"), 0.5).result == mavlink.MAV_RESULT_DENIED
    assert command(conn, 12345, 1).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_mavtune_sitl_starts_in_under_two_seconds():
    # `mavtune sitl` execs `python -m sitl`: time from launch to the ready line,
    # and a HEARTBEAT on the port it names.
    import subprocess
    import sys

    t0 = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "sitl", "--link", "udpin:127.0.0.1:0", "--no-log", "--speed", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    try:
        line = proc.stdout.readline()  # bounded: the test timeout, and the process exits on error
        elapsed = time.monotonic() - t0
        import json

        ready = json.loads(line)
        assert ready["event"] == "ready"
        assert elapsed < 2.0, elapsed
        connect(int(ready["links"][0].rsplit(":", 1)[1]), timeout=3.0)
    finally:
        proc.terminate()
        assert proc.wait(timeout=10) == 0  # SIGTERM is a clean stop


@pytest.mark.parametrize("speed, duration", [("1", 0.5), ("5", 1.0)])
def test_clock_paces_vehicle_time(speed, duration):
    import json
    import subprocess
    import sys

    run = subprocess.run(
        [sys.executable, "-m", "sitl", "--link", "udpin:127.0.0.1:0", "--no-log", "--speed", speed, "--duration", str(duration)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stderr.strip().splitlines()[-1])
    assert summary["vehicle_time_s"] == duration
    # Paced by the monotonic clock: 5 % covers the scheduler on a busy machine.
    assert summary["real_time_factor"] == pytest.approx(float(speed), rel=0.05)


def test_a_set_point_overtaken_by_a_newer_one_is_dropped(sim):
    """A stamped SET_ATTITUDE_TARGET up to 1 s older than the one in force is a reordered datagram and is dropped
    (the hover's retried level set-point once arrived 50 ms after the step sent behind it); an unstamped one (0) or
    one from a restarted sender (more than 1 s older) is applied."""
    conn = connect(sim.port)
    ack = command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 20000)
    assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED

    def send(stamp_ms: int, roll: float) -> None:
        conn.mav.set_attitude_target_send(stamp_ms, 1, 1, 0b00000111, [math.cos(roll / 2), math.sin(roll / 2), 0, 0],
                                          0, 0, 0, 0.5)

    def roll_target():  # the set-point in force after the last one sent: a command's ACK is the barrier (the
        # SITL handles datagrams and sends frames in order; frames still queued from before it are skipped)
        ack = command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 20000)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        m = wait(conn, "ATTITUDE_TARGET")
        assert m is not None
        return 2 * math.atan2(m.q[1], m.q[0])

    send(50_000, 0.1)
    assert roll_target() == pytest.approx(0.1, abs=1e-6)
    send(49_990, 0.0)  # overtaken: dropped
    assert roll_target() == pytest.approx(0.1, abs=1e-6)
    send(50_010, 0.05)  # newer: applied
    assert roll_target() == pytest.approx(0.05, abs=1e-6)
    send(1_000, 0.02)  # a restarted sender
    assert roll_target() == pytest.approx(0.02, abs=1e-6)
    send(0, 0.0)  # unstamped
    assert roll_target() == pytest.approx(0.0, abs=1e-6)
