"""An axis nothing excited is not identified, whatever its fit's R² (a held yaw once fitted a phantom step)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from identification import fit_axis
from identification.quality import judge_fit
from identification.readers import read_mcap

EXAMPLE = Path(__file__).resolve().parents[1] / "logs" / "example-hover.mcap"  # committed: roll and pitch stepped, yaw held


def test_a_held_axis_is_refused_and_a_stepped_one_is_judged_by_its_fit():
    data = read_mcap(EXAMPLE)
    yaw = data["yaw"]
    assert yaw.loop == "angle" and np.ptp(yaw.r) < 1e-6 and yaw.d is None  # the premise: nothing moved it
    verdict = judge_fit(yaw, fit_axis(yaw, "di"), 0.8)
    assert not verdict.ok and "nothing excited the axis" in verdict.reason
    roll = data["roll"]
    verdict = judge_fit(roll, fit_axis(roll, "di"), 0.8)
    assert verdict.ok and "nothing excited" not in verdict.reason, verdict.reason
