"""The fault-injecting proxy itself, with plain UDP sockets on loopback (no SITL).

Statistical checks use the binomial law: for n datagrams and probability p the
count has standard deviation sqrt(n p (1 - p)); tolerances are 4 sigma (a false
failure about once in 16 000 runs for a given seed, and the seeds are fixed).
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from numpy.testing import assert_allclose

from testkit.faultproxy import LOOPBACK, FaultConfig, FaultProxy, mavlink_msgid

pytestmark = pytest.mark.timeout(60)

_HEADER = struct.Struct("<Id")  # sequence number, send time (monotonic s)


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind((LOOPBACK, 0))
    return s


@pytest.fixture
def ends():
    """A client socket and a vehicle socket (a plain UDP 'server' on a port chosen by the OS)."""
    client, vehicle = _socket(), _socket()
    yield client, vehicle
    client.close()
    vehicle.close()


def _send(sock, addr, n, *, start=0, pace_every=20, pace_s=0.002, spacing_s=0.0, size=32):
    """Send n datagrams numbered from `start`; paced so that no socket buffer on the way overflows."""
    pad = bytes(size - _HEADER.size)
    for i in range(start, start + n):
        sock.sendto(_HEADER.pack(i, time.monotonic()) + pad, addr)
        if spacing_s:
            time.sleep(spacing_s)
        elif (i + 1) % pace_every == 0:
            time.sleep(pace_s)


class _Collector:
    """Reads a socket in a thread while the test sends, so that its buffer never overflows."""

    def __init__(self, sock, limit_s=10.0):
        self.sock, self.items = sock, []
        self._stop = threading.Event()
        self._deadline = time.monotonic() + limit_s
        sock.settimeout(0.02)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set() and time.monotonic() < self._deadline:
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            self.items.append((data, time.monotonic()))

    def wait(self, expect=None, quiet_s=0.3):
        """Stop once `expect` datagrams arrived, or nothing more came for `quiet_s`; return them."""
        last, count = time.monotonic(), len(self.items)
        while time.monotonic() < self._deadline and (expect is None or len(self.items) < expect):
            time.sleep(0.01)
            if len(self.items) != count:
                last, count = time.monotonic(), len(self.items)
            elif time.monotonic() - last >= quiet_s:
                break
        self._stop.set()
        self._thread.join(1.0)
        return list(self.items)


def _receive(sock, *, expect=None, quiet_s=0.3, limit_s=10.0):
    """Datagrams as (payload, arrival time) already sent to `sock` (small counts only)."""
    return _Collector(sock, limit_s).wait(expect, quiet_s)


def _wait_for(condition, wall_s=10.0):
    """Poll ``condition`` until true; the wall-clock ceiling only bounds a hang."""
    deadline = time.monotonic() + wall_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met within %g s" % wall_s
        time.sleep(0.01)


def _seqs(received):
    return [_HEADER.unpack_from(d)[0] for d, _ in received]


def _within_binomial(count, n, p, sigmas=4.0):
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= sigmas * sd


@pytest.mark.parametrize("loss, seed", [(0.05, 1), (0.2, 2), (0.2, 3), (0.5, 4)])
def test_loss_rate_is_binomial(ends, loss, seed):
    client, vehicle = ends
    n = 3000
    with FaultProxy(vehicle.getsockname(), seed=seed, loss=loss, lifetime=30) as proxy:
        collector = _Collector(vehicle)
        _send(client, (LOOPBACK, proxy.client_port), n)
        got = collector.wait(expect=n)
        c = proxy.counters()["up"]
    assert c["received"] == n, "the kernel dropped datagrams: the test's pacing is wrong, not the proxy"
    assert c["dropped_loss"] + c["forwarded"] == n
    assert len(got) == c["forwarded"]
    assert _within_binomial(c["dropped_loss"], n, loss), (c["dropped_loss"], n * loss)


def test_same_seed_same_losses_other_seed_other_losses(ends):
    client, vehicle = ends
    patterns = []
    for seed in (7, 7, 8):
        with FaultProxy(vehicle.getsockname(), seed=seed, loss=0.3, lifetime=30) as proxy:
            collector = _Collector(vehicle)
            _send(client, (LOOPBACK, proxy.client_port), 500)
            patterns.append(set(_seqs(collector.wait(expect=500))))
    assert patterns[0] == patterns[1]
    assert patterns[0] != patterns[2]


def test_fixed_delay_is_applied_one_way(ends):
    client, vehicle = ends
    delay = 0.1
    with FaultProxy(vehicle.getsockname(), seed=0, lifetime=30) as proxy:
        proxy.set(delay=delay, direction="up")
        assert proxy.config("down").delay == 0.0
        collector = _Collector(vehicle)
        _send(client, (LOOPBACK, proxy.client_port), 50, spacing_s=0.005)
        got = collector.wait(expect=50)
    lat = np.array([arr - _HEADER.unpack_from(d)[1] for d, arr in got])
    assert len(lat) == 50
    assert lat.min() >= delay  # never early
    # Late by at most the scheduling granularity of a loaded 2-core machine: 30 ms.
    assert np.median(lat) <= delay + 0.03


def test_jitter_spreads_delays_uniformly(ends):
    client, vehicle = ends
    delay, jitter, n = 0.06, 0.04, 300
    with FaultProxy(vehicle.getsockname(), seed=5, delay=delay, jitter=jitter, lifetime=30) as proxy:
        collector = _Collector(vehicle)
        _send(client, (LOOPBACK, proxy.client_port), n, spacing_s=0.002)
        got = collector.wait(expect=n)
    lat = np.array([arr - _HEADER.unpack_from(d)[1] for d, arr in got])
    assert len(lat) == n
    assert lat.min() >= delay - jitter
    assert lat.max() <= delay + jitter + 0.03  # + scheduling granularity
    # Uniform on [delay - jitter, delay + jitter]: mean = delay, sd = jitter / sqrt(3);
    # sample sd of 300 draws is within ~3 % (1 sigma), scheduling noise adds a few ms: 20 %.
    assert_allclose(np.std(lat), jitter / math.sqrt(3), rtol=0.2)
    assert_allclose(np.mean(lat), delay, atol=0.01)


def test_reordering_happens_and_is_counted(ends):
    client, vehicle = ends
    n = 400
    with FaultProxy(vehicle.getsockname(), seed=11, reorder=0.2, reorder_delay=0.05, lifetime=30) as proxy:
        collector = _Collector(vehicle)
        _send(client, (LOOPBACK, proxy.client_port), n, spacing_s=0.001)
        c = proxy.counters()["up"]
        # A trailer sent without faults overtakes datagrams held at the very end.
        proxy.set(reorder=0.0)
        _send(client, (LOOPBACK, proxy.client_port), 20, start=n, spacing_s=0.001)
        got = collector.wait(expect=n + 20)
    seqs = _seqs(got)
    assert sorted(seqs) == list(range(n + 20))  # nothing lost, only reordered
    # A held datagram is overtaken by the next one sent (1 ms later << 50 ms hold):
    # each held one arrives after a higher number.
    late = sum(1 for i, s in enumerate(seqs) if i and s < max(seqs[:i]))
    assert late == c["reordered"]
    assert _within_binomial(c["reordered"], n, 0.2)


@pytest.mark.parametrize("p", [0.1, 0.3])
def test_duplicates_are_delivered_and_counted(ends, p):
    client, vehicle = ends
    n = 2000
    with FaultProxy(vehicle.getsockname(), seed=13, duplicate=p, lifetime=30) as proxy:
        collector = _Collector(vehicle)
        _send(client, (LOOPBACK, proxy.client_port), n)
        got = collector.wait()
        c = proxy.counters()["up"]
    seqs = _seqs(got)
    assert len(seqs) == n + c["duplicated"] == c["forwarded"]
    assert len(seqs) - len(set(seqs)) == c["duplicated"]
    assert _within_binomial(c["duplicated"], n, p)


@pytest.mark.parametrize("nbits", [1, 3])
def test_corruption_flips_exactly_the_given_bits(ends, nbits):
    client, vehicle = ends
    n = 300
    with FaultProxy(vehicle.getsockname(), seed=17, corrupt=0.5, corrupt_bits=nbits, lifetime=30) as proxy:
        sent = [bytes([i % 256]) * 40 for i in range(n)]
        collector = _Collector(vehicle)
        for i, payload in enumerate(sent):
            client.sendto(payload, (LOOPBACK, proxy.client_port))
            if i % 20 == 19:
                time.sleep(0.002)
        got = [d for d, _ in collector.wait(expect=n)]
        c = proxy.counters()["up"]
    assert len(got) == n  # no delay: order is kept, so datagram i is sent[i]
    distances = [sum(bin(a ^ b).count("1") for a, b in zip(s, g)) for s, g in zip(sent, got)]
    assert set(distances) == {0, nbits}
    assert sum(d == nbits for d in distances) == c["corrupted"]
    assert _within_binomial(c["corrupted"], n, 0.5)


def test_cut_drops_everything_until_restored(ends):
    client, vehicle = ends
    with FaultProxy(vehicle.getsockname(), seed=0, lifetime=30) as proxy:
        addr = (LOOPBACK, proxy.client_port)
        proxy.cut()
        assert proxy.is_cut
        _send(client, addr, 100)
        assert _receive(vehicle, quiet_s=0.3) == []
        assert proxy.counters()["up"]["dropped_cut"] == 100
        proxy.restore()
        _send(client, addr, 100)
        assert len(_receive(vehicle, expect=100)) == 100
        assert proxy.counters()["cuts"] == 1


def test_timed_cut_ends_by_itself(ends):
    client, vehicle = ends
    with FaultProxy(vehicle.getsockname(), seed=0, lifetime=30) as proxy:
        addr = (LOOPBACK, proxy.client_port)
        # 1 s: sending 10 datagrams takes microseconds, so a busy scheduler still sends them inside the cut
        t0 = time.monotonic()
        proxy.cut(1.0)
        _send(client, addr, 10)
        _wait_for(lambda: proxy.counters()["up"]["dropped_cut"] == 10)
        _wait_for(lambda: not proxy.is_cut)
        assert time.monotonic() - t0 >= 1.0  # it ended by itself, not before its time
        _send(client, addr, 10)
        assert len(_receive(vehicle, expect=10)) == 10
    assert proxy.counters()["up"]["dropped_cut"] == 10


def test_cut_drops_datagrams_already_in_flight(ends):
    client, vehicle = ends
    # 1 s of delay: the 20 sends and the cut are done long before the first one is due
    with FaultProxy(vehicle.getsockname(), seed=0, delay=1.0, lifetime=30) as proxy:
        _send(client, (LOOPBACK, proxy.client_port), 20)
        proxy.cut()
        _wait_for(lambda: proxy.counters()["up"]["dropped_cut"] == 20)  # every one fell due inside the cut
        proxy.restore()
        assert _receive(vehicle, quiet_s=0.3) == []
        c = proxy.counters()["up"]
    assert c["dropped_cut"] == 20 and c["forwarded"] == 0


def test_both_directions_with_a_learned_vehicle(ends):
    """vehicle=None: the vehicle speaks first (like a SITL with a udpout link)."""
    client, vehicle = ends
    with FaultProxy(None, seed=0, lifetime=30) as proxy:
        vehicle.sendto(b"heartbeat-before-any-client", (LOOPBACK, proxy.vehicle_port))
        time.sleep(0.1)
        assert proxy.counters()["down"]["dropped_no_peer"] == 1
        client.sendto(b"hello", (LOOPBACK, proxy.client_port))
        assert [d for d, _ in _receive(vehicle, expect=1)] == [b"hello"]
        vehicle.sendto(b"reply", (LOOPBACK, proxy.vehicle_port))
        assert [d for d, _ in _receive(client, expect=1)] == [b"reply"]
        c = proxy.counters()
    assert c["up"]["forwarded"] == 1 and c["down"]["forwarded"] == 1


def test_lifetime_bounds_the_thread():
    proxy = FaultProxy(None, lifetime=0.2)
    deadline = time.monotonic() + 3.0
    while proxy.running and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not proxy.running
    proxy.close()
    proxy.close()  # idempotent


def test_close_releases_the_ports():
    with FaultProxy(None, lifetime=10) as proxy:
        port = proxy.client_port
        assert proxy.running
    assert not proxy.running
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, port))  # would raise EADDRINUSE if the proxy still held it


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"loss": 1.5}, "loss"),
        ({"loss": -0.1}, "loss"),
        ({"duplicate": float("nan")}, "duplicate"),
        ({"delay": -1.0}, "delay"),
        ({"jitter": float("inf")}, "jitter"),
        ({"corrupt_bits": 0}, "corrupt_bits"),
        ({"reorder": "0.2"}, "reorder"),
    ],
)
def test_bad_fault_values_name_the_argument(kwargs, word):
    with pytest.raises(ValueError, match=word):
        FaultConfig(**kwargs)


def test_bad_proxy_arguments_name_the_argument():
    with pytest.raises(ValueError, match="vehicle"):
        FaultProxy(("10.0.0.1", 14550), start=False)
    with pytest.raises(ValueError, match="lifetime"):
        FaultProxy(None, lifetime=0, start=False)
    with FaultProxy(None, lifetime=5) as proxy:
        with pytest.raises(ValueError, match="direction"):
            proxy.set(direction="sideways", loss=0.1)
        with pytest.raises(ValueError, match="duration"):
            proxy.cut(-1)
        with pytest.raises(ValueError, match="loss"):
            proxy.set(loss=2.0)


def test_cut_when_starts_at_the_nth_matching_datagram(ends):
    client, vehicle = ends
    with FaultProxy(vehicle.getsockname(), seed=0, lifetime=30) as proxy:
        # Cut for good (restored below): however the scheduler spaces the sends, none after SET2 passes.
        started = proxy.cut_when(lambda p: p.startswith(b"SET"), after=3, duration=None)
        collector = _Collector(vehicle)
        for i in range(6):
            client.sendto(b"SET%d" % i, (LOOPBACK, proxy.client_port))
            client.sendto(b"other%d" % i, (LOOPBACK, proxy.client_port))
            if i < 2:  # a cut drops what is still in flight too: let these arrive before SET2 is sent
                _wait_for(lambda i=i: len(collector.items) == 2 * (i + 1))
        assert started.wait(5.0)
        _wait_for(lambda: proxy.counters()["up"]["received"] == 12)
        got = [d for d, _ in collector.wait(quiet_s=0.2)]
        proxy.restore()
        client.sendto(b"after", (LOOPBACK, proxy.client_port))
        assert [d for d, _ in _receive(vehicle, expect=1)] == [b"after"]
    # SET0, SET1 pass with their 'other's; from SET2 on everything is dropped until the restore.
    assert got == [b"SET0", b"other0", b"SET1", b"other1"]


def test_mavlink_msgid_reads_v1_and_v2_headers():
    from pymavlink.dialects.v20 import ardupilotmega as m

    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    frame = m.MAVLink_param_set_message(1, 1, b"HOV_RLL_KP", 1.0, 9).pack(mav)
    assert mavlink_msgid(frame) == 23
    frame = m.MAVLink_command_long_message(1, 1, 31010, 0, 1, 2, 3, 0, 0, 0, 0).pack(mav)
    assert mavlink_msgid(frame) == 76
    assert mavlink_msgid(bytes([0xFE, 0, 0, 1, 1, 0])) == 0
    assert mavlink_msgid(b"junk") is None


def test_mavlink_msgids_reads_every_frame_of_a_datagram():
    from pymavlink.dialects.v20 import ardupilotmega as m

    from testkit.faultproxy import mavlink_msgids

    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    att = m.MAVLink_attitude_message(1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav)
    pv = m.MAVLink_param_value_message(b"HOV_RLL_KP", 30.0, 9, 24, 0).pack(mav)
    assert mavlink_msgids(att + pv) == [30, 22]  # PARAM_VALUE behind an ATTITUDE in one datagram
    assert mavlink_msgids(pv) == [22]
    assert mavlink_msgids(b"junk") == []


def test_late_msgid_delays_only_the_datagrams_that_carry_it(ends):
    """PARAM_VALUE (22) echoes 0.3 s late, everything else on time."""
    from pymavlink.dialects.v20 import ardupilotmega as m

    client, vehicle = ends
    mav = m.MAVLink(None, srcSystem=1, srcComponent=1)
    pv = m.MAVLink_param_value_message(b"HOV_RLL_KP", 30.0, 9, 24, 0).pack(mav)
    hb = m.MAVLink_heartbeat_message(2, 0, 0, 0, 0, 3).pack(mav)
    late = 0.3
    with FaultProxy(vehicle.getsockname(), seed=0, lifetime=30, late_msgid=22, late_delay=late) as proxy:
        client.sendto(b"hello", (LOOPBACK, proxy.client_port))  # the client speaks first
        assert _receive(vehicle, expect=1)
        t0 = time.monotonic()
        for payload in (pv, hb):
            vehicle.sendto(payload, (LOOPBACK, proxy.vehicle_port))
        got = _receive(client, expect=2, quiet_s=1.0)
        c = proxy.counters()["down"]
    assert [d for d, _ in got] == [hb, pv]  # the heartbeat overtakes the late echo
    arrival = {d: t - t0 for d, t in got}
    assert arrival[hb] < 0.1  # on time, within the scheduling granularity of a busy machine
    assert late <= arrival[pv] <= late + 0.1
    assert c["late"] == 1
