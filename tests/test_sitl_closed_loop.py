"""A closed-loop set-point step of the SITL process on its default gains, over MAVLink,
against the response python-control predicts for the paper's model 0.1/s^2 e^{-0.12 s}."""

from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")

import control as ct  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from sitl.param_table import DEFAULT_GAINS  # noqa: E402
from sitl.process import SitlProcess  # noqa: E402
from test_sitl_mavlink import command, connect, mavlink  # noqa: E402

STEP = 0.1  # rad (5.7 deg, like the paper's 5 deg steps)
T_END = 10.0  # s of vehicle time after the step


def predicted_step(t, gains, b0=0.1, delay=0.12):
    """Continuous 2-DOF PID (eq. 16-17, 38) on b0/s^2 e^{-delay s}; delay by a 10th-order Pade."""
    s = ct.tf("s")
    kp, ti, td, n, beta, gamma = gains["KP"], gains["TI"], gains["TD"], gains["N"], gains["BETA"], gains["GAMMA"]
    dfilt = td * s / (n * td * s + 1)
    c_r = kp * (beta + 1 / (ti * s) + gamma * dfilt)
    c_y = kp * (1 + 1 / (ti * s) + dfilt)
    num, den = ct.pade(delay, 10)
    plant = b0 / s**2 * ct.tf(num, den)
    gyr = ct.minreal(ct.feedback(plant, c_y) * c_r, verbose=False)
    grid = np.arange(0.0, t.max() + 0.01, 0.001)  # received samples may have gaps (UDP)
    return np.interp(t, grid, ct.forced_response(gyr, T=grid, U=np.full_like(grid, STEP)).outputs)


def record_step(port):
    conn = connect(port)
    for msg_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_PID_TUNING):
        assert command(conn, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 10000).result == mavlink.MAV_RESULT_ACCEPTED
    assert command(conn, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    time.sleep(0.05)  # let it hover at the level set-point for a moment
    q = [math.cos(STEP / 2), math.sin(STEP / 2), 0.0, 0.0]
    conn.mav.set_attitude_target_send(0, 1, 1, 0b00000111, q, 0, 0, 0, 0.5)
    t_att = None
    t_step = None
    samples = []
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        m = conn.recv_match(type=["ATTITUDE", "PID_TUNING"], blocking=True, timeout=1.0)
        if m is None:
            continue
        if m.get_type() == "ATTITUDE":
            t_att = m.time_boot_ms / 1000.0
            if t_step is not None:
                samples.append((t_att - t_step, m.roll))
                if t_att - t_step > T_END:
                    break
        elif m.axis == 1 and t_step is None and abs(m.desired - STEP) < 1e-6 and t_att is not None:
            t_step = t_att  # PID_TUNING follows the ATTITUDE of its step (docs/interfaces.md)
            samples.append((0.0, m.achieved))
    return np.array(samples)


@pytest.mark.timeout(120)
def test_default_gains_step_matches_python_control_prediction():
    # --speed 10: 4000 frames/s, which a pymavlink client on a busy machine keeps up with.
    with SitlProcess(["--speed", "10", "--no-log", "--seed", "2"]) as sim:
        data = record_step(sim.port)
    assert len(data) > 0.5 * T_END / 0.01  # most 100 Hz samples arrived; gaps are interpolated over
    t, y = data[:, 0], data[:, 1]
    y_pred = predicted_step(t, DEFAULT_GAINS["RLL"])
    err = np.abs(y - y_pred)
    # Tolerance 0.004 rad = 4 % of the step: encoder quantization (+-0.00035 rad) and
    # noise, the 100 Hz discretisation of the controller, the pendulum and friction
    # terms and the lag-vs-delay difference; measured 0.0011 rad (seed 2).
    assert err.max() < 0.004, (err.max(), t[err.argmax()])
    # The overshoot is the model's (the default gains are mediocre: about 22 %).
    overshoot = (y.max() - STEP) / STEP
    overshoot_pred = (y_pred.max() - STEP) / STEP
    assert abs(overshoot - overshoot_pred) < 0.05
