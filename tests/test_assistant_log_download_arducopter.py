"""The log download client against the real ArduCopter firmware (SITL build), not only our simulator.

The firmware is found at run time: ``$MAVTUNE_ARDUCOPTER`` (a directory holding its ``start``
script, or the ``arducopter`` binary beside one), else ``<repo>/../shared/peers/arducopter``;
the test skips with the reason when it is absent. ArduCopter answers LOG_REQUEST_LIST with
``num_logs`` 0 before its first arming, logs to DataFlash while armed, and serves the log
once disarmed (it refuses log transfers while armed).
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

from assistant.link import Link
from assistant.log_download import LogClient

REPO = Path(__file__).resolve().parents[1]


def _peer_dir() -> Path | None:
    env = os.environ.get("MAVTUNE_ARDUCOPTER")
    cand = Path(env) if env else REPO.parent / "shared" / "peers" / "arducopter"
    if cand.is_file():
        cand = cand.parent
    return cand if (cand / "start").is_file() and (cand / "arducopter").is_file() else None


PEER = _peer_dir()
pytestmark = [pytest.mark.timeout(240),
              pytest.mark.skipif(PEER is None, reason="ArduCopter SITL not found (set MAVTUNE_ARDUCOPTER or "
                                                      "provide ../shared/peers/arducopter with start + arducopter)")]


def _free_base_port() -> int:
    """A base port whose +0, +2, +3 are free now (TCP on loopback)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base > 60000:
            continue
        try:
            for off in (0, 2, 3):
                with socket.socket() as t:
                    t.bind(("127.0.0.1", base + off))
            return base
        except OSError:
            continue
    raise RuntimeError("no free base port")


def _command(link: Link, command: int, params, timeout: float = 1.0) -> int:
    return link.command_long(command, params, timeout=timeout, retries=10)


def _vehicle_time(link: Link, timeout: float = 10.0) -> float:
    """The vehicle's clock (s since boot), from its next SYSTEM_TIME."""
    with link.subscribe("SYSTEM_TIME") as sub:
        return sub.get(timeout).time_boot_ms / 1000.0


def _wait_vehicle_time(link: Link, t: float, wall_ceiling: float = 60.0) -> None:
    """Wait until the vehicle's clock passes ``t`` s (speed 10: 1/10 of it in wall clock on an idle machine)."""
    deadline = time.monotonic() + wall_ceiling
    while _vehicle_time(link) < t:
        assert time.monotonic() < deadline, f"vehicle time did not reach {t} s within {wall_ceiling} s of wall clock"


def test_download_an_arducopter_dataflash_log(tmp_path):
    from pymavlink import DFReader

    base = _free_base_port()
    proc = subprocess.Popen([str(PEER / "start"), str(tmp_path / "run"), str(base), "10"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        link = None
        deadline = time.monotonic() + 20
        while link is None and time.monotonic() < deadline:
            try:
                link = Link(f"tcp:127.0.0.1:{base}", lost_after=10).open()
            except Exception:  # noqa: BLE001 - the firmware's listener is not up yet: try again
                time.sleep(0.2)
        assert link is not None, "could not connect to the firmware"
        try:
            link.wait_vehicle(20.0)
            client = LogClient(link, reply_timeout=1.0)
            assert client.list_logs() == []  # num_logs 0 before the first arming
            m = link.mavlink
            _command(link, m.MAV_CMD_SET_MESSAGE_INTERVAL, [m.MAVLINK_MSG_ID_SYSTEM_TIME, 100_000])  # 10 Hz of vehicle time
            _wait_vehicle_time(link, 60.0)  # EKF and GPS ready
            _command(link, m.MAV_CMD_DO_SET_MODE, [1, 4])  # custom mode GUIDED
            _command(link, m.MAV_CMD_COMPONENT_ARM_DISARM, [1, 21196])  # forced: logging starts at arming
            _wait_vehicle_time(link, _vehicle_time(link) + 20.0)  # armed on the ground
            _command(link, m.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196])
            _wait_vehicle_time(link, _vehicle_time(link) + 10.0)  # the logger closes the file
            entries = client.list_logs()
            assert entries and entries[-1].size > 10_000, entries
            t0 = time.monotonic()
            stats = client.download(entries[-1], tmp_path / "copter.bin", timeout=150)
            wall = time.monotonic() - t0
        finally:
            link.close()
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    data = (tmp_path / "copter.bin").read_bytes()
    assert len(data) == entries[-1].size
    # the firmware's own file of that log number, byte for byte
    on_disk = tmp_path / "run" / "logs" / f"{entries[-1].id:08d}.BIN"
    assert on_disk.read_bytes()[: len(data)] == data, sorted(p.name for p in on_disk.parent.glob("*.BIN"))
    log = DFReader.DFReader_binary(str(tmp_path / "copter.bin"))
    kinds = set()
    while (msg := log.recv_msg()) is not None and len(kinds) < 400:
        kinds.add(msg.get_type())
    assert {"ATT", "PARM"} <= kinds
    print(f"ArduCopter log {len(data)} bytes in {wall:.2f} s wall ({len(data) / wall / 1000:.0f} kB/s), "
          f"{stats.rounds} rounds, {stats.requests} requests")
