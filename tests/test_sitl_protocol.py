"""Protocol edge cases, transports, signing and robustness of the SITL process (real UDP/TCP on loopback)."""

from __future__ import annotations

import json
import os
import random
import socket
import struct
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from sitl.process import SitlProcess  # noqa: E402
from test_sitl_mavlink import command, connect, mavlink, set_param, wait  # noqa: E402


def summary(sim) -> dict:
    """The JSON summary line the SITL writes on stderr when it stops."""
    lines = [line for line in sim.stderr_text.splitlines() if line.startswith('{"event": "stopped"')]
    assert lines, sim.stderr_text[-1000:]
    return json.loads(lines[-1])


@pytest.fixture()
def sim():
    with SitlProcess(["--speed", "max", "--no-log"]) as s:
        yield s


@pytest.mark.parametrize(
    "name, value, expected",
    [
        ("HOV_RLL_KP", 0.0, 0.0),  # lower bound is inclusive
        ("HOV_RLL_KP", 2000.0, 2000.0),  # upper bound is inclusive
        ("HOV_RLL_KP", -0.5, 30.0),  # below: refused, default 30 echoed
        ("HOV_PIT_TI", 0.0, 4.0),  # Ti bound 0.01 .. 1000
        ("HOV_YAW_N", 0.0, 0.05),  # N bound 0.001 .. 10
        ("HOV_RLL_TD", float("inf"), 0.8),
        ("HOV_RLL_TD", float("-inf"), 0.8),
        ("HOV_RLL_BETA", float("nan"), 1.0),
        ("HOV_PIT_ALPHA", 0.12, 0.12),  # a lead with tau = 0: accepted (tau = dt inside)
    ],
)
def test_param_set_bounds(sim, name, value, expected):
    conn = connect(sim.port)
    reply = set_param(conn, name, value)
    assert reply is not None
    # float32 on the wire: 1e-6 relative covers its rounding
    assert abs(reply.param_value - expected) <= 1e-6 * max(1.0, abs(expected))


def test_unknown_oversize_and_garbage_names_get_no_reply_and_no_crash(sim):
    conn = connect(sim.port)
    for raw in (b"HOV_RLL_XX", b"X" * 16, b"\xff\xfe\x00\x01", b"", b"HOV_RLL_KP_EXTRA"):
        conn.mav.param_set_send(1, 1, raw, 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        conn.mav.param_request_read_send(1, 1, raw, -1)
    conn.mav.param_request_read_send(1, 1, b"", 24)  # index out of range
    conn.mav.param_request_read_send(1, 1, b"", 32767)
    assert wait(conn, "PARAM_VALUE", 0.5) is None
    # still alive and answering
    conn.mav.param_request_read_send(1, 1, b"HOV_YAW_KP", -1)
    assert wait(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_YAW_KP").param_value == 60.0


def test_other_system_is_ignored(sim):
    conn = connect(sim.port)
    conn.mav.param_set_send(42, 1, b"HOV_RLL_KP", 99.0, mavlink.MAV_PARAM_TYPE_REAL32)
    assert wait(conn, "PARAM_VALUE", 0.3) is None
    conn.mav.param_request_read_send(1, 1, b"HOV_RLL_KP", -1)
    assert wait(conn, "PARAM_VALUE").param_value == 30.0


def test_ground_station_connect_sequence(sim):
    conn = connect(sim.port)
    ack = command(conn, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    ver = wait(conn, "AUTOPILOT_VERSION")
    for cap in ("MAVLINK2", "PARAM_ENCODE_C_CAST", "SET_ATTITUDE_TARGET"):
        assert ver.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
    assert not ver.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert command(conn, mavlink.MAV_CMD_GET_HOME_POSITION).result == mavlink.MAV_RESULT_ACCEPTED
    assert wait(conn, "HOME_POSITION") is not None
    assert wait(conn, "SYS_STATUS") is not None
    # MAVFTP open of @PARAM/param.pck: a NAK, so the station falls back to PARAM_REQUEST_LIST
    path = b"@PARAM/param.pck"
    payload = struct.pack("<HBBBBBBI", 7, 0, 4, len(path), 0, 0, 0, 0) + path
    conn.mav.file_transfer_protocol_send(0, 1, 1, list(payload.ljust(251, b"\0")))
    nak = wait(conn, "FILE_TRANSFER_PROTOCOL")
    seq, _session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(nak.payload))
    assert (seq, opcode, size, req_opcode) == (8, 129, 1, 4)
    # legacy stream request turns ATTITUDE on
    conn.mav.request_data_stream_send(1, 1, mavlink.MAV_DATA_STREAM_ALL, 4, 1)
    assert wait(conn, "ATTITUDE") is not None
    # every COMMAND_LONG is acknowledged
    assert command(conn, mavlink.MAV_CMD_NAV_TAKEOFF).result == mavlink.MAV_RESULT_UNSUPPORTED
    assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.5).result == mavlink.MAV_RESULT_DENIED
    assert command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float("nan"), 1000).result == mavlink.MAV_RESULT_DENIED


