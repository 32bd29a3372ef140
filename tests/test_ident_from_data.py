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
        assert m.order == 1, m.describe()
        assert m.L == pytest.approx(TANK.L, abs=0.05) and m.b0 / m.a0 == pytest.approx(TANK.K, rel=1e-4)
        assert 1.0 / m.a0 == pytest.approx(TANK.lags[0], rel=1e-4)
