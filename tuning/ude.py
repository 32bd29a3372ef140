"""The UDE controller of eq. (12)-(14), ``U = C_r R - C_y Y``, for a plant of order n (no delay).

Used to check eq. (15) and the PID equivalences of Table 1; the PID form is what mavtune runs.
"""

from __future__ import annotations

import numpy as np

from identification.models import PlantModel
from tuning.pid import PID2DOF
from tuning.reference import ReferenceModel
from tuning.table1 import _check_T

__all__ = ["ude_controller", "ideal_pid_feedback", "ideal_pid_setpoint"]


def ude_controller(model: PlantModel, ref: ReferenceModel, T: float):
    """``C_r(s)`` and ``C_y(s)`` of eq. (13) as python-control transfer functions.

    ``C_r = a0m (Ts + 1)/(b0 T s)``; ``C_y = (v1 + T v2) W_n(s) / (T s (b_{n-1} s^{n-1} + ... + b0))``
    with ``v1 = [a0m ... a_{n-1,m} 1]``, ``v2 = [0, a0m - a0, ..., a_{n-1,m} - a_{n-1}]`` (eq. 14).
    """
    import control

    T = _check_T(T)
    ref = ref.for_order(model.order)
    if model.order == 1:
        am = [ref.a0m]
    else:
        assert ref.a1m is not None  # for_order(2) gives a second-order reference
        am = [ref.a0m, float(ref.a1m)]
    a = model.a
    v1 = np.array(am + [1.0])
    v2 = np.array([0.0] + [am[i] - a[i] for i in range(model.order)])
    coeff_low_first = v1 + T * v2
    b = [model.b0] if model.order == 1 else [model.b0, model.b1]
    b_high_first = list(reversed(b))
    while len(b_high_first) > 1 and b_high_first[0] == 0.0:
        b_high_first.pop(0)
    C_r = control.tf([ref.a0m * T, ref.a0m], [model.b0 * T, 0.0])
    C_y = control.tf(list(coeff_low_first[::-1]), list(np.polymul(b_high_first, [T, 0.0])))
    return C_r, C_y


def ideal_pid_feedback(pid: PID2DOF):
    """``PID_y(s) F(s)`` of eq. (17) without the derivative filter (possibly improper), as a transfer function."""
    import control

    s = control.tf("s")
    pid_y = pid.Kp * (1 + 1 / (pid.Ti * s) + pid.Td * s)
    return pid_y * control.tf([pid.alpha, 1.0], [pid.tau, 1.0])


def ideal_pid_setpoint(pid: PID2DOF):
    """``PID_r(s) = Kp (beta + 1/(Ti s) + gamma Td s)`` as a transfer function."""
    import control

    s = control.tf("s")
    return pid.Kp * (pid.beta + 1 / (pid.Ti * s) + pid.gamma * pid.Td * s)
