"""PX4's cascade numerics with the motor lag, the refinement on the cascade, and the margin floors of --ms-max.

Numerics only (no vehicle): the figures are first principles (the lag's frequency response, the
circle of radius 1/Ms about -1, the steady state of the integral) with their tolerances stated.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from assistant.vehicles.cascade_session import _lagged
from tuning import cascade
from tuning.search import margins_of_ms

PLANT = {"b0": 112.0, "a0": 1.0, "L": 0.006, "lag": 0.05}  # SIH roll: 4 L T_MAX/(sqrt2 I), KDW/I, motor lag
DEFAULTS = cascade.CascadeGains(ang_p=4.0, P=0.15, I=0.2, D=0.003, filt_d_hz=20.0, imax=0.3,
                                rate_max=math.radians(220.0))
FORM = cascade.PX4


def test_lag_is_a_first_order_factor_of_the_loop():
    w = np.logspace(-1, 2.5, 50)
    with_lag = cascade.loop_response(PLANT, DEFAULTS, FORM, w)
    without = cascade.loop_response({**PLANT, "lag": 0.0}, DEFAULTS, FORM, w)
    np.testing.assert_allclose(with_lag / without, 1.0 / (1.0 + 1j * w * 0.05), rtol=1e-12)


def test_discrete_lag_converges_to_the_continuous_one():
    # below a tenth of the Nyquist rate the sampled loop (ZOH, sample delays) is the continuous one within 5 %
    w = np.logspace(-0.5, math.log10(0.1 * math.pi * FORM.loop_hz), 40)
    d = cascade.discrete_loop_response(PLANT, DEFAULTS, FORM, w)
    c = cascade.loop_response({**PLANT, "L": PLANT["L"] + 1.5 * FORM.dt}, DEFAULTS, FORM, w)  # 1.5 periods: ZOH + read
    np.testing.assert_allclose(np.abs(d / c), 1.0, atol=0.05)


def test_simulated_lag_is_the_sampled_filter():
    # open loop (all gains 0, a0 = 0): each period the rate grows by b0 dt times the lagged input, which after
    # n periods of a unit step is 1 - (1 - alpha)^n = 1 - e^(-n dt / lag): the sampled first-order lag, exactly
    g = cascade.CascadeGains(ang_p=0.0, P=0.0, I=0.0, D=0.0)
    plant = {**PLANT, "L": 0.0, "a0": 0.0}
    sim = cascade.simulate(plant, g, FORM, t_end=0.5, dist=0.01, t_dist=0.1, t_off=0.5)
    lagged = np.diff(sim.rate) / (plant["b0"] * FORM.dt * 0.01)
    first = int(np.argmax(lagged > 0))
    n = np.arange(1, 40)
    np.testing.assert_allclose(lagged[first + n - 1], 1.0 - np.exp(-n * FORM.dt / 0.05), rtol=1e-9)


def test_lagged_input_matches_the_filter():
    t = np.arange(0, 1.0, 0.004)
    u = (t >= 0.2).astype(float)
    y = _lagged(t, u, 0.05)
    assert y[0] == 0.0 and y[-1] == pytest.approx(1.0, abs=1e-6)
    k = int(round((0.2 + 0.05) / 0.004))
    assert y[k] == pytest.approx(1.0 - math.exp(-1.0), abs=0.02)  # one time constant after the step


@pytest.mark.parametrize("ms", [1.4, 2.0, 3.53])
def test_margin_floors_of_an_ms_bound(ms):
    pm, gm = margins_of_ms(ms)
    # the Nyquist curve outside the circle of radius 1/Ms about -1: at |L| = 1 the distance to -1 is 2 sin(PM/2)
    assert 2.0 * math.sin(math.radians(pm) / 2.0) == pytest.approx(1.0 / ms, rel=1e-12)
    assert 1.0 - 1.0 / gm == pytest.approx(1.0 / ms, rel=1e-12)  # the crossing of the negative real axis
    with pytest.raises(ValueError, match="ms_max"):
        margins_of_ms(1.0)


def test_session_floors_follow_a_given_ms_max_unless_given():
    from cli.cmd_tune import margin_floors

    base = {"pm_min": 30.0, "gm_min": 1.6, "ms_max": 3.53}
    pm, gm = margin_floors({**base, "given": frozenset({"ms_max"})})
    assert pm == pytest.approx(margins_of_ms(3.53)[0]) and pm < 17.0
    assert gm == pytest.approx(3.53 / 2.53)
    assert margin_floors({**base, "given": frozenset({"ms_max", "pm_min"})})[0] == 30.0  # the user's own floor
    assert margin_floors({**base, "ms_max": 1.4, "given": frozenset({"ms_max"})}) == (30.0, 1.6)  # tighter already
    assert margin_floors({**base, "given": frozenset()}) == (30.0, 1.6)  # the default Ms: the defaults


def test_refine_meets_its_limits_and_beats_the_start():
    corners = tuple({**PLANT, "b0": PLANT["b0"] * f} for f in (0.95, 1.05))
    test = cascade.TestShape(dist=0.08)
    iae0, iaed0, _ = test.run(cascade.RatePlant.of(PLANT), DEFAULTS, FORM)
    noise0 = cascade.noise_gain(PLANT, DEFAULTS, FORM)
    limits = cascade.RefineLimits(ms_max=2.5, pm_min_deg=margins_of_ms(2.5)[0], gm_min=1.5, dm_min_s=0.005,
                                  noise_max=noise0, iae_max=iae0)
    bounds = {"ang_p": (0.0, 12.0), "P": (0.01, 0.6), "I": (0.0, 2.0), "D": (0.0, 0.01)}
    r = cascade.refine(PLANT, {"current": DEFAULTS}, FORM, limits=limits, bounds=bounds, test=test, plants=corners,
                       max_evals=200)
    assert r.feasible
    for q in (PLANT, *corners):  # the full-grid margins, not only the search's 600 points (0.5 % for the grid)
        m = cascade.margins(q, r.gains, FORM, discrete=True)
        assert m.Ms <= 2.5 * 1.005 and m.GM >= 1.5 / 1.005
    assert r.IAE <= iae0 * (1 + 1e-9) and r.IAE_d < iaed0
    assert cascade.noise_gain(PLANT, r.gains, FORM) <= noise0 * 1.005
    # a loop with integral action holds IAE_d >= 1/(K I ang_p) per unit torque (equal when it does not overshoot)
    assert r.IAE_d >= 0.9 / (r.gains.K * r.gains.I * r.gains.ang_p)


@pytest.mark.parametrize("share", [None, 0.8])
def test_pipeline_refines_under_the_users_noise_max(share):
    """``--noise-max`` on PX4 is the refined loop's ``max|C_w S|`` (the pipeline's ``noise_max``); without it, the
    gains in force's noise gain bounds the refinement. 0.5 % for the search's coarser frequency grid."""
    from types import SimpleNamespace

    from assistant.vehicles.cascade_session import CascadePipeline
    from assistant.vehicles.px4.firmware import PX4_FIRMWARE
    from assistant.vehicles.px4.flight import Px4Plan
    from assistant.vehicles.px4.parameters import firmware_defaults
    from tuning.search import Constraints

    current = {**firmware_defaults(), "IMU_GYRO_CUTOFF": 0.0, "IMU_DGYRO_CUTOFF": 20.0, "IMU_INTEG_RATE": 250.0}
    vehicle = SimpleNamespace(current=current, mapped={}, plan=Px4Plan(), quality=None)
    form = PX4_FIRMWARE.form("roll", current)
    gains = PX4_FIRMWARE.to_gains("roll", current)
    noise0 = cascade.noise_gain(PLANT, gains, form)
    cap = None if share is None else share * noise0
    pipe = CascadePipeline(vehicle, PX4_FIRMWARE, noise_max=cap)
    pipe.rate_models["roll"] = dict(PLANT)
    pipe.disturbance_eq["roll"] = 0.08
    c = Constraints(ms_max=2.5, pm_min_deg=margins_of_ms(2.5)[0], gm_min=1.5, dm_min_s=0.005)
    r = pipe._refine("roll", SimpleNamespace(gains=gains), form, c, None,  # no box: the nominal plant only
                     pipe.refine_ms_max("roll", c, None))
    assert r is not None and r.feasible
    assert r.noise <= (noise0 if cap is None else cap) * 1.005
