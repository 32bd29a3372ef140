"""The SITL serves its on-board log over MAVLink (LOG_REQUEST_LIST / LOG_REQUEST_DATA), tested with raw pymavlink.

The SITL runs as a process on loopback; a plain pymavlink socket (no assistant code)
asks for the list and the bytes, and what arrives is compared byte for byte with the
file the SITL writes (the same bytes, since every byte below a listed size is final).
"""

from __future__ import annotations

import io
import socket
import time
from pathlib import Path

import pytest
from mcap.data_stream import RecordBuilder
from mcap.writer import MCAP0_MAGIC
from mcap.reader import make_reader
from mcap.records import DataEnd, Footer
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.process import SitlProcess

pytestmark = pytest.mark.timeout(120)
DATA_LEN = 90


class Gcs:
    """A minimal pymavlink ground station on a UDP socket."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.addr = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def collect(self, kind: str, wall_s: float, until=None) -> list:
        """Messages of ``kind`` for up to ``wall_s`` s (monotonic), or until ``until(list)`` is true."""
        got = []
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline and not (until and until(got)):
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in self.rx.parse_buffer(data) or ():
                if m.get_type() == kind:
                    got.append(m)
        return got

    def list_logs(self, tries: int = 5) -> list:
        for _ in range(tries):
            self.send(mavlink.MAVLink_log_request_list_message(1, 1, 0, 0xFFFF))
            entries = self.collect("LOG_ENTRY", 1.0, until=lambda g: bool(g))
            if entries:
                return entries
        raise AssertionError("no LOG_ENTRY")

    def read(self, ofs: int, count: int, wall_s: float = 20.0) -> dict[int, bytes]:
        self.send(mavlink.MAVLink_log_request_data_message(1, 1, 1, ofs, count))
        blocks = {}
        for m in self.collect("LOG_DATA", wall_s, until=lambda g: bool(g) and (g[-1].count < DATA_LEN
                                                                          or g[-1].ofs + DATA_LEN >= ofs + count)):
            blocks[m.ofs] = bytes(m.data[: m.count])
        return blocks

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def logged_sitl(tmp_path):
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path), "--seed", "4"]) as sim:
        gcs = Gcs(sim.port)
        gcs.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        gcs.collect("HEARTBEAT", 3.0, until=lambda g: bool(g))  # the udpin link replies to peers it has heard
        yield sim, gcs
        gcs.close()


def test_list_names_one_growing_log_with_its_start_time(logged_sitl):
    sim, gcs = logged_sitl
    first = gcs.list_logs()[-1]
    assert (first.id, first.num_logs, first.last_log_num) == (1, 1, 1)
    assert abs(first.time_utc - time.time()) < 120  # s: the wall clock at the log's start
    time.sleep(0.5)  # 5 vehicle seconds at speed 10
    second = gcs.list_logs()[-1]
    assert second.size > first.size  # the log grows while the vehicle runs, and the list says so


def test_data_are_the_file_bytes_and_a_listed_size_ends_on_a_whole_record(logged_sitl):
    sim, gcs = logged_sitl
    time.sleep(0.3)
    size = gcs.list_logs()[-1].size
    blocks = gcs.read(0, size)
    assert sorted(blocks) == list(range(0, size, DATA_LEN))  # loopback: nothing lost, in 90-byte blocks
    data = b"".join(blocks[k] for k in sorted(blocks))
    assert len(data) == size
    assert Path(sim.log).read_bytes()[:size] == data
    # Every byte below the listed size is a complete record: closed by the spec's DataEnd and Footer
    # (no summary section), mcap's reader reads it to the end.
    builder = RecordBuilder()
    DataEnd(0).write(builder)
    Footer(0, 0, 0).write(builder)
    records = list(make_reader(io.BytesIO(data + builder.end() + MCAP0_MAGIC)).iter_messages())
    assert records and {c.topic for _, c, _ in records} >= {"/pid/roll", "/events"}


def test_a_request_past_the_end_gets_an_empty_block(logged_sitl):
    sim, gcs = logged_sitl
    size = gcs.list_logs()[-1].size
    gcs.send(mavlink.MAVLink_log_request_data_message(1, 1, 1, size + 1000, 90))
    got = gcs.collect("LOG_DATA", 3.0, until=lambda g: bool(g))
    assert got and got[0].count == 0
    gcs.send(mavlink.MAVLink_log_request_data_message(1, 1, 7, 0, 90))  # no log 7
    got = gcs.collect("LOG_DATA", 3.0, until=lambda g: bool(g))
    assert got and got[0].count == 0 and got[0].id == 7


def test_queued_requests_are_all_served_in_order(logged_sitl):
    """A lossy-link client asks for several holes at once: every one is answered."""
    sim, gcs = logged_sitl
    size = gcs.list_logs()[-1].size
    assert size > 10 * DATA_LEN
    holes = [(k * DATA_LEN, DATA_LEN) for k in (1, 3, 4, 7)]
    for ofs, count in holes:
        gcs.send(mavlink.MAVLink_log_request_data_message(1, 1, 1, ofs, count))
    got = gcs.collect("LOG_DATA", 5.0, until=lambda g: len(g) >= len(holes))
    assert [m.ofs for m in got] == [ofs for ofs, _ in holes]
    data = Path(sim.log).read_bytes()
    assert all(bytes(m.data[: m.count]) == data[m.ofs:m.ofs + DATA_LEN] for m in got)


def test_without_a_log_the_list_is_empty(tmp_path):
    with SitlProcess(["--speed", "10", "--no-log"]) as sim:
        gcs = Gcs(sim.port)
        try:
            entries = gcs.list_logs()
        finally:
            gcs.close()
    assert [(e.id, e.num_logs, e.size) for e in entries] == [(0, 0, 0)]  # what ArduPilot answers with no logs


def test_log_requests_are_served_unsigned_when_signing_is_on(tmp_path):
    """Reading the log changes nothing on the vehicle: accepted unsigned, as MAVFTP reads are."""
    key = tmp_path / "key"
    key.write_bytes(bytes(range(32)))
    with SitlProcess(["--speed", "10", "--log-dir", str(tmp_path), "--signing-key", str(key)]) as sim:
        gcs = Gcs(sim.port)
        try:
            entry = gcs.list_logs()[-1]
        finally:
            gcs.close()
    assert entry.num_logs == 1 and entry.size > 0