def test_several_udp_peers_at_once(sim):
    a = connect(sim.port)
    b = connect(sim.port)
    set_param(a, "HOV_RLL_TI", 3.0)
    # b sees the change too (PARAM_VALUE goes to every peer) and reads the same value
    b.mav.param_request_read_send(1, 1, b"HOV_RLL_TI", -1)
    assert wait(b, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_RLL_TI").param_value == 3.0
    assert wait(a, "HEARTBEAT") is not None and wait(b, "HEARTBEAT") is not None


def test_tcp_server_with_two_clients():
    with SitlProcess(["--link", "tcpin:127.0.0.1:0", "--link", "udpin:127.0.0.1:0", "--speed", "max", "--no-log"]) as s:
        tcp_port = int(s.links[0].rsplit(":", 1)[1])
        c1 = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port}", source_system=255, dialect="ardupilotmega")
        c2 = mavutil.mavlink_connection(f"tcp:127.0.0.1:{tcp_port}", source_system=254, dialect="ardupilotmega")
        for c in (c1, c2):
            assert wait(c, "HEARTBEAT") is not None
        assert set_param(c1, "HOV_PIT_KP", 70.0).param_value == 70.0
        assert wait(c2, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_PIT_KP").param_value == 70.0
        c1.close()
        c2.close()


def test_udpout_link_reaches_a_listening_station():
    listener = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, dialect="ardupilotmega")
    port = listener.port.getsockname()[1]
    with SitlProcess(["--link", f"udpout:127.0.0.1:{port}", "--speed", "max", "--no-log"]):
        assert wait(listener, "HEARTBEAT") is not None
        listener.mav.param_request_read_send(1, 1, b"HOV_RLL_KP", -1)
        assert wait(listener, "PARAM_VALUE").param_value == 30.0
    listener.close()


