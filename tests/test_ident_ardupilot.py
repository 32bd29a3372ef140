"""Real ArduCopter SITL logs (shared/data/ardupilot-sitl, see its README): the tlog and DataFlash readers,
segmentation of the documented step tests, and plausibility + agreement of the two logs' identifications.

There u is the normalized rate-loop output (-1..1) and y the angle (rad), so b0 is in rad/s^2 per unit
output. No exact truth exists for this vehicle: the checks are physical plausibility and that the
on-board 400 Hz log and the 50 Hz telemetry log of the same flight give the same model.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from identification import find_steps, fit_axis, read_log

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ardupilot-sitl"
TLOG = DATA / "copter-steps.tlog"
BIN = DATA / "copter-steps-trim.BIN"

pytestmark = pytest.mark.skipif(not (TLOG.is_file() and BIN.is_file()), reason=f"ArduPilot logs not found in {DATA}")


@pytest.fixture(scope="module")
def logs():
    # the angle loop of both logs (the .BIN's default is its rate loop, tested below)
    return {"tlog": read_log(TLOG), "bin": read_log(BIN, loop="angle")}


@pytest.fixture(scope="module")
def timeline():
    events = json.loads((DATA / "copter-steps-timeline.json").read_text())["events"]
    return {axis: [e["t"] for e in events if e.get("axis") == axis] for axis in ("roll", "pitch")}


def test_readers_see_the_documented_flight(logs):
    tlog, dflash = logs["tlog"], logs["bin"]
    assert sorted(tlog) == sorted(dflash) == ["pitch", "roll", "yaw"]
    np.testing.assert_allclose(tlog["roll"].dt, 0.020, atol=0.001)  # ATTITUDE/PID_TUNING asked at 50 Hz
    np.testing.assert_allclose(dflash["roll"].dt, 0.0025, atol=0.0001)  # 400 Hz loop
    np.testing.assert_allclose([dflash["roll"].t[0], dflash["roll"].t[-1]], [53.0, 81.5], atol=0.01)  # the trim window
    assert tlog["roll"].t[0] < 54.0 and tlog["roll"].t[-1] > 81.5  # the whole session, boot time
    roll_sp = dflash["roll"].select(55.0, 63.5).r
    np.testing.assert_allclose([roll_sp.max(), roll_sp.min()], [math.radians(10), math.radians(-10)], atol=math.radians(0.5))


def test_tlog_and_dataflash_angles_agree(logs):
    # Same flight, same boot clock: the 50 Hz ATTITUDE angle matches the 400 Hz ANG angle to a fraction of a degree
    # (PID_TUNING is stamped with the preceding ATTITUDE's time: up to one 20 ms period of skew).
    d = logs["bin"]["roll"].select(55.0, 63.5)
    t = logs["tlog"]["roll"]
    diff = np.interp(d.t, t.t, t.y) - d.y
    assert np.median(np.abs(diff)) < math.radians(0.2)
    u_diff = np.interp(d.t, t.t, t.u) - d.u
    assert np.median(np.abs(u_diff)) < 0.2 * np.ptp(d.u)


@pytest.mark.parametrize("axis", ["roll", "pitch"])
@pytest.mark.parametrize("kind", ["tlog", "bin"])
def test_find_steps_finds_the_four_steps(logs, timeline, axis, kind):
    windows = find_steps(logs[kind][axis])
    starts = [w[0] + 0.5 for w in windows]  # pre = 0.5 s
    # the shaped target (ATC_INPUT_TC 0.15 s) starts moving within a few loop periods of the command: 50 ms allowed
    np.testing.assert_allclose(starts, timeline[axis], atol=0.05)


@pytest.fixture(scope="module")
def fits(logs):
    out = {}
    for kind, data in logs.items():
        for axis in ("roll", "pitch"):
            windows = find_steps(data[axis])
            for structure in ("di", "soptd"):
                out[kind, axis, structure] = fit_axis(data[axis], structure, windows, u_limit=None, disturbances=0)
    return out


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_double_integrator_is_plausible_and_logs_agree(fits, axis):
    a, b = fits["tlog", axis, "di"], fits["bin", axis, "di"]
    for f in (a, b):
        assert 50.0 < f.model.b0 < 1000.0  # rad/s^2 per unit output: ATC_ACCEL_R_MAX 1100 deg/s^2 = 19 rad/s^2 at ~0.1 output
        assert 0.0 <= f.model.L < 0.1 and f.fit_r2 > 0.95
    # this vehicle has rate damping the double integrator lacks: the engineer's checks say so
    assert any("structured residual" in w or "search bound" in w for w in b.warnings), b.warnings
    assert abs(a.model.b0 / b.model.b0 - 1) < 0.10  # measured 7 %
    assert a.b0_ci[0] < b.b0_ci[1] and b.b0_ci[0] < a.b0_ci[1]  # intervals overlap


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_second_order_explains_this_vehicle_better(fits, axis):
    # The SITL quad has rate damping: b0/(s^2 + a1 s + a0) with a1 of about 2/s fits to R^2 > 0.99.
    a, b = fits["tlog", axis, "soptd"], fits["bin", axis, "soptd"]
    for f in (a, b):
        assert f.fit_r2 > 0.99 and f.fit_r2 > fits[("tlog" if f is a else "bin"), axis, "di"].fit_r2
        assert 1.0 < f.model.a1 < 4.0 and 0.0 <= f.model.L < 0.05
    assert abs(a.model.b0 / b.model.b0 - 1) < 0.10  # measured 1-3 %
    np.testing.assert_allclose(a.model.a1, b.model.a1, rtol=0.25)  # measured 14-20 %


@pytest.fixture(scope="module")
def rate_loop():
    return {name: read_log(DATA / name) for name in ("copter-steps.BIN", "copter-steps-trim.BIN")}


def test_dataflash_rate_loop_fields_and_flight_segments(rate_loop):
    full = rate_loop["copter-steps.BIN"]["roll"]
    assert full.loop == "rate" and "RATE.ROut" in full.units and "RATE.R" in full.units
    # in the air from EV NOT_LANDED (46.23 s) to LAND_COMPLETE_MAYBE (93.41 s), cut at the LAND mode (81.06 s)
    np.testing.assert_allclose(np.array(full.segments).ravel(), [46.235, 81.063, 81.063, 93.410], atol=0.002)
    assert full.excluded[0][2] == "on the ground or disarmed" and full.excluded[0][0] < 43.0


@pytest.mark.parametrize("name", ["copter-steps.BIN", "copter-steps-trim.BIN"])
@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_rate_loop_model_per_axis(rate_loop, name, axis):
    # RATE.ROut -> RATE.R: b0/(s + a0) e^{-Ls} with b0 ~ 311 rad/s^2 per unit output, a0 ~ 2 /s, L ~ 12 ms (400 Hz
    # loop, 20 Hz gyro filter: about 8 ms of lag plus a loop period). The two files of one flight agree.
    data = rate_loop[name][axis]
    fit = fit_axis(data, None, find_steps(data) or None, u_limit=None)
    assert fit.model.structure.value == "foptd"
    np.testing.assert_allclose(fit.model.b0, 311.0, rtol=0.05)
    np.testing.assert_allclose(fit.model.a0, 2.05, atol=0.3)
    np.testing.assert_allclose(fit.model.L, 0.0115, atol=0.003)  # s
    assert fit.b0_ci[0] < fit.model.b0 < fit.b0_ci[1] and fit.fit_r2 > 0.99
