"""The ArduCopter controller model and the mapping of a design onto ATC_* (no firmware needed).

Numbers come from first principles: the series identity of the cascade, the exactness of the
mapping when the design is expressible, and the documented parameter ranges.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from assistant.ardupilot_model import (
    RANGES,
    AtcAxis,
    ap_controller_response,
    ap_loop_response,
    ap_margins,
    axis_from_params,
    axis_to_params,
    check_ranges,
    map_design,
    param_names,
    series_coefficients,
    settles,
    simulate_ap,
)

PLANT = {"b0": 312.8, "a0": 2.43, "L": 0.0137}  # the roll rate plant identified on the SITL (rad/s² per unit)


@pytest.mark.parametrize("gains", [AtcAxis(ang_p=6.0, P=0.15, I=1.1, D=0.0004, FLTD=100.0),
                                   AtcAxis(ang_p=4.5, P=0.135, I=0.135, D=0.0036, FLTD=100.0),
                                   AtcAxis(ang_p=10.0, P=0.2, I=0.5, D=0.002, FLTD=100.0)])
def test_expressible_controller_maps_back_exactly(gains):
    # a target that the firmware can express (its own controller, filters included) is recovered
    pid = {"Kp": 1.0, "Ti": 1.0, "Td": 1.0, "N": 1e-6}  # only N*Td is used here: FLTD clipped to 100 Hz
    res = map_design(pid, AtcAxis(ang_p=4.5, P=0.135, I=0.135, D=0.0036), wc=40.0, ang_p_grid=1201,
                     target=lambda w: ap_controller_response(gains, w))
    # grid of ATC_ANG_P in steps of 0.0075: K within one step, the rate gains within 1 %
    assert_allclose(res.gains.ang_p, gains.ang_p, atol=0.0075)
    assert_allclose([res.gains.P, res.gains.I, res.gains.D], [gains.P, gains.I, gains.D], rtol=0.01, atol=2e-5)
    assert res.fit_error < 0.01 and res.problems == []


def test_series_identity_matches_the_loop_response():
    # the loop at the plant input, with the filters off, is C_ap(s) G(s)/s ... times the rate plant
    g = AtcAxis(ang_p=6.0, P=0.15, I=1.1, D=0.0004, FLTT=0.0, FLTD=1e9)
    w = np.logspace(0, 2.5, 50)
    s = 1j * w
    c2, _c1, c0, cm1 = series_coefficients(g)
    G = PLANT["b0"] / (s + PLANT["a0"]) * np.exp(-s * PLANT["L"]) / s
    derivative_hold = np.exp(-s / 800.0)  # the discrete derivative's half period, only on the D term
    want = (c2 * s**2 * derivative_hold + (g.P + g.D * g.ang_p * derivative_hold) * s + c0 + cm1 / s) * G
    assert_allclose(ap_loop_response(PLANT, g, w), want, rtol=1e-6)  # FLTD 1e9 Hz, not infinite: 1e-7 off


def test_ranges_are_the_documented_ones():
    assert RANGES["ANG_P"] == (3.0, 12.0) and RANGES["RLL_D_FF"] == (0.0, 0.02) and RANGES["RLL_FF"] == (0.0, 0.5)
    params = axis_to_params("pitch", AtcAxis(ang_p=36.0, P=0.155, I=0.155, D=0.0006, accel_max=516000.0))
    problems = check_ranges(params)
    assert any("ATC_ANG_PIT_P" in p for p in problems) and any("ATC_ACCEL_P_MAX" in p for p in problems)
    assert axis_from_params("pitch", params).ang_p == 36.0 and set(params) == set(param_names("pitch"))


def test_refuses_outside_ranges_unless_forced():
    # a controller with ATC_ANG_P 30: constrained to the documented 12 unless force
    want = AtcAxis(ang_p=30.0, P=0.15, I=0.15, D=0.0005, FLTD=100.0)
    pid = {"Kp": 1.0, "Ti": 1.0, "Td": 1.0, "N": 1e-6}
    current = AtcAxis(ang_p=4.5, P=0.135, I=0.135, D=0.0036)
    res = map_design(pid, current, wc=50.0, target=lambda w: ap_controller_response(want, w))
    assert res.gains.ang_p <= 12.0 and res.problems == []
    forced = map_design(pid, current, wc=50.0, force=True, ang_p_grid=371,
                        target=lambda w: ap_controller_response(want, w))
    assert_allclose(forced.gains.ang_p, 30.0, atol=0.1)
    assert any("ATC_ANG_RLL_P" in p for p in forced.problems)


def test_margins_and_simulation_agree_on_stability():
    good = AtcAxis(ang_p=6.0, P=0.15, I=1.1, D=0.0004)
    m = ap_margins(PLANT, good)
    assert m["PM_deg"] > 30 and m["GM"] > 1.5
    sim = simulate_ap(PLANT, good, t_end=4.0, amplitude=math.radians(10), t_step=0.2, t_back=2.0)
    assert abs(sim["y"][-1]) < math.radians(0.2)  # back to level within 2 s
    bad = AtcAxis(ang_p=6.0, P=0.6, I=1.1, D=0.0004)  # rate P four times larger: beyond the gain margin
    assert ap_margins(PLANT, bad)["GM"] < 1.0 or ap_margins(PLANT, bad)["PM_deg"] < 0
    assert settles(PLANT, good) and not settles(PLANT, bad)


def test_sqrt_controller_band():
    g = AtcAxis(ang_p=36.0, P=0.16, I=0.16, D=0.0007, accel_max=516000.0)
    # accel/2 = 2580 deg/s² clamps to 720 deg/s²: linear only below 720°/s² / 36² = 0.56 deg
    assert_allclose(math.degrees(g.linear_band_rad), 720.0 / 36.0**2, rtol=1e-9)


@pytest.mark.parametrize(("autopilot", "vehicle_type", "name"), [(3, 2, "arducopter"), (3, 14, "arducopter"),
                                                                 (3, 1, None), (12, 2, None)])
def test_profile_recognised_from_the_heartbeat(autopilot, vehicle_type, name):
    # MAV_AUTOPILOT_ARDUPILOTMEGA = 3 with a multirotor MAV_TYPE (2 quad, 14 octo); 1 fixed wing; 12 PX4
    from assistant.vehicles import ProfileError, detect

    try:
        got = detect(autopilot, vehicle_type).name
    except ProfileError:
        got = None
    if name is None:
        assert got != "arducopter"
    else:
        assert got == name
        profile = detect(autopilot, vehicle_type)
        assert profile.bounds("ATC_ANG_PIT_P") == (3.0, 12.0) and profile.bounds("ATC_RAT_YAW_P") == (0.1, 2.5)
        assert set(profile.param_names("yaw")) == set(param_names("yaw"))


def test_gyro_filter_modelled_matches_the_folded_delay_below_its_cutoff():
    """The step fit folds INS_GYRO_FILTER into L; modelled instead, the loop is the same below the cutoff
    (the Butterworth's phase is its low-frequency delay √2/(2π f) to within 1 deg and its gain within 1 %
    at a quarter of the cutoff) and has the filter's attenuation above it, so a larger gain margin, in the
    frequency response and in the 400 Hz loop alike; an L shorter than the filter's delay is left alone."""
    import math

    import numpy as np
    from numpy.testing import assert_allclose

    from assistant.ardupilot_model import (AtcAxis, ap_loop_response, ap_margins, gyro_filter_delay, simulate_ap,
                                           with_gyro_filter)
    from tuning import cascade

    assert gyro_filter_delay(20.0) == pytest.approx(math.sqrt(2) / (2 * math.pi * 20.0), rel=1e-12)
    assert gyro_filter_delay(0.0) == 0.0
    folded = {"b0": 300.0, "a0": 2.0, "L": 0.0137}
    g = AtcAxis(ang_p=4.5, P=0.135, I=0.135, D=0.0036)
    plant = with_gyro_filter(folded, 20.0)
    assert plant["L"] == pytest.approx(0.0137 - gyro_filter_delay(20.0), rel=1e-12) and plant["filter_hz"] == 20.0
    w = 2 * math.pi * np.array([0.5, 1.0, 2.0, 5.0])  # up to a quarter of the cutoff
    a, b = ap_loop_response(folded, g, w), ap_loop_response(plant, g, w)
    assert_allclose(np.abs(b), np.abs(a), rtol=0.01)
    assert_allclose(np.angle(b / a), 0.0, atol=math.radians(1.0))
    # the 400 Hz loop runs the filter as its frequency response says: the discrete response alike
    da = cascade.discrete_loop_response(folded, g.cascade, g.form, w)
    db = cascade.discrete_loop_response(plant, g.cascade, g.form, w)
    assert_allclose(np.abs(db), np.abs(da), rtol=0.01)
    assert ap_margins(plant, g)["GM"] > 1.2 * ap_margins(folded, g)["GM"]
    # the shaped step's response is the folded loop's to 4 % of the step (the folded loop, GM 1.05 and PM
    # 12 deg, rings 2-3 % of it; seen 3.0 %), and it rings less with the filter
    sa = simulate_ap(folded, g, t_end=1.0, amplitude=0.05, t_step=0.05)
    sb = simulate_ap(plant, g, t_end=1.0, amplitude=0.05, t_step=0.05)
    assert np.max(np.abs(sb["y"] - sa["y"])) < 0.04 * 0.05
    late = sa["t"] > 0.6
    assert np.ptp(sb["y"][late]) < np.ptp(sa["y"][late])
    assert with_gyro_filter({**folded, "L": 0.005}, 20.0) == {**folded, "L": 0.005}
