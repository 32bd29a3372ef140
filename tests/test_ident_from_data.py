"""The whole path's step test (``bench.quality --from-data``) and what the identification makes of it: the record
holds the process's true response, and the fits of the processes it used to misidentify."""

from __future__ import annotations

import numpy as np
import pytest

from bench._common import TrueProcess
from identification import fit_axis

TANK = TrueProcess("ex1 tank", "paper", 3.6215, (330.46,), 11.7)


def test_step_test_is_the_exact_delayed_response():
    # The Example 1 tank's noise-free step test is K (1 - e^{-(t - t_step - L)/T}) after t_step + L, 0 before,
    # with t_step the sample where the logged u steps (held between samples): to rounding (1e-12 of K).
    from bench.quality import step_test

    data = step_test(TANK, noise=0.0)
    k = int(np.argmax(data.u > 0.5))
    tau = data.t - data.t[k] - TANK.L
    exact = np.where(tau >= 0.0, TANK.K * (1.0 - np.exp(-np.maximum(tau, 0.0) / TANK.lags[0])), 0.0)
    assert np.max(np.abs(data.y - exact)) < 1e-12 * TANK.K
    # the noise is as before: 0.5 % of the final value, the seed's
    noisy = step_test(TANK)
    assert float(np.std(noisy.y - data.y)) == pytest.approx(0.005 * TANK.K, rel=0.05)


def test_noise_free_tank_gives_its_foptd_exactly():
    # An FOPTD's exact record fitted with the FOPTD structure and structure auto: the tank itself (delay within
    # 0.05 s, under 1 % of its 6.85 s sample; gain and lag within 1e-4), not the 10.33 s the grid-delayed, linearly
    # interpolated record gave
    from bench.quality import step_test

    data = step_test(TANK, noise=0.0)
    for structure in ("foptd", "auto"):
        m = fit_axis(data, structure, delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None).model
        # auto may keep the SOPTD limit of the FOPTD (a second pole far faster than the sample, the same response):
        # the slow lag, the static gain and the delay plus the fast lag are the tank's
        lags = sorted(-1.0 / np.roots(m.den).real, reverse=True)
        assert lags[0] == pytest.approx(TANK.lags[0], rel=1e-4) and m.b0 / m.a0 == pytest.approx(TANK.K, rel=1e-4)
        assert m.L + sum(lags[1:]) == pytest.approx(TANK.L, abs=0.05) and sum(lags[1:]) < 0.01 * data.dt, m.describe()


def test_four_lags_soptd_is_not_pulled_into_the_rejected_delay():
    # 1/((s+1)(0.2s+1)(0.04s+1)(0.008s+1)): its integral-form SOPTD has a minimum at L = 0.69 s with a1 < 0 that
    # the simulation rejects for L = 0; the delay is then searched only in L = 0's basin (the equation error peaks
    # at 0.22 s between the two), so the integral form's fit has a positive gain and real stable poles (the
    # search window of L +- 0.62 s it had came back to 0.62 s and a gain b0 = -2); its static gain is 1 within 3 %
    # (at the delay's bound it misfits: R^2 0.99940 simulated, 2.3 % low). Structure auto compares it with the FOPTD
    # and its limit: the static gain within 2 % (the 0.5 % noise and the lags left out), and reports the unmodelled bound.
    from bench.quality import step_test
    from tuning import Unmodelled

    proc = TrueProcess("4 lags a=0.2", "higher-order", 1.0, (1.0, 0.2, 0.04, 0.008))
    data = step_test(proc)
    bounds = (0.0, float(data.t[-1]) / 8.0)
    fit = fit_axis(data, "soptd", delay_bounds=bounds, u_limit=None)
    m = fit.model
    assert m.b0 > 0 and m.a1 > 0 and m.a0 > 0, m.describe()
    assert m.b0 / m.a0 == pytest.approx(1.0, rel=0.03), m.describe()
    assert m.L < 0.2, m.describe()  # the lags it leaves out sum to 0.048 s, the next one is 0.2 s
    auto = fit_axis(data, "auto", delay_bounds=bounds, u_limit=None)
    # auto's SOPTD simulates the record at least as well as its FOPTD, the SOPTD's limit (a fast second pole)
    crit = auto.extra["criteria"]
    assert crit["soptd"]["fit_r2"] >= crit["foptd"]["fit_r2"] - 1e-9, crit
    assert auto.model.b0 / auto.model.a0 == pytest.approx(1.0, rel=0.02), auto.model.describe()
    # the unmodelled bound is reported on the fit auto keeps, the fallback's as the integral form's (on this record
    # the lags left out, 0.048 s in all against a delay of about 0.05 s, are not resolved: no richer fit is
    # significant, and the bound says so)
    bound = auto.extra.get("unmodelled")
    assert isinstance(bound, dict) and {"tau", "significant", "reference_lag", "ssr_ratio"} <= set(bound), bound
    um = Unmodelled.from_identification(bound, auto.model)
    assert (um.reference is not None) == bool(bound["significant"])


