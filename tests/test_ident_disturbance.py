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
from scipy import stats

from testkit.closedloop import closed_loop, identify, random_case

N_CASES = 24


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
