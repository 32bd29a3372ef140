"""The firmware's attitude cascade stepped sample by sample, compiled by numba.

:func:`tuning.cascade.simulate` prepares a test (the input shaper, the filters' coefficients, the
plant's discretisation) and runs it here. The loop is nonlinear at every sample (the sqrt
controller, the rate and output limits, the integrator's limit, freeze and weight), so it is not
an LTI filter that scipy could run; in plain Python it cost 4-6 ms per 5.6 s PX4 test at 250 Hz,
and :func:`tuning.cascade.refine` runs hundreds of them per axis while the vehicle hovers. numba
compiles this same code (``cache=True``: once per machine, kept beside the module); its
``py_func`` is the plain-Python original (``tests/test_cascade_loop.py`` checks they agree).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["sqrt_controller", "step_loop", "warm_up"]


@njit(cache=True)
def sqrt_controller(error: float, p: float, accel: float, dt: float) -> float:
    """ArduPilot's sqrt_controller (AP_Math/control.cpp), as documented: linear, then sqrt.

    ``error`` rad, ``p`` 1/s, ``accel`` rad/s² (<= 0: linear only), ``dt`` s (> 0: the output never
    overshoots the error in one step). Returns the rate, rad/s.
    """
    if accel <= 0:
        out = error * p
    elif p == 0:
        out = math.copysign(math.sqrt(2 * accel * abs(error)), error)
    else:
        linear = accel / p**2
        out = error * p if abs(error) <= linear else math.copysign(math.sqrt(2 * accel * (abs(error) - linear / 2)), error)
    if dt > 0:
        out = max(min(out, abs(error) / dt), -abs(error) / dt)
    return out


@njit(cache=True)
def _biquad_step(x: float, c: np.ndarray, s1: float, s2: float) -> tuple[float, float, float]:
    """One sample of the biquad ``c = (b0, b1, b2, a1, a2)``, direct form II transposed: ``(y, s1, s2)``."""
    y = c[0] * x + s1
    return y, c[1] * x - c[3] * y + s2, c[2] * x - c[4] * y


@njit(cache=True)
def step_loop(n: int, dt: float, nd: int, ad: float, bd: float, sqrt_loop: bool, sq_accel: float,
              tgt_a: np.ndarray, tgt_rate_a: np.ndarray, dmask: np.ndarray, at: float, ae: float, adf: float,
              gyro: np.ndarray, has_gyro: bool, plant_filter: np.ndarray, has_plant_filter: bool, al: float,
              kp: float, ki: float, kd: float, ff: float, imax: float, rate_max: float, ang_p: float,
              d_meas: bool, integrate_first: bool, scale: float,
              y: np.ndarray, u: np.ndarray, w: np.ndarray) -> int:
    """Run ``n`` samples of the loop into ``y`` (angle, rad), ``u`` (output) and ``w`` (rate, rad/s).

    ``gyro`` and ``plant_filter`` are biquads ``(b0, b1, b2, a1, a2)`` (direct form II transposed),
    used when ``has_*``; ``nd`` periods of delay before the lag ``al`` (``x += al (u - x)``) and the
    plant ``omega = ad omega + bd v``; ``kd`` is already negative for D on the measurement.
    Returns -1, or the sample at which the angle left ±10 rad or stopped being finite (the caller
    raises; the arrays are not complete then).
    """
    queue = np.zeros(nd + 1)  # a ring: the output of nd + 1 samples ago comes out
    head = 0
    theta = omega = u_lag = 0.0
    v = y1 = y2 = 0.0
    ftgt = err = deriv = integ = 0.0
    om_f = om_f_last = x1 = x2 = 0.0
    finite_scale = math.isfinite(scale)
    for k in range(n):
        if has_gyro:
            om_f, x1, x2 = _biquad_step(omega, gyro, x1, x2)
        else:
            om_f = omega
        if sqrt_loop:
            rate_t = sqrt_controller(tgt_a[k] - theta, ang_p, sq_accel, dt) + tgt_rate_a[k]
        else:
            rate_t = max(min(ang_p * (tgt_a[k] - theta), rate_max), -rate_max)
        ftgt += at * (rate_t - ftgt)
        err_last = err
        err += ae * ((ftgt - om_f) - err)
        if d_meas:
            deriv += adf * ((om_f - om_f_last) / dt - deriv)
            om_f_last = om_f
        else:
            deriv += adf * ((err - err_last) / dt - deriv)
        if integrate_first:  # before the output (AC_PID)
            integ = max(min(integ + ki * err * dt, imax), -imax)
        raw = kp * err + integ + kd * deriv + ff * ftgt
        out = max(min(raw, 1.0), -1.0)
        if not integrate_first:  # after the output (PX4), weighted, frozen while the output saturates that way
            weight = max(0.0, 1.0 - (err / scale) ** 2) if finite_scale else 1.0
            if raw == out or err * raw <= 0:
                integ = max(min(integ + ki * weight * err * dt, imax), -imax)
        u[k] = out
        delayed = queue[head]
        queue[head] = out + dmask[k]
        head = head + 1 if head < nd else 0
        u_lag += al * (delayed - u_lag)
        if has_plant_filter:
            v, y1, y2 = _biquad_step(u_lag, plant_filter, y1, y2)
        else:
            v = u_lag
        omega = ad * omega + bd * v
        theta += omega * dt
        y[k] = theta
        w[k] = omega
        if not math.isfinite(theta) or abs(theta) > 10:
            return k
    return -1


def warm_up() -> None:
    """Compile (or load from numba's cache) the loop now, e.g. on the ground before a flight, not in it."""
    z = np.zeros(2)
    coef = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    # one call compiles the one signature (the flags are run-time values, not types)
    step_loop(2, 0.0025, 1, 1.0, 0.0, True, 1.0, z, z, z, 1.0, 1.0, 1.0, coef, True, coef, False, 1.0,
              0.1, 0.1, 0.0, 0.0, 0.5, 10.0, 4.5, False, True, math.inf, np.zeros(2), np.zeros(2), np.zeros(2))
