"""The session recorder never fails on what a vehicle sends."""

import json

from mcap.reader import make_reader

from assistant.recorder import McapRecorder


def test_non_finite_telemetry_is_recorded_as_null(tmp_path):
    # A NaN from the vehicle must not raise in the link's reader thread (it would cut the link).
    path = tmp_path / "x.mcap"
    with McapRecorder(path) as rec:
        rec.write("/attitude", 1.5, {"roll": float("nan"), "pitch": float("inf"), "yaw": 0.25,
                                     "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0})
    with open(path, "rb") as f:
        msgs = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/attitude"])]
    assert msgs == [{"t": 1.5, "roll": None, "pitch": None, "yaw": 0.25,
                     "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0}]
