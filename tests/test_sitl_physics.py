"""Calibration of the Hover SITL against the paper's model, in process (no MAVLink needed here).

The vehicle-level checks over MAVLink are in test_sitl_mavlink.py and test_sitl_closed_loop.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import least_squares

from sitl.controller import AxisController, PIDGains
from sitl.param_table import DEFAULT_GAINS
from sitl.physics import HoverConstants, HoverPhysics, mix
from sitl.vehicle import Vehicle

B0 = 0.1  # paper Section VI: G(s) = 0.1/s^2 e^{-0.12 s}
L = 0.12


def open_loop_step(axis: int, volts: float, t_end: float, **constants):
    """Armed vehicle with Kp = 0 (no feedback); a disturbance step is the plant input."""
    v = Vehicle(seed=3, constants=HoverConstants(**constants))
    ax = ("RLL", "PIT", "YAW")[axis]
    v.set_param(f"HOV_{ax}_KP", 0.0)
    v.arm(True)
    v.set_disturbance(axis, volts)
    n = int(round(t_end / v.dt))
    t = np.empty(n)
    y = np.empty(n)
    for k in range(n):
        s = v.step()
        t[k] = s.t
        y[k] = (s.roll, s.pitch, s.yaw)[axis]
    return t, y


def fit_double_integrator(t, y, volts):
    """Least-squares b0, L of y = b0 volts (t - L)^2 / 2 for t > L."""
    def resid(p):
        b0, lag = p
        return b0 * volts * np.maximum(t - lag, 0.0) ** 2 / 2 - y

    return least_squares(resid, [0.05, 0.05]).x


@pytest.mark.parametrize("axis, b0_expected", [(0, B0), (1, B0), (2, 0.05)])
def test_open_loop_step_identifies_as_paper_model(axis, b0_expected):
    # 1.2 s of a 0.5 V step: the angle stays well inside the stops and the linear range.
    t, y = open_loop_step(axis, 0.5, 1.2)
    # The input samples u_k act through a zero-order hold: as a continuous signal
    # the step starts half a sample before t = 0.
    b0, lag = fit_double_integrator(t + 0.005, y, 0.5)
    # Tolerances: friction (0.002/s) and the pendulum (0.002/s^2) bend the parabola
    # by well under 1 % over 1.2 s; encoder noise and quantization add about 1 %. The motor lag tau = 0.055 s counts fully as delay in the
    # frequency domain (crossover), but in a step fit its tau^2/2 offset makes the
    # delay read about 0.113 s: 0.01 s covers that.
    assert_allclose(b0, b0_expected, rtol=0.03)
    assert_allclose(lag, L, atol=0.01)


def test_delay_budget_adds_to_paper_delay():
    c = HoverConstants()
    dt = 0.01
    # motor lag + transport + one-step computation delay + half-sample ZOH
    assert_allclose(c.motor_tau + c.transport_steps * dt + dt + dt / 2, L, atol=1e-12)
    assert_allclose(c.b0_roll, B0, rtol=1e-12)
    assert_allclose(c.b0_pitch, B0, rtol=1e-12)


def test_mixer_saturates_each_motor():
    assert mix(15.0, 0.0, 0.0, 10.0) == (0.0, 0.0, 10.0, -10.0)
    # yaw and roll share the right/left motors: a big yaw effort eats roll authority
    vf, vb, vr, vl = mix(8.0, 0.0, 5.0, 10.0)
    assert (vr, vl) == (3.0, -10.0)
    assert (vf, vb) == (5.0, 5.0)


def test_gyroscopic_coupling_is_small_but_real():
    # Spinning in yaw, a pitch rate makes a roll acceleration (Euler's equations, J_yaw != J_pitch).
    ph = HoverPhysics()
    ph.state.r, ph.state.q = 1.0, 0.1
    ph.step((0.0, 0.0, 0.0, 0.0))
    assert abs(ph.state.p) > 1e-4
    assert abs(ph.state.p) < 0.01


def test_quantization_of_encoders():
    v = Vehicle(seed=0, constants=HoverConstants(noise_std=0.0))
    v.physics.state.roll = 0.0123
    s = v.step()
    q = math.radians(0.04)
    assert_allclose(s.roll / q, round(s.roll / q), atol=1e-9)
    assert abs(s.roll - 0.0123) <= q / 2 + 1e-12


def test_determinism_for_a_seed():
    def trace(seed):
        v = Vehicle(seed=seed)
        v.arm(True)
        v.set_setpoint(0.05, -0.03, 0.2)
        return [(s.roll, s.pitch, s.yaw, s.axes[0].u) for s in (v.step() for _ in range(500))]

    assert trace(7) == trace(7)
    assert trace(7) != trace(8)


def test_disarmed_motors_are_off():
    v = Vehicle()
    v.set_setpoint(0.2, 0.0, 0.0)
    for _ in range(100):
        s = v.step()
    assert v.physics.state.motors == [0.0, 0.0, 0.0, 0.0]
    assert all(a.u == 0.0 for a in s.axes)


def test_bumpless_gain_change():
    g = PIDGains(**{"Kp": 30.0, "Ti": 4.0, "Td": 0.8, "beta": 1.0, "gamma": 0.0, "N": 0.05})
    c = AxisController(g)
    for k in range(200):
        c.step(0.1, 0.05 + 0.0001 * k)
    before = c.u
    c.set_gains(PIDGains(Kp=90.0, Ti=2.0, Td=0.5, beta=0.3, gamma=0.0, N=0.1))
    # The output just after the change starts from the output just before it
    # (tolerance: one step of the integral and derivative at the new gains).
    after = c.step(0.1, 0.05 + 0.0001 * 200)
    assert abs(after - before) < 0.05


def test_reported_terms_sum_to_the_effort_even_saturated():
    v = Vehicle(seed=0)
    v.arm(True)
    v.set_setpoint(0.5, 0.0, 0.0)  # 0.5 rad x 30 V/rad: saturates at first
    saturated = 0
    for _ in range(300):
        a = v.step().axes[0]
        assert abs(a.u - (a.P + a.I + a.D + a.FF)) < 1e-12
        saturated += abs(a.u) == 10.0
        assert a.FF == 0.0 or abs(a.u) == 10.0
    assert saturated > 10


def test_anti_windup_holds_integral_at_saturation():
    c = AxisController(PIDGains(Kp=100.0, Ti=0.5))
    for _ in range(1000):
        u = c.step(1.0, 0.0)  # error 1 rad: P alone is 100 V
    assert u == 10.0
    assert c.I < 1e-9  # the integral never grew while saturated


def test_default_gains_are_mediocre_but_stable():
    import control as ct

    s = ct.tf("s")
    num, den = ct.pade(L, 10)
    g = DEFAULT_GAINS["RLL"]
    cy = g["KP"] * (1 + 1 / (g["TI"] * s) + g["TD"] * s / (g["N"] * g["TD"] * s + 1))
    loop = cy * B0 / s**2 * ct.tf(num, den)
    gm, pm, _, _ = ct.margin(loop)
    assert pm >= 35.0
    assert gm >= 2.0
    iae_d = g["TI"] / g["KP"]
    assert iae_d > 3 * 0.015  # clearly worse than the paper's T = 0.26 design (Table 3)
