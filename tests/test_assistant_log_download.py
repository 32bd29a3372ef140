"""The assistant's log download (assistant/log_download.py) and the link's reply/telemetry queues.

Against the SITL process over UDP on loopback, directly or through the seeded fault
proxy (testkit/faultproxy.py). What arrives is compared byte for byte with the file the
SITL writes: every byte below a listed size is final.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from assistant.link import BACKLOG_BYTES, Link, split_frames
from assistant.log_download import LogClient, McapWindows
from assistant.params import ParamClient
from assistant.vehicles.hover.steptest import StepTester
from assistant.telemetry import Telemetry
from identification import read_log
from sitl.process import SitlProcess
from testkit.faultproxy import FaultProxy

pytestmark = pytest.mark.timeout(180)


def _link(url: str) -> Link:
    link = Link(url, lost_after=10).open()
    link.wait_vehicle(10.0)
    return link


def _attitude_times(link: Link, n: int, *, wall_s: float = 60.0) -> list:
    """The next ``n`` ATTITUDE messages (a wall-clock ceiling only bounds a hang)."""
    got = []
    deadline = time.monotonic() + wall_s
    with link.subscribe("ATTITUDE") as sub:
        while len(got) < n:
            assert time.monotonic() < deadline, f"{len(got)} of {n} ATTITUDE in {wall_s:g} s"
            got.append(sub.get(deadline - time.monotonic()))
    return got


def _wait_vehicle_s(link: Link, seconds: float, *, wall_s: float = 60.0) -> None:
    """Return once ``seconds`` of vehicle time (ATTITUDE ``time_boot_ms``) have passed from now."""
    deadline = time.monotonic() + wall_s
    with link.subscribe("ATTITUDE") as sub:
        t0 = sub.get(wall_s).time_boot_ms
        while sub.get(max(0.0, deadline - time.monotonic())).time_boot_ms - t0 < 1000 * seconds:
            pass


def _stream_attitude(link: Link, period_s: float) -> None:
    m = link.mavlink
    link.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, [m.MAVLINK_MSG_ID_ATTITUDE, period_s * 1e6], timeout=1.0)


@pytest.mark.parametrize("faults, seed, window", [
    ({}, 1, None),
    ({"loss": 0.2, "delay": 0.05, "jitter": 0.02}, 2, None),
    ({"loss": 0.2, "duplicate": 0.2, "reorder": 0.2, "reorder_delay": 0.03}, 3, None),
    ({}, 4, 4500),  # in pieces of 50 LOG_DATA, one at a time (as PX4 is asked)
    ({"loss": 0.2, "delay": 0.05, "jitter": 0.02}, 5, 4500),
])
def test_download_is_the_vehicle_file_byte_for_byte(tmp_path, faults, seed, window):
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path / "sitl")]) as sim:
        with FaultProxy(("127.0.0.1", sim.port), seed=seed, lifetime=150, **faults) as proxy:
            link = _link(proxy.client_url)
            try:
                client = LogClient(link) if window is None else LogClient(link, depth=1, window=window)
                deadline = time.monotonic() + 60.0
                while True:  # ~10 vehicle seconds of log (disarmed: ~25 kB), however slow the machine
                    (entry,) = client.list_logs()
                    if entry.size >= 20_000 or time.monotonic() > deadline:
                        break
                stats = client.download(entry, tmp_path / "dl.mcap", timeout=120)
            finally:
                link.close()
            counters = proxy.counters()
    data = (tmp_path / "dl.mcap").read_bytes()
    assert len(data) == entry.size > 10_000  # over 100 LOG_DATA blocks
    assert Path(sim.log).read_bytes()[: entry.size] == data
    pieces = 1 if window is None else -(-entry.size // window)
    if faults.get("loss"):
        assert counters["down"]["dropped_loss"] > 0 and stats.rounds > pieces  # holes were asked for again
    else:
        assert stats.rounds == pieces  # a round per piece: each ends when its piece is whole, not on a timeout


def test_a_window_of_the_growing_log_reads_as_mcap_with_every_control_step(tmp_path):
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path / "sitl")]) as sim:
        link = _link(f"udpout:127.0.0.1:{sim.port}")
        try:
            windows = McapWindows(LogClient(link), tmp_path, "w")
            assert windows.probe()
            _stream_attitude(link, 0.1)
            _wait_vehicle_s(link, 1.0)  # the window does not start in the log's first chunk
            w0 = time.monotonic()
            start = windows.mark()
            _wait_vehicle_s(link, 5.0)
            end = windows.mark()
            wall = time.monotonic() - w0
            path = windows.fetch(start, end)
        finally:
            link.close()
    data = read_log(path)
    assert set(data) == {"roll", "pitch", "yaw"}
    t = data["roll"].t
    # every 0.01 s step from the mark on, nothing before it (the first chunk holds no /pid data).
    # Between the marks the vehicle ran at least the 5 s its ATTITUDE showed (an ATTITUDE is never
    # newer than the vehicle; 0.05 s: a few steps). No upper bound from the wall clock: a SITL that
    # fell behind catches up faster than 10x. The window starts after the first 1 s waited.
    assert t[-1] - t[0] >= 5.0 - 0.05, (t[-1] - t[0], wall)
    assert t[0] >= 1.0 - 0.05, t[0]
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-6)
    assert windows.downloads[0]["bytes"] < Path(sim.log).stat().st_size  # only the window was fetched


def test_a_vehicle_without_a_log_falls_back_to_telemetry_and_says_so(tmp_path):
    phases = []
    with SitlProcess(["--speed", "10", "--no-log"]) as sim:
        link = _link(f"udpout:127.0.0.1:{sim.port}")
        try:
            tel = Telemetry(link)
            tester = StepTester(link, tel, log_dir=tmp_path, on_phase=phases.append)
            assert tester.prepare(100.0) == "telemetry"
            with link.subscribe("PID_TUNING") as sub:  # the 100 Hz streams of the fallback flow
                sub.get(2.0)
        finally:
            link.close()
    assert "no on-board log" in tester.source_reason
    assert any("data source: telemetry" in p for p in phases)


def test_a_vehicle_with_a_log_gets_supervision_telemetry_only(tmp_path):
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path / "sitl")]) as sim:
        link = _link(f"udpout:127.0.0.1:{sim.port}")
        try:
            tel = Telemetry(link)
            tester = StepTester(link, tel, log_dir=tmp_path)
            assert tester.prepare(100.0) == "log"
            with link.subscribe("PID_TUNING") as pid:
                got = _attitude_times(link, 200)  # 10 vehicle seconds at 20 Hz
                pid_tuning = pid.drain()
        finally:
            link.close()
    att = [m.time_boot_ms for m in got]
    assert not pid_tuning
    assert np.median(np.diff(att)) == 50  # ms: 20 Hz in vehicle time


def test_replies_get_through_a_telemetry_flood_that_outruns_the_reader(tmp_path):
    """SITL at --speed max streaming 100 Hz (vehicle) ATTITUDE + PID_TUNING + ATTITUDE_TARGET, and a
    listener that costs 0.5 ms a PID_TUNING: the reader falls behind by far more than its backlog bound,
    sheds telemetry, and every PARAM_VALUE still comes back within its 1 s wait."""
    with SitlProcess(["--speed", "max", "--no-log"]) as sim:
        link = _link(f"udpout:127.0.0.1:{sim.port}")
        try:
            link.add_listener(lambda msg: time.sleep(0.0005) if msg.get_type() == "PID_TUNING" else None)
            m = link.mavlink
            for msg_id in (m.MAVLINK_MSG_ID_ATTITUDE, m.MAVLINK_MSG_ID_PID_TUNING, m.MAVLINK_MSG_ID_ATTITUDE_TARGET):
                link.command_long(m.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 10_000], timeout=1.0)
            deadline = time.monotonic() + 30.0
            while link.stats["backlogs"] == 0 and time.monotonic() < deadline:  # the flood is on
                time.sleep(0.05)
            params = ParamClient(link)
            t0 = time.monotonic()
            values = [params.get("HOV_RLL_KP") for _ in range(20)]
            wall = time.monotonic() - t0
        finally:
            link.close()
    assert values == [30.0] * 20
    assert link.stats["backlogs"] > 0 and link.stats["telemetry_shed"] > 0, link.stats
    assert wall < 20.0  # 20 reads, each answered within its first 1 s wait


def test_split_frames_reads_v1_v2_and_signed_frames():
    from pymavlink.dialects.v20 import ardupilotmega as m

    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    a = m.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)
    b = m.MAVLink_command_ack_message(511, 0).pack(mav)
    signer = m.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    c = m.MAVLink_param_value_message(b"HOV_RLL_KP", 30.0, 9, 24, 0).pack(signer)
    assert [i for i, _ in split_frames(a + b + c)] == [30, 77, 22]
    assert b"".join(f for _, f in split_frames(a + b + c)) == a + b + c
    assert split_frames(a[:-1]) is None and split_frames(b"junk") is None
    assert BACKLOG_BYTES > 1400  # more than one datagram of the SITL
