"""The compiled cascade loop (``tuning.cascade_loop``) against its own plain-Python source.

numba compiles :func:`~tuning.cascade_loop.step_loop`; ``py_func`` is the same code run by Python. Every
operation is IEEE double arithmetic in the same order, so the two must agree to the last bit (tolerance 0),
on PX4's form (D on the measurement, the integrator after the output, weighted) and ArduPilot's (the sqrt
controller and input shaper, the integrator first), in the linear region, with the output clipping at ±1, and
on a loop that diverges (the same sample).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tuning import cascade, cascade_loop
from tuning.cascade_loop import step_loop

PX4_GAINS = cascade.CascadeGains(ang_p=6.5, P=0.15, I=0.2, D=0.003, FF=0.0, K=1.0, filt_gyro_hz=40.0, filt_d_hz=30.0,
                                 imax=0.3, rate_max=math.radians(220.0))
AP_GAINS = cascade.CascadeGains(ang_p=4.5, P=0.135, I=0.135, D=0.0036, filt_target_hz=20.0, filt_d_hz=20.0,
                                filt_gyro_hz=20.0, imax=0.5, accel_max=math.radians(1100.0), input_tc=0.15)
CASES = {
    "px4 linear": (cascade.PX4, PX4_GAINS, {"b0": 110.0, "a0": 0.92, "L": 0.012, "lag": 0.04}, 0.17),
    "px4 clipping": (cascade.PX4, replace(PX4_GAINS, ang_p=20.0, P=1.5), {"b0": 110.0, "a0": 0.92, "L": 0.012}, 0.5),
    "ardupilot linear": (cascade.ARDUPILOT, AP_GAINS, {"b0": 60.0, "a0": 1.0, "L": 0.02}, math.radians(10.0)),
    "ardupilot clipping": (cascade.ARDUPILOT, replace(AP_GAINS, P=1.2, D=0.02), {"b0": 60.0, "a0": 1.0, "L": 0.02,
                                                                                "lag": 0.03}, math.radians(30.0)),
    "diverging": (cascade.PX4, replace(PX4_GAINS, P=-0.5, I=0.0, D=0.0), {"b0": 110.0, "a0": 0.0, "L": 0.05}, 0.17),
}


def _args(form, g, rate, amplitude):
    """The arguments ``tuning.cascade.simulate`` passes for a step, its return and a torque step (5.6 s)."""
    captured = {}

    def spy(*args):
        captured["args"] = args
        return step_loop(*args)

    orig = cascade_loop.step_loop
    cascade_loop.step_loop = spy  # simulate imports it from the module at each call
    try:
        cascade.simulate(rate, g, form, t_end=5.6, amplitude=amplitude, t_step=0.1, t_back=1.6, dist=0.3,
                         t_dist=3.1, t_off=5.6)
    except cascade.LoopDivergedError:
        pass
    finally:
        cascade_loop.step_loop = orig
    return captured["args"]


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_loop_equals_its_python_source(case):
    args = _args(*CASES[case])
    outs_c = [np.zeros_like(a) for a in args[-3:]]
    outs_p = [np.zeros_like(a) for a in args[-3:]]
    k_c = step_loop(*args[:-3], *outs_c)
    k_p = step_loop.py_func(*args[:-3], *outs_p)
    assert k_c == k_p
    for a, b in zip(outs_c, outs_p):
        np.testing.assert_array_equal(a, b)
    if case == "diverging":
        assert k_c >= 0
    else:
        assert k_c == -1
        u = outs_c[1]
        assert (np.max(np.abs(u)) == 1.0) == case.endswith("clipping")  # the cases test what they say