def test_robust_box_of_an_soptd_holds_its_static_gain():
    # 1/(s+1)^3's step test fitted as an SOPTD: b0 and a0 trade off (b0's own 95 % interval is wide), the static
    # gain b0/a0 is fixed to a few %. A (b0, L) box corner holds a0: its b0 interval is the static gain's as a fraction
    # of b0, so every corner's static gain is inside the static gain's 95 % interval (z = 1.96, to 1e-9)
    from bench.quality import step_test
    from identification import box_b0_interval

    data = step_test(TrueProcess("1/(s+1)^3", "higher-order", 1.0, (1.0, 1.0, 1.0), 0.0))
    fit = fit_axis(data, "soptd", delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None)
    m, ex = fit.model, fit.extra
    gain, se = ex["static_gain"], ex["static_gain_se"]
    lo, hi = box_b0_interval(m.b0, fit.b0_ci, ex)
    assert fit.b0_ci[0] <= lo < m.b0 < hi <= fit.b0_ci[1]
    assert hi - lo < 0.5 * (fit.b0_ci[1] - fit.b0_ci[0])  # (b0's own interval: the time scale's uncertainty)
    for b in (lo, hi):
        assert abs(b / m.a0 - gain) <= 1.959964 * se * (1 + 1e-9)
    # an FOPTD (no a1) keeps its own interval, and so does a model whose static gain is the less certain
    fo = fit_axis(data, "foptd", delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None)
    assert box_b0_interval(fo.model.b0, fo.b0_ci, fo.extra) == tuple(float(v) for v in fo.b0_ci)
    assert box_b0_interval(1.0, (0.99, 1.01), {"a1_ci": [0, 1], "static_gain": 1.0, "static_gain_se": 0.5}) == (0.99, 1.01)


def test_conditional_box_holds_the_other_parameters():
    # e^{-s}/(10 s + 1)^2's step test fitted by structure auto (an SOPTD, as the bench's user has it): its delay trades off against the lags, and the marginal
    # interval (the lags re-fitted) reaches 4.3 s for 1.0; with the lags held it is a few % of the delay: the box a
    # corner of which moves L alone. The FOPTD of e^{-s}/(s + 1):
    # and the held intervals are no wider than the marginal ones (to 1 %); they are about the fit, not the truth
    # (a slice of the joint region through the estimate)
    from bench.quality import step_test
    from identification.box import conditional_box

    slow = TrueProcess("soptd T=10", "lag-dominant", 1.0, (10.0, 10.0), 1.0)
    data = step_test(slow)
    fit = fit_axis(data, "auto", delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None)
    assert fit.model.a1 is not None and fit.L_ci[1] > 3.0
    (b_lo, b_hi), (l_lo, l_hi) = conditional_box(data, fit)
    assert l_lo < fit.model.L < l_hi and l_hi - l_lo < 0.1 * (fit.L_ci[1] - fit.L_ci[0])
    assert b_lo < fit.model.b0 < b_hi
    fo = TrueProcess("foptd T=1", "balanced", 1.0, (1.0,), 1.0)
    data = step_test(fo)
    fit = fit_axis(data, "foptd", delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None)
    (b_lo, b_hi), (l_lo, l_hi) = conditional_box(data, fit)
    m = fit.model
    assert b_lo < m.b0 < b_hi and l_lo < m.L < l_hi
    # with a0 held, b0 is the static gain's (b0/a0) measure: its interval is the static gain's scale, not b0's
    assert b_hi - b_lo < 0.5 * (fit.b0_ci[1] - fit.b0_ci[0])
    assert l_hi - l_lo <= 1.01 * (fit.L_ci[1] - fit.L_ci[0]) and b_hi - b_lo <= 1.01 * (fit.b0_ci[1] - fit.b0_ci[0])


def test_inverse_response_gets_a_reference_with_its_zero():
    # (1 - 2s)/(s+1)^3's step test: no FOPTD or SOPTD holds the right-half-plane zero, and a richer fit of lags only
    # did not either (no significant reference). The richer fit with a zero 1 - beta s does, and the data show its
    # undershoot: the reference carries a zero in the right half plane, of the order of the true one (0.5 rad/s,
    # within a factor 2: the fit lumps the lags), and the design reads it as a plant. A lag-only process
    # (1/(s+1)^4) gets no zero: there a zero only stands in for a delay, and the data show no undershoot.
    from bench.quality import step_test
    from tuning import Unmodelled

    nmp = TrueProcess("nmp a=2", "non-minimum-phase", 1.0, (1.0, 1.0, 1.0), 0.0, rhp_zeros=(2.0,))
    data = step_test(nmp)
    fit = fit_axis(data, "auto", delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None)
    um = fit.extra["unmodelled"]
    assert um["significant"] and um["reference_zero"] > 0 and um["weight"] is None, um
    assert 0.25 < 1.0 / um["reference_zero"] < 1.0
    ref = Unmodelled.from_identification(um, fit.model).reference
    assert ref is not None and len(ref[0]) == len(fit.model.num) + 1
    assert np.all(np.real(np.roots(ref[0])) > 0)  # the zero in the right half plane
    lag_only = TrueProcess("ex2 1/(s+1)^4", "paper", 1.0, (1.0, 1.0, 1.0, 1.0), 0.0)
    data = step_test(lag_only)
    fit = fit_axis(data, "auto", delay_bounds=(0.0, float(data.t[-1]) / 8.0), u_limit=None)
    assert fit.extra["unmodelled"]["reference_zero"] == 0.0
