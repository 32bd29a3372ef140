"""The synthetic closed loop of ``testkit.closedloop`` is the plant it claims.

``simulate`` is a double integrator ``b0/s^2`` with an input delay ``L`` (not a multiple of
the sample time) under a discrete 2-DOF PID with derivative filter, as on the
rig: the controller samples the quantized, noisy angle every ``dt`` and holds
its effort; the plant integrates the held, delayed, saturated effort plus an
unknown constant bias and a known disturbance step exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from testkit.closedloop import simulate


def test_closed_loop_is_stable_and_tracks():
    # The rig loop settles on the set-point: error below 0.5 deg after 8 s of each 10 s step (about 3 s settling).
    data = simulate(t_end=40.0)
    for t_check in (9.0, 19.0, 29.0, 39.0):
        k = int(t_check / 0.01)
        assert abs(data.y[k] - data.r[k]) < math.radians(0.5)


@pytest.mark.parametrize("L", [0.0, 0.055, 0.3])
def test_response_starts_after_the_delay(L):
    # Open loop (Kp tiny) with a bias: y = b0 bias (t - L)^2 / 2 after L, exactly (quantization off).
    b0, bias = 0.5, 1.0
    data = simulate(b0, L, t_end=1.0, quant=0.0, bias=0.0, pid=dict(Kp=0.0, Ti=1.0, Td=0.0, N=0.1, beta=0.0), d_step=bias, d_time=0.0)
    expected = np.where(data.t > L, 0.5 * b0 * bias * np.maximum(data.t - L, 0.0) ** 2, 0.0)
    np.testing.assert_allclose(data.y, expected, atol=1e-12)  # exact integration: rounding only
