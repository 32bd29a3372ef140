"""The project's identification on SITL closed-loop data reads about the paper's model.

Cross-package check of the calibration (docs/sitl.md): ``fit_axis`` reports the
delay of the held samples, i.e. the continuous-equivalent 0.12 s minus the ZOH
half sample, minus what the lag's shape and the small friction/pendulum cost a
double-integrator fit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from identification import StepData, fit_axis
from sitl.vehicle import Vehicle


def closed_loop_steps(axis: int, seed: int = 0, t_end: float = 20.0) -> StepData:
    """Default gains; 5 deg set-point steps every 5 s from 1 s (as in the paper's experiment)."""
    v = Vehicle(seed=seed)
    v.arm(True)
    n = int(round(t_end / v.dt))
    t, u, y, r = (np.empty(n) for _ in range(4))
    for k in range(n):
        tk = k * v.dt
        ref = math.radians(5) if tk >= 1.0 and int((tk - 1.0) // 5.0) % 2 == 0 else 0.0
        sp = [0.0, 0.0, 0.0]
        sp[axis] = ref
        v.set_setpoint(*sp)
        s = v.step()
        t[k], u[k], y[k], r[k] = s.t, s.axes[axis].u, (s.roll, s.pitch, s.yaw)[axis], ref
    return StepData(t, u, y, r, axis=("roll", "pitch", "yaw")[axis], source="sitl")


@pytest.mark.parametrize("axis, b0", [(0, 0.1), (1, 0.1), (2, 0.05)])
def test_identification_reads_the_calibrated_model(axis, b0):
    model = fit_axis(closed_loop_steps(axis)).model
    # b0 within 3 %; L (held-sample convention) 0.12 - 0.005 nominal, read 0.111 s on roll:
    # 0.015 s covers the lag shape and the friction/pendulum bias of a pure-DI fit.
    assert_allclose(model.b0, b0, rtol=0.03)
    assert_allclose(model.L, 0.115, atol=0.015)
