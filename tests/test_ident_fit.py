"""fit_axis on seeded synthetic closed-loop data (testkit/closedloop.py).

Tolerances: the issue's "done when" for the rig (b0 within 3 %, L within
10 ms) is used for every truth-table case; interval coverage is checked by
Monte Carlo against binomial limits.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal, stats

from identification import IdentificationError, NotIdentifiableError, PlantModel, StepData, find_steps, fit_axis
from testkit.closedloop import RIG_B0, RIG_L, RIG_PID, simulate

NOISE = math.radians(0.02)  # rad, white measurement noise on top of the 0.04 deg quantization


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rig_model_within_3_percent_and_10_ms(seed):
    # The paper's rig 0.1/s^2 e^{-0.12 s} under its LQR-synth PID, quantized and noisy, unknown 0.3 V bias,
    # a logged -5 V disturbance step at 31 s (as in Section VI) and set-point steps of 5 deg.
    data = simulate(RIG_B0, RIG_L, t_end=60.0, noise_std=NOISE, bias=0.3, d_step=-5.0, pid=RIG_PID, seed=seed)
    fit = fit_axis(data)
    assert fit.warnings == []
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.03)  # issue: within 3 %
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.010)  # issue: within 10 ms
    np.testing.assert_allclose(fit.extra["bias"], [0.3], atol=0.05)  # V; bias se ~0.01 V
    assert fit.b0_ci[0] < fit.model.b0 < fit.b0_ci[1] and fit.L_ci[0] <= fit.model.L < fit.L_ci[1]
    assert fit.fit_r2 > 0.999
    assert fit.model.structure.value == "di" and PlantModel.from_dict(fit.to_dict()) == fit.model


@pytest.mark.parametrize("b0", [0.02, 0.1, 0.5, 2.0])
@pytest.mark.parametrize("L", [0.0, 0.055, 0.173, 0.3])  # 0.055 and 0.173 s: not multiples of the 10 ms sample time
def test_truth_table(b0, L):
    # Each case under its own stabilising PID; quantization + noise; 40 s of 100 Hz data.
    data = simulate(b0, L, t_end=40.0, noise_std=NOISE, bias=0.1, seed=int(1000 * b0 + 100 * L))
    fit = fit_axis(data)
    np.testing.assert_allclose(fit.model.b0, b0, rtol=0.03)  # issue: within 3 %
    np.testing.assert_allclose(fit.model.L, L, atol=0.010)  # issue: within 10 ms


def _coverage(n_runs, **kw):
    hits_b0 = hits_L = 0
    for seed in range(n_runs):
        fit = fit_axis(simulate(RIG_B0, RIG_L, t_end=30.0, pid=RIG_PID, bias=0.2, seed=seed, **kw))
        hits_b0 += fit.b0_ci[0] <= RIG_B0 <= fit.b0_ci[1]
        hits_L += fit.L_ci[0] <= RIG_L <= fit.L_ci[1]
    return hits_b0 / n_runs, hits_L / n_runs


def test_interval_coverage_is_about_95_percent():
    # 80 runs; for a true 95 % rate the binomial 99.9 % range of the observed rate is about [0.85, 1.0].
    n = 80
    lo = stats.binom.ppf(0.0005, n, 0.95) / n
    cover_b0, cover_L = _coverage(n, noise_std=math.radians(0.05))
    assert lo <= cover_b0 <= 1.0 and lo <= cover_L <= 1.0, (cover_b0, cover_L)
    assert cover_b0 < 1.0 or cover_L < 1.0  # not absurdly wide either


def test_standard_errors_follow_the_spread_with_coloured_noise():
    # AR(1) noise (coefficient 0.9, correlation time ~10 samples): the HAC standard errors stay within a factor
    # 1.6 of the Monte Carlo spread (white-noise formulas would be ~4x too small). The closed loop feeds the
    # coloured noise back into u, which biases L by about one standard error (~3.5 ms measured, limit 6 ms).
    fits = [fit_axis(simulate(RIG_B0, RIG_L, t_end=30.0, pid=RIG_PID, noise_std=math.radians(0.05), ar_noise=0.9, seed=s)) for s in range(30)]
    b0 = np.array([f.model.b0 for f in fits])
    L = np.array([f.model.L for f in fits])
    se_b0 = np.median([f.extra["b0_se"] for f in fits])
    se_L = np.median([f.extra["L_se"] for f in fits])
    assert 1 / 1.6 < se_b0 / b0.std() < 1.6
    assert 1 / 1.6 < se_L / L.std() < 1.6
    assert abs(L.mean() - RIG_L) < 0.006 and abs(b0.mean() / RIG_B0 - 1) < 0.01


def test_saturation_is_modelled():
    # 10 deg steps with full proportional set-point weight (beta = 1: a 20 V kick) saturate the 10 V actuator;
    # the logged u is the unclipped command and the fit clips it as the plant did.
    pid = dict(RIG_PID, beta=1.0)
    data = simulate(RIG_B0, RIG_L, t_end=40.0, amplitude=math.radians(10.0), noise_std=NOISE, pid=pid, seed=4)
    assert np.mean(np.abs(data.u) >= 10.0) > 0.02
    fit = fit_axis(data)
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.03)
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.010)
    unclipped = fit_axis(data, u_limit=None)  # the check can fail: ignoring the limit is visibly worse
    assert unclipped.fit_r2 < fit.fit_r2


def test_saturated_throughout_is_not_identifiable():
    t = np.arange(0.0, 10.0, 0.01)
    data = StepData(t, 10.0 + 0.5 * np.abs(np.sin(t)), 0.05 * t * t)  # always at or beyond the 10 V limit
    with pytest.raises(NotIdentifiableError, match="saturated"):
        fit_axis(data)


def test_no_excitation_and_too_short():
    t = np.arange(0.0, 10.0, 0.01)
    with pytest.raises(NotIdentifiableError, match="no excitation"):
        fit_axis(StepData(t, np.full_like(t, 0.5), 0.025 * t * t))
    short = simulate(t_end=0.1)
    with pytest.raises(NotIdentifiableError, match="too short"):
        fit_axis(short)


def test_delay_at_search_bound_warns_and_strict_raises():
    data = simulate(0.1, 0.3, t_end=40.0, noise_std=NOISE, seed=3)
    fit = fit_axis(data, delay_bounds=(0.0, 0.2))
    assert any("search bound" in w for w in fit.warnings)
    with pytest.raises(NotIdentifiableError, match="search bound"):
        fit_axis(data, delay_bounds=(0.0, 0.2), strict=True)


def test_windows_from_find_steps():
    # Windows start `pre` = 0.5 s before each set-point step (1, 11, 21, ... s), to one sample.
    data = simulate(RIG_B0, RIG_L, t_end=60.0, noise_std=NOISE, bias=0.3, d_step=-5.0, pid=RIG_PID, seed=5)
    windows = find_steps(data)
    np.testing.assert_allclose([w[0] for w in windows], [0.5, 10.5, 20.5, 30.5, 40.5, 50.5], atol=0.011)
    fit = fit_axis(data, window=windows)
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.03)
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.010)
    assert len(fit.extra["bias"]) == len(windows)  # one bias per window: the -5 V step is logged in d
    np.testing.assert_allclose(fit.extra["bias"], 0.3, atol=0.1)


def test_find_steps_without_setpoint_uses_excitation():
    import dataclasses

    data = simulate(RIG_B0, RIG_L, t_end=30.0, quant=0.0, pid=RIG_PID, period=10.0)
    quiet = dataclasses.replace(data, r=None)
    windows = find_steps(quiet)
    assert windows and windows[0][0] <= 1.0 < windows[0][1]  # the first step at 1 s is inside the first window


def _open_loop(num, den, L, *, seed, t_end=40.0, dt=0.01):
    # Stable plant, square-wave input with random switching, delay a multiple of dt, exact ZOH discretisation.
    rng = np.random.default_rng(seed)
    n = int(t_end / dt)
    u = np.repeat(rng.choice([-1.0, 1.0], size=n // 100 + 1), 100)[:n]
    sysd = signal.cont2discrete((num, den), dt, method="zoh")
    m = int(round(L / dt))
    u_del = np.concatenate([np.zeros(m), u[: n - m]])
    y = signal.dlsim((np.ravel(sysd[0]), sysd[1], dt), u_del)[1].ravel()
    return StepData(dt * np.arange(n), u, y + rng.normal(0.0, 1e-3 * np.ptp(y), n))


@pytest.mark.parametrize(
    "num, den, L, expected",
    [
        ([2.0], [1.0, 0.5], 0.1, "foptd"),  # b0 = 2, a0 = 0.5
        ([3.0], [1.0, 2.0, 1.5], 0.2, "soptd"),  # b0 = 3, a1 = 2, a0 = 1.5
    ],
)
def test_auto_picks_the_true_structure(num, den, L, expected):
    data = _open_loop(num, den, L, seed=7)
    fit = fit_axis(data, "auto", u_limit=None)
    assert fit.extra["structure_choice"] == expected, fit.extra["reason"]
    assert "lowest BIC" in fit.extra["reason"] and {"foptd", "soptd"} <= set(fit.extra["criteria"])
    # a double integrator fitted to a stable first-order plant may come out with a negative gain: refused, not ranked
    assert "di" in fit.extra["criteria"] or any("di not fitted" in w for w in fit.warnings)
    np.testing.assert_allclose(fit.model.b0, num[0], rtol=0.03)  # 0.1 % noise: a few tenths of a percent expected
    np.testing.assert_allclose(fit.model.a0, den[-1], rtol=0.03)
    np.testing.assert_allclose(fit.model.L, L, atol=0.010)


def test_auto_keeps_the_double_integrator_on_rig_data():
    data = simulate(RIG_B0, RIG_L, t_end=40.0, noise_std=NOISE, pid=RIG_PID, seed=8)
    fit = fit_axis(data, "auto")
    assert fit.extra["structure_choice"] == "di", fit.extra["reason"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(structure="pid"), "structure"),
        (dict(window=(5.0, 1.0)), "window"),
        (dict(window=(100.0, 200.0)), "outside"),
        (dict(delay_bounds=(0.3, 0.1)), "delay_bounds"),
        (dict(confidence=1.5), "confidence"),
        (dict(u_limit=-1.0), "u_limit"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, match):
    data = simulate(t_end=5.0)
    with pytest.raises(IdentificationError, match=match):
        fit_axis(data, **kwargs)
    assert issubclass(IdentificationError, ValueError)


@pytest.mark.parametrize("structure", ["di", "soptd"])
def test_model_response_reproduces_noise_free_data(structure):
    # Without noise and quantization the simulated model output equals the data to rounding: the simulation of
    # the held, delayed input is exact (measured max error 5e-15 rad for di, 5e-13 for soptd; 1e-10 allowed).
    from identification import model_response

    data = simulate(RIG_B0, RIG_L, t_end=20.0, quant=0.0, bias=0.3, pid=RIG_PID, seed=0)
    fit = fit_axis(data, structure)
    t, y_model = model_response(data, fit)
    assert t.size > 0.9 * len(data)
    np.testing.assert_allclose(y_model, np.interp(t, data.t, data.y), atol=1e-10)


def test_plot_writes_a_png(tmp_path):
    from identification.plot import plot_fits

    data = simulate(RIG_B0, RIG_L, t_end=12.0, noise_std=NOISE, pid=RIG_PID, seed=1)
    fit = fit_axis(data)
    out = plot_fits({"roll": data}, {"roll": fit}, tmp_path / "fit.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unlogged_bias_step_is_found_and_estimated():
    # A -3 V input disturbance from 30.5 s that the log does not record (d dropped). It reaches the angle after
    # the plant's delay, so the model sees it at 30.5 + 0.12 s. One window over everything: the step is found
    # (time within 10 ms, size within 0.05 V; standard errors ~0.4 ms / ~0.001 V) and the model stays within
    # 3 % / 10 ms. Before the disturbance model the same fit gave R^2 0.39.
    import dataclasses

    full = simulate(RIG_B0, RIG_L, t_end=60.0, noise_std=NOISE, d_step=-3.0, d_time=30.5, pid=RIG_PID, seed=9)
    data = dataclasses.replace(full, d=None)
    single = fit_axis(data)
    np.testing.assert_allclose(single.model.b0, RIG_B0, rtol=0.03)
    np.testing.assert_allclose(single.model.L, RIG_L, atol=0.010)
    assert len(single.disturbances) == 1 and single.extra["disturbance_choice"]["count"] == 1
    step = single.disturbances[0]
    np.testing.assert_allclose(step.t, 30.5 + RIG_L, atol=0.010)  # s
    np.testing.assert_allclose(step.size, -3.0, atol=0.05)  # V
    assert single.fit_r2 > 0.999 and not single.warnings
    # Disturbance modelling off: the same data give a negative gain, refused with the cause named.
    with pytest.raises(NotIdentifiableError, match=r"not positive.*unmodelled input change near t = 30\.6"):
        fit_axis(data, disturbances=0)
    # Windows from find_steps: each window has its own bias, which absorbs the step where a window starts at it.
    windows = find_steps(data)
    fit = fit_axis(data, window=windows)
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.03)
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.010)
    total = np.array(fit.extra["bias"])
    for d in fit.disturbances:  # a step found inside a window adds to that window's bias from its time on
        total[[i for i, (t0, t1) in enumerate(fit.extra["windows"]) if t0 < d.t < t1]] += d.size
    np.testing.assert_allclose(total, [0, 0, 0, -3, -3, -3], atol=0.1)  # V


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_lost_samples_are_bridged_not_held(seed):
    # 5 % of the samples lost (as over a lossy telemetry link), noise-free so only the gaps matter.
    # Holding the input through a gap delays its changes: b0 off by up to 1.4 %, L by 1.4 ms
    # (seed 1); interpolating the missing input steps keeps both at the lossless accuracy.
    data = simulate(RIG_B0, RIG_L, t_end=30.0, noise_std=0.0, quant=0.0, bias=0.3, d_step=-5.0, d_time=21.0,
                    pid=RIG_PID, seed=0)
    keep = np.random.default_rng(seed).random(data.t.size) >= 0.05
    keep[[0, -1]] = True
    lossy = StepData(t=data.t[keep], u=data.u[keep], y=data.y[keep], r=data.r[keep], d=data.d[keep],
                     axis="roll", source="synthetic, 5 % lost")
    fit = fit_axis(lossy)
    np.testing.assert_allclose(fit.model.b0, RIG_B0, rtol=0.005)  # lossless: < 0.03 %
    np.testing.assert_allclose(fit.model.L, RIG_L, atol=0.001)  # s; lossless: < 0.1 ms


def test_hac_covariance_does_not_drop_a_weak_direction_of_badly_scaled_columns():
    """The covariance is equivariant under column scaling, ``cov(J D) = D^-1 cov(J) D^-1``: a Jacobian whose columns
    differ by 1e8 in scale (an SOPTD's b0 and a0 beside a delay in s) and that has a weakly determined direction
    (two columns equal but for 1e-5 of one) gives that direction's large variance, not the 1e-15 cut of an unscaled
    pseudo-inverse (which reported an undetermined b0 as 0.2 % uncertain)."""
    from identification.uncertainty import hac_covariance

    rng = np.random.default_rng(0)
    n = 2000
    a, b, c = rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n)
    jac = np.column_stack([a, a + 1e-5 * c, b])
    resid = 0.01 * rng.standard_normal(n)
    d = np.array([1e-4, 1e-4, 1e4])
    cov, bw = hac_covariance(jac, resid)
    cov_s, _ = hac_covariance(jac * d, resid, bandwidth=bw)
    np.testing.assert_allclose(cov_s, cov / d[:, None] / d[None, :], rtol=1e-4)  # cond(J) 1e5: digits lost
    # the weak direction: the first two coefficients' difference is known to 0.01 / (1e-5 sqrt(n)) = 22, each of them
    # to about as much (within 30 %: the noise's sample)
    assert 0.7 * 22.4 < np.sqrt(cov[0, 0]) < 1.3 * 22.4, cov
    # unscaled, pinv's cut drops it on the scaled Jacobian (the cut the fit had)
    assert np.sqrt(np.linalg.pinv((jac * d).T @ (jac * d))[0, 0]) * 0.01 * d[0] < 1.0
