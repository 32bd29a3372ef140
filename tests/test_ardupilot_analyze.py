"""``mavtune analyze`` of a real ArduCopter DataFlash log: rate loops identified, ATC_* proposed.

The log (shared/data/ardupilot-sitl, found beside the repository) was flown on the SITL quad with
the default gains; its README gives the rate plant identified from RATE.ROut -> RATE.R:
b0 ≈ 311 per unit output (rad/s², as the body rate is converted to rad/s), a0 ≈ 2.1 /s, L ≈ 12 ms.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from assistant.ardupilot_model import check_ranges

ROOT = Path(__file__).resolve().parents[1]
BIN = ROOT.parent / "shared" / "data" / "ardupilot-sitl" / "copter-steps-trim.BIN"
pytestmark = pytest.mark.skipif(not BIN.is_file(), reason=f"ArduPilot DataFlash log not found at {BIN}")


@pytest.fixture(scope="module")
def proposal():
    from assistant.vehicles.arducopter.analysis import propose_atc

    return propose_atc(BIN)


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_rate_plant_as_documented(proposal, axis):
    m = proposal[axis]["model"]
    assert m["fit_r2"] > 0.99
    assert abs(m["b0"] - 311.0) < 0.05 * 311.0  # 5 %
    assert abs(m["a0"] - 2.1) < 0.5
    assert abs(m["L"] - 0.012) < 0.003  # 400 Hz samples: the delay to within about one period


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_proposal_in_range_with_margins(proposal, axis):
    o = proposal[axis]
    assert check_ranges(o["proposed"]) == [] and o["problems"] == []
    # the gate of `mavtune tune` on the loop the firmware would run
    assert o["margins_proposed"]["PM_deg"] >= 30 and o["margins_proposed"]["DM_s"] >= 0.005
    # the log's own gains: angle-loop integral I*ATC_ANG_P = 0.61 /s; the proposal's is larger
    ax = "RLL" if axis == "roll" else "PIT"
    p, c = o["proposed"], o["current"]
    assert p[f"ATC_RAT_{ax}_I"] * p[f"ATC_ANG_{ax}_P"] > c[f"ATC_RAT_{ax}_I"] * c[f"ATC_ANG_{ax}_P"]


def test_cli_analyze_reports_the_proposal(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cli", "analyze", str(BIN), "--json", "--no-report"], check=False,
                          capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-1000:]
    out = json.loads(proc.stdout)
    assert set(out["arducopter"]) == {"roll", "pitch"}
    assert "ATC_ANG_RLL_P" in out["arducopter"]["roll"]["proposed"]
