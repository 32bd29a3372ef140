"""MAVLink 2 signing on the SITL: unsigned, wrongly signed and replayed state-changing messages are refused.

Each refusal must be observable: the parameter keeps its value, no echo comes
back, and the SITL counts it (``refused_unsigned`` in its final JSON summary).
The assistant's link signs with the same key and can set parameters.
"""

from __future__ import annotations

import secrets

import pytest

from sitl.process import SitlProcess
from testkit.fuzz import RawGcs, stopped_summary

pytestmark = pytest.mark.timeout(60)
NAME = "HOV_RLL_KP"


@pytest.fixture
def key_file(tmp_path):
    key = secrets.token_bytes(32)
    path = tmp_path / "signing.key"
    path.write_text(key.hex() + "\n")
    return key, path


@pytest.fixture
def signed_sitl(key_file):
    key, path = key_file
    with SitlProcess(["--speed", "1", "--no-log", "--signing-key", str(path)]) as sim:
        yield sim, key


def test_signed_set_is_accepted(signed_sitl):
    """Positive control: with the key, a PARAM_SET works and the reply is verified."""
    sim, key = signed_sitl
    with RawGcs(sim.port, key=key) as gcs:
        assert gcs.set_param(NAME, 41.0) == 41.0
        assert gcs.read_param(NAME) == 41.0


@pytest.mark.parametrize("signer", ["unsigned", "wrong_key"])
def test_unsigned_or_wrongly_signed_set_is_refused(signed_sitl, signer):
    sim, key = signed_sitl
    other = None if signer == "unsigned" else secrets.token_bytes(32)
    with RawGcs(sim.port, key=key) as good, RawGcs(sim.port, key=other) as bad:
        old = good.read_param(NAME)
        assert bad.set_param(NAME, old + 7.0, timeout=0.5) is None, "a refused set must not be echoed"
        assert good.read_param(NAME) == old


def test_unsigned_arm_is_refused(signed_sitl):
    sim, key = signed_sitl
    with RawGcs(sim.port) as bad, RawGcs(sim.port, key=key) as good:
        m = bad.m
        bad.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        ack = bad.recv_until(lambda x: x.get_type() == "COMMAND_ACK", 0.5)
        assert ack is None
        assert good.read_param(NAME) is not None  # makes `good` a peer the SITL sends to
        good.drain()
        hb = good.heartbeat()
        assert hb is not None and not (hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)


def test_replay_from_the_same_peer_is_refused(signed_sitl):
    sim, key = signed_sitl
    with RawGcs(sim.port, key=key) as gcs:
        m = gcs.m
        old = gcs.read_param(NAME)
        captured = gcs.send(m.MAVLink_param_set_message(1, 1, NAME.encode(), 43.0, m.MAV_PARAM_TYPE_REAL32))
        assert gcs.recv_until(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == NAME, 0.5).param_value == 43.0
        assert gcs.set_param(NAME, old) == old
        gcs.send_raw(captured)  # an eavesdropper's copy, sent again from the same address
        assert gcs.recv_until(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == NAME, 0.5) is None
        assert gcs.read_param(NAME) == old


REPLAY_BUG = (
    "sitl/links.py makes a new parser (fresh signing stream table) per source address, and pymavlink accepts "
    "a new stream's timestamp up to 60 s old: a captured signed PARAM_SET replayed from another UDP port is applied"
)


def test_replay_from_another_address_is_refused(signed_sitl):
    sim, key = signed_sitl
    with RawGcs(sim.port, key=key) as gcs, RawGcs(sim.port) as attacker:
        m = gcs.m
        old = gcs.read_param(NAME)
        captured = gcs.frame(m.MAVLink_param_set_message(1, 1, NAME.encode(), 44.0, m.MAV_PARAM_TYPE_REAL32))
        gcs.send_raw(captured)
        assert gcs.recv_until(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == NAME, 0.5).param_value == 44.0
        assert gcs.set_param(NAME, old) == old
        attacker.send_raw(captured)
        attacker.recv_until(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == NAME, 0.5)
        assert gcs.read_param(NAME) == old, "the replayed set was applied"


