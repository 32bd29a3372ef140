"""PX4's high-rate SIH ULog (shared/data/px4-sih, see its README; found beside the repository): a rate-loop
model per axis with intervals from ``mavtune analyze``, the per-test record and SIH's physics, and the
noise-aware fit judgement refusing a wrong model.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from assistant.vehicles.px4.flight import Px4Test
from assistant.vehicles.px4.ident import SIH, expected_fit, fit_rate, torque_step_equivalent
from assistant.vehicles.px4.ulog import read_records
from testkit.zygote import run as cli_run

ROOT = Path(__file__).resolve().parents[1]
ULG = ROOT.parent / "shared" / "data" / "px4-sih" / "px4-sih-steps.ulg"
pytestmark = pytest.mark.skipif(not ULG.is_file(), reason=f"the PX4 SIH step-test ULog is not at {ULG}")


def test_analyze_gives_a_rate_model_per_axis_with_intervals(tmp_path):
    run = cli_run(["analyze", str(ULG), "--json", "--no-report"], cwd=str(ROOT), timeout=240)
    assert run.returncode == 0, run.stderr[-1500:]
    axes = json.loads(run.stdout)["axes"]
    for axis in ("roll", "pitch", "yaw"):
        entry = axes[axis]
        assert "error" not in entry, entry.get("error")
        m = entry["model"]
        assert entry["loop"] == "rate" and m["structure"] == "foptd"
        lo, hi = m["b0_ci"]
        assert 0 < lo < m["b0"] < hi and (hi - lo) / 2 / m["b0"] < 0.25  # the gate's ±25 %
        assert m["L_ci"][0] <= m["L"] <= m["L_ci"][1]
        # physics (peer README): roll/pitch 4 L T_MAX/(sqrt(2) I) = 113, yaw 4 Q_MAX/I_zz = 13.3 rad/s^2 per unit;
        # an FOPTD lumps the 0.05 s motor lag into L and reads b0 up to ~20 % low (test_physics_of_the_roll_steps)
        assert 0.75 * SIH.b0(axis) < m["b0"] < 1.05 * SIH.b0(axis), (axis, m["b0"])
    # roll's full-band R² is the gyro-noise floor (README: 0.46), accepted on the content below 2 Hz
    assert axes["roll"]["model"]["fit_r2"] < 0.8
    assert any("noise floor" in n for n in axes["roll"].get("notes", []))


def _roll_steps() -> Px4Test:
    # the README's timeline: level from 36.0 s, roll 0 -> +10 deg at 37.512, back at 39.600 (then -10 at 41.700)
    return Px4Test(axis="roll", t0=36.0, t_step=37.512, t_back=39.600, t_dist=None, t_off=41.6, t_end=41.6,
                   amplitude=math.radians(10.0), disturbance=0.0)


def test_physics_of_the_roll_steps():
    rec = read_records(ULG, {"roll": _roll_steps()})["roll"]
    assert abs(rec.t_step - 37.512) < 0.03 and abs(rec.t_back - 39.600) < 0.03  # found in vehicle_attitude_setpoint
    assert rec.max_gap < 0.01  # 250 Hz, no dropouts
    fit = fit_rate(rec)
    exp = expected_fit(rec)
    # the same FOPTD fitted to SIH's noise-free physics driven by the logged u: the structure's own bias
    assert 0.75 * SIH.b0("roll") < exp["b0"] < SIH.b0("roll")
    assert fit.b0 == pytest.approx(exp["b0"], rel=0.15), (fit.to_dict(), exp)  # ±15 %: SIH's noise, 2 s of data
    assert 0.02 < fit.L < 0.08


def test_judgement_refuses_a_wrong_model():
    from identification import StepData
    from identification.quality import judge_fit

    rec = read_records(ULG, {"roll": _roll_steps()})["roll"]
    fit = fit_rate(rec)
    data = StepData(t=rec.t, u=rec.u, y=rec.rate, r=rec.rate_target, axis="roll", loop="rate")
    right = judge_fit(data, fit.ident, 0.8)
    assert right.ok and right.lowband_r2 > 0.8
    for factor in (0.5, 2.0):  # the gain off by 2x: the low-frequency response is no longer explained
        wrong = dataclasses.replace(fit.ident, model=dataclasses.replace(fit.ident.model, b0=fit.b0 * factor),
                                    extra=dict(fit.ident.extra))
        verdict = judge_fit(data, wrong, 0.8)
        assert not verdict.ok and verdict.lowband_r2 < 0.8, verdict


@pytest.mark.parametrize("axis, steps, dist", [
    ("roll", (36.0, 37.512, 39.600, 41.6), (63.812, 65.812, 70.900, 75.9)),
    ("pitch", (49.912, 51.412, 53.512, 55.5), (80.0, 82.000, 87.100, 92.1)),
])
def test_torque_steps_against_physics(axis, steps, dist):
    # the README's timeline: the CA_ROTORn_CT x1.25 torque steps (roll: right pair, pitch: front pair)
    t0, t_step, t_back, t_end = steps
    d0, t_dist, t_off, d_end = dist
    amp = math.radians(10.0)
    step = Px4Test(axis=axis, t0=t0, t_step=t_step, t_back=t_back, t_dist=None, t_off=t_end, t_end=t_end,
                   amplitude=amp, disturbance=0.0)
    held = Px4Test(axis=axis, t0=d0, t_step=d0, t_back=d0, t_dist=t_dist, t_off=t_off, t_end=d_end,
                   amplitude=amp, disturbance=0.25)
    recs = read_records(ULG, {axis: step})
    rec_d = read_records(ULG, {axis: held})[axis]
    assert abs(rec_d.t_dist - t_dist) < 0.005 and abs(rec_d.t_off - t_off) < 0.005  # the ULog's parameter changes
    d = torque_step_equivalent(rec_d, fit_rate(recs[axis]))
    # physics: 2 m_h 0.25/2.25 between the pairs, m_h = g/(4 T_MAX): ±0.077 in torque set-point units
    # (roll +: right down; pitch -: nose down); ±10 %: the hover thrust and the noisy output's mean
    assert d == pytest.approx(SIH.torque_step(axis, 0.25), rel=0.10)
