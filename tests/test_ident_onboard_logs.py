"""On-board logs of real autopilots: the PX4 ULog reader, and ``mavtune analyze`` end to end on a PX4 ``.ulg``
(ordinary flying, no step tests) and an ArduCopter ``.BIN`` (step tests), as real subprocesses.

The PX4 flight has no truth: what must hold is that mavtune either reports rate-loop models with honest
intervals or says clearly, per axis, why the data cannot identify them -- never a traceback.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from identification import read_log
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
ULG = DATA / "px4" / "px4-flight-auav-x21.ulg"
BIN = DATA / "ardupilot-sitl" / "copter-steps-trim.BIN"

needs_ulg = pytest.mark.skipif(not ULG.is_file(), reason=f"PX4 ULog not found at {ULG}")
needs_bin = pytest.mark.skipif(not BIN.is_file(), reason=f"ArduCopter DataFlash log not found at {BIN}")


def _analyze(path, tmp_path):
    return cli_run(["analyze", str(path), "--json", "--log-dir", str(tmp_path)],
                          cwd=ROOT, timeout=300)


@needs_ulg
def test_ulog_reader_rate_loop_of_the_old_topic_generation():
    data = read_log(ULG)
    assert sorted(data) == ["pitch", "roll", "yaw"]
    roll = data["roll"]
    assert roll.loop == "rate" and "actuator_controls_0" in roll.units and "rollspeed" in roll.units
    np.testing.assert_allclose(roll.dt, 0.020, atol=0.002)  # actuator_controls_0 at ~48 Hz
    np.testing.assert_allclose(roll.t[-1] - roll.t[0], 68.9, atol=1.0)  # the README's 68 s flight
    assert np.all(np.abs(roll.u) <= 1.0) and np.ptp(roll.y) > 0.1  # normalized output; rad/s that move
    angle = read_log(ULG, "roll", loop="angle")["roll"]
    assert angle.loop == "angle" and np.all(np.abs(angle.y) < np.pi)


@needs_ulg
def test_analyze_px4_flight_reports_models_or_reasons(tmp_path):
    run = _analyze(ULG, tmp_path)
    assert "Traceback" not in run.stderr
    if run.returncode == 0:
        axes = json.loads(run.stdout)["axes"]
        for entry in axes.values():
            if "error" in entry:
                assert entry["error"].startswith("not identified:")
            else:
                m = entry["model"]
                assert m["b0_ci"][0] < m["b0"] < m["b0_ci"][1] and m["b0_ci"][0] > 0
    else:  # no axis identified: one line naming every axis and its reason
        lines = run.stderr.strip().splitlines()
        assert len(lines) == 1 and all(f"{a}: not identified" in lines[0] for a in ("roll", "pitch", "yaw")), run.stderr


@needs_bin
def test_analyze_ardupilot_bin_rate_loop_per_axis_and_scored_responses(tmp_path):
    run = _analyze(BIN, tmp_path)
    assert run.returncode == 0, run.stderr
    axes = json.loads(run.stdout)["axes"]
    for axis in ("roll", "pitch"):
        entry = axes[axis]
        assert entry["loop"] == "rate" and entry["model"]["structure"] == "foptd"
        np.testing.assert_allclose(entry["model"]["b0"], 311.0, rtol=0.05)  # rad/s^2 per unit output
        np.testing.assert_allclose(entry["model"]["L"], 0.0115, atol=0.003)  # s
        # the four 10 deg attitude steps of the README's timeline are scored (from the angle loop)
        assert len(entry["tests"]) == 4 and all(abs(abs(t["amplitude"]) - np.radians(10)) < np.radians(1) for t in entry["tests"])
        assert all(t["settling_s"] is not None and t["settling_s"] < 2.0 for t in entry["tests"][:3])
