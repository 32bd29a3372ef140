"""Unrecorded input disturbances: the truth table of the issue.

Closed-loop logs of ``b0/s^2 e^{-Ls}`` under a stabilising discrete PID, written as a user's CSV would
be (``t, u, y``: no set-point column, no disturbance column), with a constant input bias, set-point steps
and 0-3 load steps of random size and time that the log does not record, white noise and 0.04 deg
quantization like the rig. The closed loop is simulated with scipy: the plant's and the PID's state-space
models are discretised exactly (zero-order hold, ``scipy.signal.cont2discrete``), the fractional part of
the delay as two held sub-intervals per sample.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal, stats

from identification import StepData, find_steps, fit_axis
from test_ident_closedloop import QUANT, default_pid

N_CASES = 24


def _zoh(a, b, h):
    """Exact ZOH matrices ``(Ad, Bd)`` of ``x' = a x + b u`` over ``h`` s (scipy)."""
    c = np.zeros((1, a.shape[0]))
    ad, bd, *_ = signal.cont2discrete((a, b, c, np.zeros((1, 1))), h, method="zoh")
    return ad, bd


NOISE = math.radians(0.02)  # rad, white measurement noise on top of the 0.04 deg quantization


def closed_loop(b0, L, *, t_end=60.0, dt=0.01, bias=0.0, loads=(), setpoints=(), noise_std=NOISE,
                quant=QUANT, seed=0, pid=None):
    """Closed-loop data of ``b0/s^2 e^{-Ls}``: ``loads`` ``[(t, volts), ...]`` and ``bias`` (V) act at the plant
    input before the delay and are not logged; ``setpoints`` ``[(t, rad), ...]`` (held) are not logged either.

    The PID is ``Kp (beta r - y + (r - y)/(Ti s) - Td s/(N Td s + 1) y)`` with the gains of
    ``default_pid(b0, L)`` (or ``pid``), discretised by ZOH of its state-space form.
    """
    rng = np.random.default_rng(seed)
    g = pid or default_pid(b0, L)
    n = int(round(t_end / dt)) + 1
    t = dt * np.arange(n)
    r = np.zeros(n)
    for ts, level in sorted(setpoints):
        r[t >= ts] = level
    d = np.full(n, bias)
    for ts, volts in loads:
        d[t >= ts] += volts
    # plant x = [angle, rate]
    a_p, b_p = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [b0]])
    m = int(math.floor(L / dt + 1e-12))
    eps = L - m * dt
    # over [t_k, t_k+1) the plant gets the input of sample k-m-1 for eps s, then that of k-m
    sub = [(lag, _zoh(a_p, b_p, h)) for lag, h in ((m + 1, eps), (m, dt - eps)) if h > 1e-12]
    # controller states: integral of the error, derivative filter state (Td s/(N Td s + 1) = (1/N)(1 - 1/(N Td s + 1)))
    tf = g["N"] * g["Td"]
    a_c = np.array([[0.0, 0.0], [0.0, -1.0 / tf]])
    b_c = np.array([[1.0 / g["Ti"], 0.0], [0.0, 1.0 / tf]])  # inputs [e, y]
    c_full = np.zeros((1, 2))
    ad_c, bd_c, *_ = signal.cont2discrete((a_c, b_c, c_full, np.zeros((1, 2))), dt, method="zoh")
    x_p, x_c = np.zeros(2), np.zeros(2)
    applied = np.zeros(n)
    u_log, y_log = np.zeros(n), np.zeros(n)
    noise = noise_std * rng.standard_normal(n)
    for k in range(n):
        meas = x_p[0] + noise[k]
        meas = quant * round(meas / quant) if quant > 0 else meas
        y_log[k] = meas
        deriv = (g["Td"] / tf) * (meas - x_c[1])  # Td s/(N Td s + 1) y = (Td/tf)(y - low-passed y)
        u = g["Kp"] * (g["beta"] * r[k] - meas + x_c[0] - deriv)
        x_c = ad_c @ x_c + bd_c @ np.array([r[k] - meas, meas])
        u_log[k] = u
        applied[k] = u + d[k]
        for lag, (ad, bd) in sub:
            x_p = ad @ x_p + bd[:, 0] * (applied[k - lag] if k >= lag else 0.0)
    return StepData(t=t, u=u_log, y=y_log, axis="roll", source="synthetic, unrecorded disturbances")


def random_case(seed):
    """One row of the truth table: plant, bias, set-point steps and 0-3 load steps, all seeded."""
    rng = np.random.default_rng(1000 + seed)
    b0 = float(np.exp(rng.uniform(np.log(0.05), np.log(0.5))))
    L = float(rng.uniform(0.03, 0.2))
    bias = float(rng.uniform(-0.5, 0.5))
    times = np.cumsum(rng.uniform(4.0, 8.0, size=12)) - 2.0
    setpoints = [(float(ts), math.radians(float(rng.uniform(-8.0, 8.0)))) for ts in times if ts < 58.0]
    n_loads = seed % 4  # 0, 1, 2, 3 in turn: six cases each
    loads = [(float(rng.uniform(5.0, 55.0)), float(rng.choice([-1, 1]) * rng.uniform(0.5, 3.0))) for _ in range(n_loads)]
    return dict(b0=b0, L=L, bias=bias, setpoints=setpoints, loads=loads, seed=seed)


