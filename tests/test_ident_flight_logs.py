"""Step-test identification on real flight logs: what serves open-loop step tests of higher-order processes
(response zones after recorded input changes, the delay chosen by simulation, docs/identification.md) must leave a
rate loop's fits as physics has them.

PX4's high-rate SIH ULog (shared/data/px4-sih, its README; found beside the repository): in the rate loop the
reference is the attitude controller's output and the effort a feedback signal, both moving every sample. Counted
as recorded input changes they opened zones every few seconds (pitch b0 17 for SIH's 96); the delay arbitration
in pieces shorter than the delays it tried gave roll L 0.15 s and a negative pitch gain on the attitude-step
windows, so ``mavtune analyze`` proposed MC_ROLL_P 1.47 and no pitch gains.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from assistant.vehicles.px4.ident import SIH

ROOT = Path(__file__).resolve().parents[1]
ULG = ROOT.parent / "shared" / "data" / "px4-sih" / "px4-sih-steps.ulg"
pytestmark = pytest.mark.skipif(not ULG.is_file(), reason=f"the PX4 SIH step-test ULog is not at {ULG}")


@pytest.fixture(scope="module")
def rates():
    from identification import read_log

    return read_log(ULG, loop="rate")


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_rate_loop_fit_over_the_whole_flight_is_physical(rates, axis):
    """The rate model from every window of the flight (as ``mavtune analyze`` fits it): SIH's b0 within -25/+5 %
    (the bounds tests/test_px4_ulog_offline.py holds: the noise floor biases it low), a delay of 20-80 ms (motor
    lag 50 ms as equivalent delay, the loop's samples); the moving reference opened zones that gave pitch 17."""
    from identification import find_steps, fit_axis

    data = rates[axis]
    fit = fit_axis(data, None, find_steps(data) or None, u_limit=None)
    assert 0.75 * SIH.b0(axis) < fit.model.b0 < 1.05 * SIH.b0(axis), (fit.model.describe(), SIH.b0(axis))
    assert 0.02 < fit.model.L < 0.08, fit.model.describe()


def test_proposal_from_the_attitude_steps():
    """``mavtune analyze``'s PX4 proposal: both axes identified on the 2 s attitude-step windows within the same
    physical bounds, and gains proposed (no error)."""
    from assistant.vehicles.px4.analysis import propose_mc

    out = propose_mc(ULG)
    for axis in ("roll", "pitch"):
        entry = out[axis]
        assert "error" not in entry, entry.get("error")
        m = entry["model"]
        assert 0.75 * SIH.b0(axis) < m["b0"] < 1.05 * SIH.b0(axis), (axis, m)
        assert 0.02 < m["L"] < 0.08, (axis, m)
        p = entry["proposed"][f"MC_{axis.upper()}_P"]
        assert math.isfinite(p) and p > 0, entry["proposed"]
        # refined on PX4's own loop, held no less robust than the log's gains (PX4's defaults: Ms ~2 on this
        # plant, above the generic 1.4 under which nothing improves on them and the mapped design went unrefined)
        assert any(n.startswith("Ms bound ") for n in entry["notes"]), entry["notes"]
        assert any(n.startswith("refined on px4's own loop") for n in entry["notes"]), entry["notes"]
