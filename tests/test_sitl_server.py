"""The SITL's MAVLink framing in process: the fast stream encoder gives pymavlink's bytes."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.server import MavlinkServer
from sitl.vehicle import Vehicle


class _Sink:
    def __init__(self):
        self.frames = []

    def send(self, data):
        self.frames.append(bytes(data))


@pytest.mark.parametrize(
    "cls, ordered",
    [
        (mavlink.MAVLink_attitude_message, (123456, 0.1, -0.2, 3.0, 0.01, 0.0, -0.5)),
        (mavlink.MAVLink_attitude_message, (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),  # all zeros: 1-byte payload
        (mavlink.MAVLink_pid_tuning_message, (0.1, 0.09, 0.0, 1.5, -0.2, 0.3, 1, 0.0, 0.0)),
        (mavlink.MAVLink_pid_tuning_message, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3, 0.0, 0.0)),
        (mavlink.MAVLink_attitude_target_message, (4321, [0.99, 0.1, 0.0, -0.05], 0.0, 0.0, 0.0, 0.0, 128)),
    ],
)
def test_fast_frames_equal_pymavlink_frames(cls, ordered):
    server = MavlinkServer(Vehicle(), sysid=7)
    sink = _Sink()
    server.add_link(sink)
    server.out.seq = 200
    server.send_fast(cls, *ordered)
    assert server.out.seq == 201
    server.out.seq = 200
    fields = dict(zip(cls.ordered_fieldnames, ordered))
    server.send(cls(*(fields[n] for n in cls.fieldnames)))
    server.flush()
    (batch,) = sink.frames  # both frames in one datagram
    fast, reference = batch[: len(batch) // 2], batch[len(batch) // 2 :]
    assert fast == reference
    parser = mavlink.MAVLink(None)
    msg = parser.parse_char(fast)
    assert msg.get_type() == cls.msgname and msg.get_srcSystem() == 7


def test_streams_are_signed_when_signing_is_on():
    key = bytes(range(32))
    server = MavlinkServer(Vehicle(), signing_key=key)
    sink = _Sink()
    server.add_link(sink)
    server.send_fast(mavlink.MAVLink_attitude_target_message, 1, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 128)
    server.flush()
    receiver = mavlink.MAVLink(None)
    receiver.signing.secret_key = key
    msg = receiver.parse_char(sink.frames[0])
    assert msg.get_type() == "ATTITUDE_TARGET" and msg.get_signed()
    assert list(msg.q) == [1.0, 0.0, 0.0, 0.0]


def test_batches_stay_below_the_datagram_limit():
    from sitl.server import MAX_DATAGRAM

    server = MavlinkServer(Vehicle())
    sink = _Sink()
    server.add_link(sink)
    server._on_param_request_list(None)  # 24 PARAM_VALUE frames
    for k in range(50):
        server.send_fast(mavlink.MAVLink_attitude_message, k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    server.flush()
    assert len(sink.frames) > 1 and all(len(d) <= MAX_DATAGRAM for d in sink.frames)
    parser = mavlink.MAVLink(None)
    msgs = [m for d in sink.frames for m in parser.parse_buffer(d) or []]
    assert [m.get_type() for m in msgs] == ["PARAM_VALUE"] * 24 + ["ATTITUDE"] * 50
    assert [m.get_seq() for m in msgs] == list(range(74))
