"""``--ms-max`` and ``--noise-max`` per axis (``roll=2.2,pitch=2.5``): parsed with the flag named in every error,
honoured by the hover and PX4 sessions (each axis's design and gate rule set, PX4's refinement noise bound),
refused on ArduCopter with its reason; never ignored.
"""

from __future__ import annotations

import argparse

import pytest

from assistant.link import Link
from assistant.vehicles import TUNE_OPTIONS, OptionRefused, by_name
from cli.cmd_tune import session_config
from cli.common import CliError
from cli.options import AxisValues, axis_values


@pytest.mark.parametrize("text, want", [
    ("1.6", 1.6),
    ("roll=2.2,pitch=4.5", AxisValues(default=None, axes={"roll": 2.2, "pitch": 4.5})),
    ("1.6, Pitch=4.5", AxisValues(default=1.6, axes={"pitch": 4.5})),
])
def test_parse(text, want):
    assert axis_values("--ms-max")(text) == want


@pytest.mark.parametrize("text, says", [
    ("roll=fast", "'fast' is not a number"),
    ("tail=2", "'tail' is not one of roll, pitch, yaw"),
    ("roll=2,roll=3", "roll given twice"),
    ("1.5,1.6", "two values for the other axes"),
    (",", "no value"),
])
def test_parse_errors_say_what(text, says):
    with pytest.raises(argparse.ArgumentTypeError, match=says):
        axis_values("--ms-max")(text)


def _parts(vehicle: str, given: dict, tmp_path):
    profile = by_name(vehicle)
    options = profile.resolve_options({**{o.dest: None for o in TUNE_OPTIONS}, "axes": "roll,pitch", **given})
    options["given"] = frozenset(k for k, v in given.items() if v is not None) | {"axes"}
    config, settings = session_config(options)
    return profile.session_parts(Link("udpout:127.0.0.1:9"), options, config, settings,
                                 backup_path=tmp_path / "b.json", log_path=tmp_path / "l.mcap")


def test_hover_holds_each_axis_to_its_own_bound(tmp_path):
    parts = _parts("hover", {"ms_max": 1.5, "ms_max_axes": {"pitch": 1.7}, "noise_max_axes": {"roll": 0.6}}, tmp_path)
    c, per = parts.config.constraints, parts.config.axis_constraints
    assert c.ms_max == 1.5 and c.noise_max_V == 1.0  # the other axes': the bare value, the default noise
    assert per["pitch"].ms_max == 1.7 and per["pitch"].noise_max_V == 1.0
    assert per["roll"].ms_max == 1.5 and per["roll"].noise_max_V == 0.6 == per["roll"].effort_noise_max_V
    assert parts.config.axis_gate_constraints == {}  # the hover's gate checks the design's rule set of each axis


def test_px4_holds_each_axis_to_its_own_bound(tmp_path):
    parts = _parts("px4", {"ms_max_axes": {"roll": 2.9, "pitch": 4.9}, "noise_max": 0.3,
                           "noise_max_axes": {"pitch": 0.6}}, tmp_path)
    config = parts.config
    assert config.axis_constraints["roll"].ms_max == 2.9 and config.axis_constraints["pitch"].ms_max == 4.9
    # the gate of PX4's cascade holds each axis to its own Ms too (and the floors that Ms implies)
    assert config.axis_gate_constraints["roll"].ms_max == 2.9 and config.axis_gate_constraints["pitch"].ms_max == 4.9
    assert config.axis_gate_constraints["pitch"].pm_min_deg < config.axis_gate_constraints["roll"].pm_min_deg
    # --noise-max on PX4 bounds the refined loop (max|C_w S|): pitch its own, roll the bare value
    pipeline = parts.pipeline.design.__self__
    assert pipeline.noise_cap("pitch") == 0.6 and pipeline.noise_cap("roll") == 0.3


@pytest.mark.parametrize("dest, flag", [("ms_max_axes", "--ms-max"), ("noise_max_axes", "--noise-max")])
def test_arducopter_refuses_per_axis_bounds_with_its_reason(tmp_path, dest, flag):
    with pytest.raises(OptionRefused, match=rf"{flag} AXIS=VALUE: not available on arducopter \(.*ATC_INPUT_TC"):
        _parts("arducopter", {dest: {"roll": 1.6}}, tmp_path)


def test_an_axis_bound_outside_the_axes_is_an_error(tmp_path):
    with pytest.raises(CliError, match="--ms-max: yaw is not among --axes roll,pitch"):
        _parts("hover", {"ms_max_axes": {"yaw": 1.6}}, tmp_path)
    with pytest.raises(CliError, match=r"--noise-max \(roll\): must be in \(0, 1e6\]"):
        _parts("hover", {"noise_max_axes": {"roll": -1.0}}, tmp_path)