def test_fuzz_random_bytes_then_still_answering(sim):
    rng = random.Random(1234)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    valid = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    good = valid.param_set_encode(1, 1, b"HOV_RLL_KP", 12.0, 9).pack(valid)
    total = 0
    sent_frames = 0
    while total < 200_000:  # >= 10^5 bytes of noise, bad CRCs and truncations
        kind = rng.random()
        if kind < 0.6:
            data = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300)))
        elif kind < 0.8:  # valid frame with a flipped byte (bad CRC or bad field)
            frame = bytearray(good)
            frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
            data = bytes(frame)
        else:  # magic bytes followed by noise: worst case for resynchronisation
            data = bytes([rng.choice((0xFD, 0xFE))]) + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 280)))
        sock.sendto(data, ("127.0.0.1", sim.port))
        total += len(data)
        sent_frames += 1
        if sent_frames % 200 == 0:
            time.sleep(0.001)  # let the UDP buffer drain a little (loss is fine, the SIM must survive)
    # The fuzzed peer itself is still understood: a valid request gets its answer
    # (a few tries: a half-received garbage frame may swallow the first one).
    request = valid.param_request_read_encode(1, 1, b"HOV_RLL_KP", -1).pack(valid)
    sock.settimeout(0.2)
    parser = mavlink.MAVLink(None)
    answered = False
    deadline = time.monotonic() + 5
    while not answered and time.monotonic() < deadline:
        sock.sendto(request, ("127.0.0.1", sim.port))
        try:
            for m in parser.parse_buffer(sock.recv(65536)) or []:
                answered |= m.get_type() == "PARAM_VALUE" and m.param_id == "HOV_RLL_KP"
        except socket.timeout:
            continue
    assert answered
    conn = connect(sim.port)
    conn.mav.param_request_read_send(1, 1, b"HOV_RLL_KP", -1)
    assert wait(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_RLL_KP") is not None
    assert sim.proc.poll() is None
    assert sim.stop() == 0
    counters = summary(sim)
    assert counters["bytes"] >= 100_000  # what the SIM really read (UDP may drop some)
    assert counters["bad_frames"] + counters["parser_errors"] > 0
    sock.close()


def test_signing_refuses_unsigned_and_replayed_state_changes(tmp_path):
    key = bytes(range(32))
    key_file = tmp_path / "sitl.key"
    key_file.write_text(key.hex())
    with SitlProcess(["--speed", "max", "--no-log", "--signing-key", str(key_file)]) as s:
        plain = connect(s.port)  # an unsigned HEARTBEAT is accepted (read-only)
        # an unsigned PARAM_SET is refused: no reply, value unchanged
        plain.mav.param_set_send(1, 1, b"HOV_RLL_KP", 99.0, mavlink.MAV_PARAM_TYPE_REAL32)
        assert wait(plain, "PARAM_VALUE", 0.5) is None
        # unsigned reads are still answered
        plain.mav.param_request_read_send(1, 1, b"HOV_RLL_KP", -1)
        assert wait(plain, "PARAM_VALUE").param_value == 30.0
        # a signed client can change state
        signed = mavutil.mavlink_connection(f"udpout:127.0.0.1:{s.port}", source_system=250, dialect="ardupilotmega")
        signed.setup_signing(key, sign_outgoing=True)
        signed.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert wait(signed, "HEARTBEAT").get_signed()  # the SIM signs what it sends
        frame = signed.mav.param_set_encode(1, 1, b"HOV_RLL_KP", 55.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(signed.mav)
        signed.write(frame)
        assert wait(signed, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_RLL_KP").param_value == 55.0
        assert set_param(signed, "HOV_RLL_KP", 44.0).param_value == 44.0
        # replaying the old signed frame (stale timestamp) is refused
        signed.write(frame)
        signed.mav.param_request_read_send(1, 1, b"HOV_RLL_KP", -1)
        assert wait(signed, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_RLL_KP").param_value == 44.0
        # a wrong key is refused too
        wrong = mavutil.mavlink_connection(f"udpout:127.0.0.1:{s.port}", source_system=249, dialect="ardupilotmega")
        wrong.setup_signing(bytes(32), sign_outgoing=True)
        wrong.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert wait(wrong, "COMMAND_ACK", 0.5) is None
        assert s.stop() == 0
        assert summary(s)["refused_unsigned"] >= 3
        for c in (plain, signed, wrong):
            c.close()


def _random_value(rng, fmt):
    """A hostile value for a struct field of format character ``fmt``."""
    if fmt in "fd":
        return rng.choice([float("nan"), float("inf"), -float("inf"), 0.0, -0.0, 1e38, -1e38, rng.uniform(-1e4, 1e4), 1.0, 2.0, 3.0])
    bits = {"b": 8, "B": 8, "h": 16, "H": 16, "i": 32, "I": 32, "q": 64, "Q": 64}[fmt]
    signed = fmt.islower()
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return rng.choice([lo, hi, 0, 1, rng.randint(lo, hi)])


def test_structured_fuzz_of_handled_messages(sim):
    """Valid frames with hostile field values (NaN, inf, extremes) for every message the SIM handles."""
    import re

    rng = random.Random(99)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    classes = [
        mavlink.MAVLink_param_set_message,
        mavlink.MAVLink_param_request_read_message,
        mavlink.MAVLink_command_long_message,
        mavlink.MAVLink_command_int_message,
        mavlink.MAVLink_set_attitude_target_message,
        mavlink.MAVLink_request_data_stream_message,
        mavlink.MAVLink_file_transfer_protocol_message,
    ]
    commands = [400, 410, 511, 512, 520, 31010, 0, 65535]
    for i in range(3000):
        cls = rng.choice(classes)
        fmts = re.findall(r"(\d*)([a-zA-Z])", cls.unpacker.format.lstrip("<"))
        ordered = []
        for (count, fmt), _name in zip(fmts, cls.ordered_fieldnames):
            n = int(count) if count else 1
            if fmt == "s" or fmt == "c":
                ordered.append(bytes(rng.getrandbits(8) for _ in range(n)) if rng.random() < 0.5 else b"HOV_RLL_KP")
            elif n > 1:
                ordered.append([_random_value(rng, fmt) for _ in range(n)])
            else:
                ordered.append(_random_value(rng, fmt))
        fields = dict(zip(cls.ordered_fieldnames, ordered))
        fields["target_system"] = rng.choice([0, 1, 1, 1, 7])
        if "target_component" in fields:
            fields["target_component"] = rng.choice([0, 1, 1, 5])
        if "command" in fields:
            fields["command"] = rng.choice(commands)
        msg = cls(*(fields[n] for n in cls.fieldnames))
        frame = msg.pack(enc)
        sock.sendto(frame, ("127.0.0.1", sim.port))
        if i % 100 == 0:
            time.sleep(0.002)
    conn = connect(sim.port)
    conn.mav.param_request_read_send(1, 1, b"HOV_RLL_TI", -1)
    assert wait(conn, "PARAM_VALUE", cond=lambda m: m.param_id == "HOV_RLL_TI") is not None
    assert sim.stop() == 0
    counters = summary(sim)
    assert counters["received"] > 1000  # most of the 3000 hostile messages were decoded and handled
    assert counters["handler_errors"] == 0, sim.stderr_text[-2000:]
    sock.close()


def test_disturbance_ack_travels_with_the_first_step_that_carries_it():
    """The accepted MAV_CMD_USER_1 ACK shares a datagram with the next control step's ATTITUDE,
    after the ACK (docs/interfaces.md): a link that reorders datagrams cannot move the start
    time a client reads from 'the ATTITUDE after the ACK'."""
    from testkit.fuzz import RawGcs

    with SitlProcess(["--speed", "1", "--no-log"]) as s, RawGcs(s.port) as gcs:
        m = gcs.m
        gcs.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                m.MAVLINK_MSG_ID_ATTITUDE, 10_000, 0, 0, 0, 0, 0))
        assert gcs.recv_until(lambda x: x.get_type() == "ATTITUDE", 3.0) is not None
        for volts in (-2.0, 0.0):
            gcs.send(m.MAVLink_command_long_message(1, 1, 31010, 0, 2, volts, 0, 0, 0, 0, 0))
            deadline = time.monotonic() + 3.0
            kinds = None
            while kinds is None and time.monotonic() < deadline:  # bounded: 3 s of datagrams
                gcs.sock.settimeout(max(0.01, deadline - time.monotonic()))
                data, _ = gcs.sock.recvfrom(65536)
                msgs = [x for x in gcs.rx.parse_buffer(data) or [] if x.get_type() != "BAD_DATA"]
                if any(x.get_type() == "COMMAND_ACK" and x.command == 31010 for x in msgs):
                    kinds = [x.get_type() for x in msgs]
            assert kinds is not None, "no ACK of the disturbance command"
            ack = kinds.index("COMMAND_ACK")
            assert "ATTITUDE" in kinds[ack + 1:], kinds
