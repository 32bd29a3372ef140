"""Measured indices on signals with closed-form integrals, and the keep/revert decision."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from assistant.analysis import find_tests, score_test
from assistant.evaluation import Decision, KeepCriteria, Measured, decide, measure
from identification import StepData

DT = 0.001  # trapezoid error ~ DT^2: tolerances below are 1e-4 relative or looser


def _first_order(tau, amplitude, t_end=20.0, t_step=1.0):
    t = np.arange(0.0, t_end, DT)
    s = np.clip(t - t_step, 0.0, None)
    r = np.where(t >= t_step, amplitude, 0.0)
    y = np.where(t >= t_step, amplitude * (1.0 - np.exp(-s / tau)), 0.0)
    u = np.where(t >= t_step, 2.0 * amplitude * (1.0 - np.exp(-s / tau)), 0.0)  # monotone: TV = final value
    return t, r, y, u


@pytest.mark.parametrize("tau", [0.2, 0.5, 1.0])
@pytest.mark.parametrize("amplitude", [0.0873, -0.05])
def test_first_order_step_indices_match_closed_form(tau, amplitude):
    t, r, y, u = _first_order(tau, amplitude)
    t_step, t_off = 1.0, 19.0
    m = measure(t, r, y, u, t_step=t_step, t_off=t_off, amplitude=amplitude)
    w = t_off - t_step
    # ∫ e^{-s/τ} = τ(1 - e^{-w/τ}); ∫ s e^{-s/τ} = τ² (1 - (1 + w/τ) e^{-w/τ}); rel. tol. 1e-3 (grid alignment)
    assert_allclose(m.IAE, tau * (1 - math.exp(-w / tau)), rtol=1e-3)
    assert_allclose(m.ITAE, tau**2 * (1 - (1 + w / tau) * math.exp(-w / tau)), rtol=1e-3)
    # RMSE = sqrt(τ/2 (1 - e^{-2w/τ}) / w)
    assert_allclose(m.RMSE, math.sqrt(tau / 2 * (1 - math.exp(-2 * w / tau)) / w), rtol=1e-3)
    # 2 % band: e^{-s/τ} = 0.02 -> s = τ ln 50; within two samples
    assert_allclose(m.settling_s, tau * math.log(50.0), atol=2 * DT)
    assert m.overshoot_pct == 0.0
    # u rises monotonically to 2A: TV/|A| = 2 (1 - e^{-w/τ})
    assert_allclose(m.TV, 2.0 * (1 - math.exp(-w / tau)), rtol=1e-6)
    assert m.IAE_d is None


@pytest.mark.parametrize("zeta", [0.3, 0.5, 0.7])
def test_second_order_overshoot_matches_closed_form(zeta):
    wn, a = 4.0, 0.1
    t = np.arange(0.0, 15.0, DT)
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    y = a * (1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1 - zeta**2))
    r = np.full_like(t, a)
    m = measure(t, r, y, np.zeros_like(t), t_step=0.0, t_off=15.0, amplitude=a)
    # peak overshoot exp(-ζπ/sqrt(1-ζ²)), sampled at DT: 0.01 percentage points
    assert_allclose(m.overshoot_pct, 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)), atol=0.01)


@pytest.mark.parametrize("k, tau, volts", [(0.05, 0.5, -2.0), (0.01, 1.0, 5.0)])
def test_disturbance_iae_is_normalised_by_the_step(k, tau, volts):
    t = np.arange(0.0, 30.0, DT)
    a, t_dist = 0.0873, 5.0
    s = np.clip(t - t_dist, 0.0, None)
    r = np.full_like(t, a)
    y = a + volts * k * s * np.exp(-s / tau)  # deviation ∫ = |V| k τ² on an infinite window
    m = measure(t, r, y, np.zeros_like(t), t_step=0.0, t_dist=t_dist, t_off=30.0, amplitude=a, volts=volts)
    assert_allclose(m.IAE_d, k * tau**2, rtol=1e-4)  # window is 25τ+: truncation e^-25 negligible
    assert m.IAE == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kwargs, word", [
    (dict(t_step=5.0, t_off=1.0, amplitude=0.1), "t_step"),
    (dict(t_step=0.0, t_off=10.0, amplitude=0.0), "amplitude"),
    (dict(t_step=0.0, t_off=10.0, amplitude=0.1, t_dist=12.0, volts=1.0), "t_dist"),
    (dict(t_step=0.0, t_off=10.0, amplitude=0.1, t_dist=5.0, volts=0.0), "volts"),
])
def test_measure_rejects_bad_windows(kwargs, word):
    t = np.arange(0.0, 10.0, 0.01)
    with pytest.raises(ValueError, match=word):
        measure(t, t * 0, t * 0, t * 0, **kwargs)


def _m(iae_d, iae=1.0):
    return Measured(IAE=iae, ITAE=1.0, RMSE=1.0, TV=1.0, IAE_d=iae_d, overshoot_pct=0.0, settling_s=1.0)


@pytest.mark.parametrize("before, after, predicted, expect", [
    (0.133, 0.015, 0.015, "kept"),       # paper-scale improvement, on the prediction
    (0.133, 0.018, 0.015, "kept"),       # 20 % off: inside 25 %
    (0.133, 0.020, 0.015, "reverted"),   # 33 % off
    (0.015, 0.020, 0.020, "reverted"),   # worse than before
    (0.133, math.nan, 0.015, "reverted"),
])
def test_decide(before, after, predicted, expect):
    d = decide(_m(before), _m(after), _m(predicted), KeepCriteria())
    assert isinstance(d, Decision) and d.decision == expect, d.reason


def test_decide_falls_back_to_iae_without_disturbance_injection():
    d = decide(_m(None, iae=2.0), _m(None, iae=1.0), _m(None, iae=1.1))
    assert d.metric == "IAE" and d.kept


def test_find_tests_in_a_steptest_shaped_log():
    # set-point 0 -> A at 1 s, disturbance -2 V at 4.5 s, both off at 8 s: one test
    t = np.arange(0.0, 10.0, 0.01)
    a = math.radians(5)
    r = np.where((t >= 1.0) & (t < 8.0), a, 0.0)
    d = np.where((t >= 4.5) & (t < 8.0), -2.0, 0.0)
    y = r.copy()
    data = StepData(t=t, u=np.zeros_like(t), y=y, r=r, d=d, axis="roll")
    tests = find_tests(data)
    assert len(tests) == 2, tests  # the step with its disturbance, then the step back to level
    x, back = tests
    assert_allclose([x.t_step, x.t_dist, x.t_off, x.amplitude, x.volts], [1.0, 4.5, 8.0, a, -2.0], atol=1e-9)
    assert back.t_dist is None and back.amplitude == pytest.approx(-a) and back.r0 == pytest.approx(a)
    m = score_test(data, x)
    assert m.IAE == pytest.approx(0.0, abs=1e-12) and m.IAE_d == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("before_value", [None, 0.0, float("nan")])
def test_no_measurable_before_means_revert(before_value):
    # "Keep only if the measured result is better": without a usable before there is no
    # evidence of improvement (and no division by zero in the message).
    from assistant.evaluation import Measured, decide

    fields = {f.name: 1.0 for f in dataclasses.fields(Measured)}
    before = Measured(**{**fields, "IAE_d": before_value, "IAE": before_value})
    after = Measured(**{**fields, "IAE_d": 0.03, "IAE": 1.0})
    predicted = Measured(**{**fields, "IAE_d": 0.03, "IAE": 1.0})
    assert decide(before, after, predicted).decision == "reverted"
