"""Automatic choice of T (Remark 5 as the smallest T meeting the constraints) and the noise rule."""

import math

import pytest

from identification.models import PlantModel
from tuning import PID2DOF, ReferenceModel, design, loop_margins, table1_gains
from tuning.errors import NoFeasibleTError, SpecError
from tuning.filters import noise_limited_filters
from tuning.search import Constraints

HOVER = PlantModel.double_integrator(0.1, 0.12)
REF3 = ReferenceModel.from_settling(3.0)


@pytest.mark.parametrize("model", [HOVER, PlantModel(b0=0.06, a0=0.0, a1=0.3, L=0.12), PlantModel.double_integrator(0.12, 0.1)])
def test_auto_is_the_smallest_feasible_T(model):
    des = design(model, REF3, method="paper", T="auto", delta=1.0, tradeoff_points=0)
    c = des.search.constraints
    m = des.margins
    assert m.stable and m.pm_deg >= c.pm_min_deg and m.dm_s >= c.dm_min_s
    assert m.gm_upper >= c.gm_min and m.gm_lower <= 1 / c.gm_min
    assert m.effort_noise_V <= 1.0 + 1e-9
    # 1 % below the chosen T some constraint fails (bisection bracket ~0.5 %: 10 halvings of a 3x bracket).
    below = des.search.history
    assert any(not h["feasible"] and h["T"] >= des.T * 0.99 for h in below)
    assert des.search.binding


def test_defaults_are_the_documented_ones():
    c = design(HOVER, REF3, method="paper", T="auto", tradeoff_points=0).search.constraints
    assert (c.pm_min_deg, c.gm_min, c.mu_min, c.effort_noise_max_V) == (30.0, 2.0, None, 1.0)
    assert c.dm_min_s == pytest.approx(0.06)  # half the model delay


def test_mu_constraint_binds_when_strict():
    des = design(HOVER, REF3, method="paper", T="auto", mu_min=0.015, tradeoff_points=0)
    assert des.mu_bar >= 0.015 * (1 - 1e-6)
    assert des.search.binding[0].startswith("mu_bar")


def test_infeasible_spec_raises():
    with pytest.raises(NoFeasibleTError, match="no T"):
        design(HOVER, REF3, method="paper", T="auto", mu_min=1.0, tradeoff_points=0)
    with pytest.raises(SpecError):
        Constraints(gm_min=0.5)


def test_tradeoff_curve_rows():
    des = design(HOVER, REF3, method="paper", T="auto", tradeoff_points=5)
    rows = des.search.tradeoff
    assert len(rows) >= 5 and any(r["T"] == pytest.approx(des.T) for r in rows)
    iae = [r["IAE_d"] for r in rows]
    assert iae == sorted(iae)  # eq. (25): IAE_d proportional to T
    mus = [r["mu_bar"] for r in rows]
    assert mus == sorted(mus)  # hover, delta = 1: mu_bar rises with T (issue note)
    assert all(not r["feasible"] for r in rows if r["T"] < des.T * 0.99)


def test_noise_rule():
    # Effort jump per sensor step = hf gain * q with hf = |Kp| (1 + 1/N) alpha/tau.
    q = math.radians(0.04)
    base = table1_gains(HOVER, ReferenceModel(1.733, 2.612), 0.26)
    pid, notes = noise_limited_filters(base, quantization_rad=q, effort_noise_max_V=1.0)
    assert pid.hf_gain * q == pytest.approx(1.0, rel=1e-9) and pid.N == 0.1 and pid.tau > pid.alpha / 10
    lax, _ = noise_limited_filters(base, quantization_rad=q, effort_noise_max_V=1e9)
    assert lax.tau == pytest.approx(base.alpha / 10)  # the paper realisation when noise is no issue
    hot = table1_gains(HOVER, ReferenceModel(1.733, 2.612), 0.13)  # Kp 218: 11 Kp q = 1.7 V > 1 V
    pid, notes = noise_limited_filters(hot, quantization_rad=q, effort_noise_max_V=1.0)
    assert pid.N > 0.1 and pid.tau == pytest.approx(pid.alpha) and pid.hf_gain * q == pytest.approx(1.0, rel=1e-9)
    assert any("N raised" in n for n in notes)
    fixed, _ = noise_limited_filters(hot, quantization_rad=q, N=0.1, tau=0.02)
    assert (fixed.N, fixed.tau) == (0.1, 0.02)


def test_design_T_and_iae_d_agree():
    a = design(HOVER, ReferenceModel(1.733, 2.612), T=0.26)
    b = design(HOVER, ReferenceModel(1.733, 2.612), iae_d=0.1 * 0.26 / 1.733)
    assert b.T == pytest.approx(0.26, rel=1e-12)
    assert a.pid == b.pid
    with pytest.raises(SpecError):
        design(HOVER, REF3, T=0.3, iae_d=0.01)
    with pytest.raises(SpecError):
        design(HOVER, REF3, T=-1.0)


def test_tradeoff_curve_skips_T_without_valid_gains():
    # Example 2's reduced model with a slow (10 s) reference: some T of the default curve
    # have no valid Table 1 gains (Kp <= 0); the curve leaves them out instead of failing.
    from identification import PlantModel
    from tuning import ReferenceModel, design

    model = PlantModel.from_tf([0.67], [1.0, 1.67, 0.67], 1.5)
    d = design(model, ReferenceModel.from_settling(10.0), method="paper", T="auto", delta=1.0)
    rows = d.search.tradeoff
    assert rows and all(r["Kp"] > 0 for r in rows)
    assert any(abs(r["T"] - d.T) < 1e-12 for r in rows)  # the chosen T is on the curve
