"""The generic angle-P -> rate-PID cascade of tuning/cascade.py: PX4's form from first principles,
ArduPilot's against its own definition, margins against python-control, mapping round trips.

No firmware needed: these are the numerics the vehicles' gates and predictions run on.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from numpy.testing import assert_allclose

from tuning.cascade import (
    ARDUPILOT,
    PX4,
    CascadeGains,
    controller_response,
    discrete_loop_response,
    gyro_filter,
    loop_response,
    lowpass1,
    map_design,
    margins,
    settles,
    simulate,
)
from tuning.errors import SpecError

ROLL = {"b0": 310.2, "a0": 2.065, "L": 0.01166 + 0.01}  # ArduCopter SITL roll rate plant (fit + 50 Hz hold)
# An SIH-like roll rate plant: torque per unit output at most L*T_MAX*4 = 0.2*5*4 N m over Ixx 0.025 kg m² =
# 160 rad/s², damping SIH_KDW/Ixx = 1 /s (peer README facts), 10 ms of delay (not an identified model).
SIH = {"b0": 160.0, "a0": 1.0, "L": 0.01}
PX4_DEFAULT = CascadeGains(ang_p=4.0, P=0.15, I=0.2, D=0.003, K=1.0, filt_gyro_hz=40.0, filt_d_hz=20.0, imax=0.3,
                           rate_max=math.radians(220.0))  # MC_ROLL* defaults, IMU_GYRO/DGYRO_CUTOFF (peer README)
AP_MAPPED = CascadeGains(ang_p=7.7, P=0.0575, I=0.4276, D=0.00063, filt_target_hz=20.0, filt_d_hz=100.0, imax=0.5,
                         accel_max=math.radians(1100.0), input_tc=0.103)
W = np.logspace(0, 3, 200)


def test_k_scales_p_i_d_not_ff():
    # PX4: torque = K P e + I-state - K D dω/dt + FF ω_sp, with the I-state integrating K I e
    g = replace(PX4_DEFAULT, FF=0.05)
    twice = replace(g, K=2.0)
    scaled = replace(g, P=2 * g.P, I=2 * g.I, D=2 * g.D)
    assert_allclose(controller_response(twice, PX4, W), controller_response(scaled, PX4, W), rtol=1e-12)
    ff_only = replace(g, P=0.0, I=0.0, D=0.0)
    assert_allclose(controller_response(replace(ff_only, K=2.0), PX4, W), controller_response(ff_only, PX4, W),
                    rtol=1e-12)
    # ... and the simulation the same way (the integral weight and limits see the same error)
    step = {"t_end": 1.0, "amplitude": math.radians(5.0), "t_step": 0.1}
    a, b = simulate(SIH, twice, PX4, **step), simulate(SIH, scaled, PX4, **step)
    assert_allclose(a.u, b.u, rtol=1e-9, atol=1e-12)


def test_d_on_measurement_gives_no_set_point_kick():
    # PX4: at the step sample only P (and FF) see the set-point jump; D sees the rate, which has not moved yet
    amp, t_step = math.radians(5.0), 0.1
    k0 = round(t_step * PX4.loop_hz)
    g = replace(PX4_DEFAULT, D=0.0)
    u_no_d = simulate(SIH, g, PX4, t_end=0.2, amplitude=amp, t_step=t_step).u
    u_d = simulate(SIH, replace(g, D=0.05), PX4, t_end=0.2, amplitude=amp, t_step=t_step).u
    assert_allclose(u_d[k0], u_no_d[k0], rtol=0, atol=1e-15)
    assert_allclose(u_no_d[k0], g.K * g.P * g.ang_p * amp, rtol=1e-12)  # the integral is updated after the output
    # ArduPilot: D on the error kicks: D α_d (Δe/T) on top of P e + I e T (filters off, no shaping)
    ga = CascadeGains(ang_p=4.5, P=0.135, I=0.135, D=0.0036, filt_d_hz=20.0, imax=0.5)
    k0a = round(t_step * ARDUPILOT.loop_hz)
    u = simulate(ROLL, ga, ARDUPILOT, t_end=0.2, amplitude=amp, t_step=t_step).u
    e, dt = ga.ang_p * amp, ARDUPILOT.dt
    alpha = dt / (dt + 1 / (2 * math.pi * ga.filt_d_hz))
    assert_allclose(u[k0a], ga.P * e + ga.I * e * dt + ga.D * alpha * e / dt, rtol=1e-12)


def test_filter_phases_are_the_analytic_ones():
    # continuous: 2nd-order Butterworth -90 deg and 1/sqrt(2) at its cut-off, 1st order -45 deg
    s = np.array([2j * math.pi * 40.0])
    assert_allclose(np.angle(gyro_filter(40.0, s), deg=True), -90.0, atol=1e-9)
    assert_allclose(np.abs(gyro_filter(40.0, s)), 1 / math.sqrt(2), rtol=1e-12)
    assert_allclose(np.angle(lowpass1(20.0, s / 2), deg=True), -45.0, atol=1e-9)
    # as PX4 runs them: the loop's D term at 10 Hz, 250 Hz, derivative on the gyro: the D-path phase is
    # that of the Butterworth (bilinear, prewarped at the cut-off: exactly the analog one at the warped
    # frequency), the backward difference (+90 - ωT/2 exactly) and the 1st-order filter (backward Euler:
    # within ωT/2 of the analog one). Compare the loop's D share with the product of the analytic parts.
    f, T = 10.0, PX4.dt
    w = np.array([2 * math.pi * f])
    g = CascadeGains(ang_p=0.0, P=0.0, I=0.0, D=1.0, filt_gyro_hz=40.0, filt_d_hz=20.0)
    unit = {"b0": 1.0, "a0": 0.0, "L": 0.0}
    with_d = discrete_loop_response(unit, g, PX4, w, angle=False)
    no_d = discrete_loop_response(unit, replace(g, D=0.0, P=1.0, filt_d_hz=0.0), PX4, w, angle=False)
    # both share the plant and the gyro filter: their ratio is D path / P path = diff * lowpass (gyro cancels)
    ratio_phase = float(np.angle(with_d / no_d, deg=True)[0])
    want = 90.0 - math.degrees(w[0] * T / 2) + float(np.angle(lowpass1(20.0, 1j * w), deg=True)[0])
    assert abs(ratio_phase - want) <= math.degrees(w[0] * T / 2)  # backward Euler's lag bound, 7.2 deg here
    warped = 2 * math.pi * 40.0 * math.tan(math.pi * f * T) / math.tan(math.pi * 40.0 * T)
    gyro_only = discrete_loop_response(unit, replace(g, D=0.0, P=1.0, filt_d_hz=0.0), PX4, w, angle=False)
    plain = discrete_loop_response(unit, replace(g, D=0.0, P=1.0, filt_d_hz=0.0, filt_gyro_hz=0.0), PX4, w, angle=False)
    assert_allclose(np.angle(gyro_only / plain), np.angle(gyro_filter(40.0, np.array([1j * warped]))), atol=1e-9)


@pytest.mark.parametrize(("form", "gains", "plant"), [(ARDUPILOT, AP_MAPPED, ROLL), (PX4, PX4_DEFAULT, SIH)])
def test_discrete_margins_converge_to_the_continuous_ones(form, gains, plant):
    # the discrete loop has, beyond the continuous model, the delay rounded to periods, one period of
    # output delay, one of measurement and the ZOH's half: at most 3 periods, so |ΔPM| <= wc·3T (rad)
    cont = margins(plant, gains, form)
    errors = []
    for hz in (form.loop_hz, 10 * form.loop_hz, 100 * form.loop_hz):
        fast = form.at_rate(hz)
        d = margins(plant, gains, fast, discrete=True)
        c = margins(plant, gains, fast)
        bound = math.degrees(c.wc * 3.0 / hz) + 1e-6
        assert abs(d.PM_deg - c.PM_deg) <= bound, (hz, d.PM_deg, c.PM_deg, bound)
        errors.append(abs(d.PM_deg - c.PM_deg))
    assert errors[2] < errors[1] < errors[0]
    assert abs(margins(plant, gains, form.at_rate(100 * form.loop_hz)).GM - cont.GM) < 0.2 * cont.GM  # D's half period


@pytest.mark.parametrize(("form", "gains", "plant"), [(ARDUPILOT, AP_MAPPED, ROLL), (PX4, PX4_DEFAULT, SIH)])
def test_discrete_gain_margin_is_where_the_simulation_stops_settling(form, gains, plant):
    # FF = 0: the loop is linear in (P, I, D), so scaling them scales L; the simulation is the discrete loop
    gm = margins(plant, gains, form, discrete=True).GM
    assert 1.2 < gm < 20

    def scaled(c):
        return replace(gains, P=gains.P * c, I=gains.I * c, D=gains.D * c)

    big = replace(scaled(1.0), imax=10.0, accel_max=0.0, rate_max=math.inf)  # limits out of the way
    assert settles(plant, replace(big, P=big.P * 0.9 * gm, I=big.I * 0.9 * gm, D=big.D * 0.9 * gm), form, t_end=12.0)
    assert not settles(plant, replace(big, P=big.P * 1.1 * gm, I=big.I * 1.1 * gm, D=big.D * 1.1 * gm), form,
                       t_end=12.0)


@pytest.mark.parametrize(("form", "gains", "plant"), [(ARDUPILOT, AP_MAPPED, ROLL), (PX4, PX4_DEFAULT, SIH),
                                                      (ARDUPILOT, replace(AP_MAPPED, P=0.4), ROLL)])
@pytest.mark.parametrize("angle", [True, False])
def test_margins_are_python_controls(form, gains, plant, angle):
    # the fast path (exact loop at each iterate) against control.stability_margins of the FRD (its spline)
    a = margins(plant, gains, form, angle=angle).to_dict()
    b = margins(plant, gains, form, angle=angle, method="frd").to_dict()
    for k in a:
        assert_allclose(a[k], b[k], rtol=1e-8, err_msg=k)


@pytest.mark.parametrize("k", [1.0, 2.0])
def test_px4_mapping_round_trip(k):
    # a target PX4 can express (its own controller, filters included) is recovered, with the stored P/I/D
    # of the current K (the loop depends on K·P, K·I, K·D only)
    want = replace(PX4_DEFAULT, ang_p=6.3, P=0.12, I=0.25, D=0.004)
    current = replace(PX4_DEFAULT, K=k)
    bounds = {"ang_p": (2.0, 12.0), "P": (0.01, 0.6), "I": (0.0, 1.0), "D": (0.0, 0.01)}
    res = map_design({"Kp": 1.0, "Ti": 1.0, "Td": 0.0, "N": 0.1, "alpha": 0.0, "tau": 0.0}, current, PX4, wc=30.0,
                     bounds=bounds, ang_p_grid=1001, target=lambda w: controller_response(want, PX4, w))
    assert_allclose(res.gains.ang_p, want.ang_p, atol=0.01)  # grid step 0.01
    assert_allclose([k * res.gains.P, k * res.gains.I, k * res.gains.D], [want.P, want.I, want.D], rtol=0.01,
                    atol=2e-5)
    assert res.gains.K == k and res.gains.filt_gyro_hz == 40.0 and res.gains.filt_d_hz == 20.0  # shared: kept
    assert res.fit_error < 0.01


def test_ardupilot_mapping_round_trip_and_form_identity():
    # ArduPilot's controller is (P + I/s + D s h F_d) F_e (ang_p F_t + s) + FF ang_p F_t (AC_PID on the error)
    g = replace(AP_MAPPED, FF=0.02, filt_error_hz=30.0)
    s = 1j * W
    ft, fe, fd = 1 / (1 + s / (2 * math.pi * 20)), 1 / (1 + s / (2 * math.pi * 30)), 1 / (1 + s / (2 * math.pi * 100))
    pid = g.P + g.I / s + g.D * s * np.exp(-s / 800.0) * fd
    assert_allclose(controller_response(g, ARDUPILOT, W), pid * fe * (g.ang_p * ft + s) + g.FF * g.ang_p * ft, rtol=1e-12)
    G = ROLL["b0"] / (s + ROLL["a0"]) * np.exp(-s * ROLL["L"])
    assert_allclose(loop_response(ROLL, g, ARDUPILOT, W), controller_response(g, ARDUPILOT, W) / s * G, rtol=1e-12)
    bounds = {"ang_p": (3.0, 12.0), "P": (0.01, 0.5), "I": (0.01, 2.0), "D": (0.0, 0.05), "filt_d_hz": (5.0, 100.0)}
    res = map_design({"Kp": 1.0, "Ti": 1.0, "Td": 1.0, "N": 1e-6, "alpha": 0.0, "tau": 0.0}, replace(g, FF=0.0),
                     ARDUPILOT, wc=40.0, bounds=bounds, ang_p_grid=901,
                     target=lambda w: controller_response(replace(g, FF=0.0), ARDUPILOT, w))
    assert_allclose(res.gains.ang_p, g.ang_p, atol=0.01)
    assert_allclose([res.gains.P, res.gains.I, res.gains.D], [g.P, g.I, g.D], rtol=0.01, atol=2e-5)


def test_argument_checks_name_the_argument():
    with pytest.raises(SpecError, match="wc"):
        map_design({}, PX4_DEFAULT, PX4, wc=0.0, bounds={})
    with pytest.raises(SpecError, match="bounds"):
        map_design({"Kp": 1.0}, PX4_DEFAULT, PX4, wc=10.0, bounds={"P": (0, 1)})
    with pytest.raises(SpecError, match="filt_d_hz"):
        replace(PX4_DEFAULT, filt_d_hz=-1.0)
    with pytest.raises(SpecError, match="loop_hz"):
        PX4.at_rate(0.0)
    with pytest.raises(SpecError, match="rate_plant"):
        margins({"b0": 1.0}, PX4_DEFAULT, PX4)
    with pytest.raises(SpecError, match="filt_gyro_hz"):
        simulate(SIH, replace(PX4_DEFAULT, filt_gyro_hz=200.0), PX4, t_end=0.1)


def test_unstable_loop_diverges_or_does_not_settle():
    bad = replace(AP_MAPPED, P=0.6)  # ten times the mapped rate P: beyond the gain margin
    m = margins(ROLL, bad, ARDUPILOT)
    assert m.GM < 1.0 or m.PM_deg < 0
    assert settles(ROLL, AP_MAPPED, ARDUPILOT) and not settles(ROLL, bad, ARDUPILOT)