def test_refusals_are_counted(key_file):
    """The SITL's final summary counts every refused frame: 5 unsigned + 3 wrongly signed + 1 replay."""
    key, path = key_file
    with SitlProcess(["--speed", "1", "--no-log", "--signing-key", str(path)]) as sim:
        with RawGcs(sim.port, key=key) as good, RawGcs(sim.port) as unsigned, \
                RawGcs(sim.port, key=secrets.token_bytes(32)) as wrong:
            m = good.m
            for i in range(5):
                unsigned.set_param(NAME, 50.0 + i, timeout=0.1)
            for i in range(3):
                wrong.set_param(NAME, 60.0 + i, timeout=0.1)
            captured = good.send(m.MAVLink_param_set_message(1, 1, NAME.encode(), 45.0, m.MAV_PARAM_TYPE_REAL32))
            good.recv_until(lambda x: x.get_type() == "PARAM_VALUE" and x.param_id == NAME, 0.5)
            good.send_raw(captured)
            assert good.read_param(NAME) == 45.0  # read-only requests pass unsigned or signed
        assert sim.stop() == 0
    assert stopped_summary(sim)["refused_unsigned"] == 9


def test_assistant_link_signs_with_the_same_key(signed_sitl):
    from assistant.link import Link
    from assistant.params import ParamClient, ParamTimeoutError

    sim, key = signed_sitl
    url = f"udpout:127.0.0.1:{sim.port}"
    with Link(url, signing_key=key) as link:
        link.wait_vehicle(timeout=5.0)
        client = ParamClient(link, timeout=0.3, retries=3)
        assert client.set(NAME, 47.5) == 47.5
        assert client.get(NAME) == 47.5
        assert link.stats["bad_signature"] == 0
    # Without the key the same request is refused (observable as a timeout naming the parameter).
    with Link(url) as link:
        link.wait_vehicle(timeout=5.0)
        with pytest.raises(ParamTimeoutError, match=NAME):
            ParamClient(link, timeout=0.2, retries=2).set(NAME, 12.0)
    with RawGcs(sim.port) as gcs:
        assert gcs.read_param(NAME) == 47.5


PEER_EVICTION_BUG = (
    "sitl/links.py UdpIn keeps at most 16 peers and evicts the oldest even while it is active: 16 datagrams "
    "from 16 other ports (no key needed) cut the active ground station off its telemetry (fix idea: evict only "
    "peers silent for a few seconds, else ignore the newcomer)"
)


def test_a_flood_of_new_peers_does_not_evict_the_active_ground_station():
    import socket
    import time

    with SitlProcess(["--speed", "1", "--no-log"]) as sim:
        with RawGcs(sim.port) as gcs:
            assert gcs.read_param(NAME) is not None  # the GCS is a peer, and the first one
            others = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(16)]
            try:
                for s in others:
                    s.bind(("127.0.0.1", 0))
                    s.sendto(b"\x00", ("127.0.0.1", sim.port))  # one junk byte each: a new peer
                time.sleep(0.3)
                gcs.drain()
                # The GCS spoke 0.3 s ago and is still listening: it must keep its 1 Hz heartbeat.
                assert gcs.heartbeat(timeout=2.5) is not None, "the SITL stopped sending to the active GCS"
            finally:
                for s in others:
                    s.close()


def test_a_forged_future_timestamp_does_not_lock_out_the_ground_station(signed_sitl):
    """A badly signed frame must not move the replay window (pymavlink itself records the timestamp first)."""
    sim, key = signed_sitl
    with RawGcs(sim.port, key=key) as gcs, RawGcs(sim.port) as attacker:
        m = gcs.m
        assert gcs.read_param(NAME) is not None
        frame = bytearray(gcs.frame(m.MAVLink_param_set_message(1, 1, NAME.encode(), 99.0, m.MAV_PARAM_TYPE_REAL32)))
        frame[-12:-6] = (2**48 - 1).to_bytes(6, "little")  # same stream (link 1, 255, 190), far future, signature now wrong
        attacker.send_raw(bytes(frame))
        assert gcs.read_param(NAME) != 99.0
        assert gcs.set_param(NAME, 48.5) == 48.5, "the ground station's next signed set was refused"