def identify(case):
    """What ``mavtune identify log.csv`` does: windows found without a set-point, then the default fit."""
    data = closed_loop(case["b0"], case["L"], bias=case["bias"], loads=case["loads"], setpoints=case["setpoints"],
                       seed=case["seed"])
    return data, fit_axis(data, None, find_steps(data) or None)


def test_generator_is_the_plant_it_claims():
    # Open loop, no noise: a 1 V bias from t = 0 moves the angle by b0 (t - L)^2 / 2 after the delay (exact ZOH).
    b0, L = 0.3, 0.055
    data = closed_loop(b0, L, t_end=1.0, bias=1.0, noise_std=0.0, quant=0.0, pid=dict(Kp=0.0, Ti=1.0, Td=0.1, N=0.1, beta=0.0))
    expected = 0.5 * b0 * np.maximum(data.t - L, 0.0) ** 2
    np.testing.assert_allclose(data.y, expected, atol=1e-12)


def test_generator_closed_loop_holds_the_setpoint():
    # Under load steps the loop still settles (integral action): within 0.5 deg of the set-point 4 s after each change.
    data = closed_loop(0.169, 0.0722, t_end=30.0, bias=0.3, loads=[(12.0, -2.0)], setpoints=[(2.0, math.radians(5))])
    for t_check in (10.0, 29.0):
        k = int(t_check / 0.01)
        assert abs(data.y[k] - math.radians(5)) < math.radians(0.5)


@pytest.fixture(scope="module")
def table():
    rows = []
    for seed in range(N_CASES):
        case = random_case(seed)
        _, fit = identify(case)
        rows.append((case, fit))
    return rows


def test_truth_table_b0_within_3_percent_and_L_within_10_ms(table):
    # The acceptance: on at least 90 % of the 24 seeded cases (22 of 24).
    good = [abs(f.model.b0 / c["b0"] - 1) < 0.03 and abs(f.model.L - c["L"]) < 0.010 for c, f in table]
    report = "\n".join(f"seed {c['seed']:2d} loads {len(c['loads'])}: b0 {f.model.b0:.4g}/{c['b0']:.4g} L {f.model.L:.4f}/{c['L']:.4f} "
                       f"steps found {len(f.disturbances)}" for c, f in table)
    assert sum(good) >= math.ceil(0.9 * N_CASES), report


def test_truth_table_intervals_cover_at_their_rate(table):
    # 95 % intervals over 24 cases: for b0 and for L the observed rate must lie in the binomial 99.9 % range of a
    # true 95 % (>= 19 of 24; measured 23-24 for both, and 94 % for L over 120 such fits with other noise seeds).
    need = stats.binom.ppf(0.001, N_CASES, 0.95)
    cover_b0 = sum(f.b0_ci[0] <= c["b0"] <= f.b0_ci[1] for c, f in table)
    cover_L = sum(f.L_ci[0] <= c["L"] <= f.L_ci[1] for c, f in table)
    assert cover_b0 >= need, cover_b0
    assert cover_L >= need, cover_L
    assert cover_b0 < N_CASES or cover_L < N_CASES  # not absurdly wide either


def test_truth_table_intervals_are_narrow(table):
    # Coverage alone is met by wide intervals. 60 s of 100 Hz with 0.02 deg noise pin L to a fraction of the
    # 10 ms sample time: the median 95 % half-width must be below 2 ms (a fifth of the 10 ms the fit must meet;
    # measured 0.5 ms) and that of b0 below 0.5 % (a sixth of the 3 %; measured 0.02 %).
    half_L = np.median([(f.L_ci[1] - f.L_ci[0]) / 2.0 for _, f in table])
    half_b0 = np.median([(f.b0_ci[1] - f.b0_ci[0]) / 2.0 / f.model.b0 for _, f in table])
    assert half_L < 0.002, half_L
    assert half_b0 < 0.005, half_b0


def test_truth_table_load_steps_found(table):
    # Each true load step is matched by a found one within 0.1 s (after the plant's delay) and 10 % of its size,
    # in at least 90 % of the load steps (measured 36 of 36); no case with no load step reports one (measured:
    # no step found that is not in the log).
    matched = total = 0
    for c, f in table:
        for ts, volts in c["loads"]:
            total += 1
            matched += any(abs(d.t - (ts + c["L"])) < 0.1 and abs(d.size - volts) < 0.1 * abs(volts) for d in f.disturbances)
        if not c["loads"]:
            assert not f.disturbances, (c, f.disturbances)
    assert matched >= 0.9 * total, (matched, total)
