"""Synthetic closed-loop step data for the identification tests (and bench).

A double integrator ``b0/s^2`` with an input delay ``L`` (not a multiple of
the sample time) under a discrete 2-DOF PID with derivative filter, as on the
rig: the controller samples the quantized, noisy angle every ``dt`` and holds
its effort; the plant integrates the held, delayed, saturated effort plus an
unknown constant bias and a known disturbance step exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from identification import StepData

RIG_B0, RIG_L = 0.1, 0.12  # the paper's hover model 0.1/s^2 e^{-0.12 s}
RIG_PID = dict(Kp=113.7, Ti=1.84, Td=0.32, N=0.1, beta=0.0)  # Table 3, "LQR synth." (stable with L = 0.12)
QUANT = math.radians(0.04)  # encoder resolution of the rig


def default_pid(b0: float, L: float) -> dict:
    """A stabilising PID for ``b0/s^2 e^{-Ls}``: crossover ``wc = min(4, 0.4/L)``, ``Td·wc = 3``, ``Ti·wc = 10``.

    Phase margin about 66 deg minus ``L·wc`` (<= 23 deg) minus the filter lag.
    """
    wc = min(4.0, 0.4 / L) if L > 0 else 4.0
    return dict(Kp=wc * wc / (b0 * math.sqrt(10.0)), Ti=10.0 / wc, Td=3.0 / wc, N=0.05, beta=0.0)


def step_setpoint(t: np.ndarray, amplitude: float = math.radians(5.0), period: float = 10.0) -> np.ndarray:
    """The paper's experiment: +a at 1 s, 0 at ``period`` + 1, -a, 0, ... (square wave of steps)."""
    phase = np.floor((t - 1.0) / period).astype(int)
    pattern = np.array([amplitude, 0.0, -amplitude, 0.0])
    return np.where(t < 1.0, 0.0, pattern[np.mod(phase, 4)])


def simulate(
    b0: float = RIG_B0,
    L: float = RIG_L,
    *,
    t_end: float = 40.0,
    dt: float = 0.01,
    noise_std: float = 0.0,
    quant: float = QUANT,
    bias: float = 0.0,
    d_step: float = 0.0,
    d_time: float = 31.0,
    u_limit: float = 10.0,
    pid: dict | None = None,
    seed: int = 0,
    amplitude: float = math.radians(5.0),
    period: float = 10.0,
    ar_noise: float = 0.0,
) -> StepData:
    """Closed-loop data of ``b0/s^2 e^{-Ls}``.

    ``bias`` (V) is an unknown constant input disturbance (not logged);
    ``d_step`` (V) a known disturbance from ``d_time`` on, logged in ``d``.
    Noise: Gaussian ``noise_std`` (rad), AR(1) with coefficient ``ar_noise``
    (0 = white), then quantization to ``quant`` (rad). ``u`` is logged before
    the actuator limit ``u_limit`` (V) clips it.
    """
    rng = np.random.default_rng(seed)
    gains = pid or default_pid(b0, L)
    Kp, Ti, Td, N, beta = gains["Kp"], gains["Ti"], gains["Td"], gains["N"], gains["beta"]
    n = int(round(t_end / dt)) + 1
    t = dt * np.arange(n)
    r = step_setpoint(t, amplitude, period)
    d = np.where(t >= d_time, d_step, 0.0)
    m = int(math.floor(L / dt + 1e-12))
    eps = L - m * dt  # fraction of a sample in the delay
    applied = np.zeros(n)  # saturated effort + known disturbance, as the plant gets it (before the delay)
    u_log, y_meas = np.zeros(n), np.zeros(n)
    pos, vel = 0.0, 0.0
    integ, dstate, noise = 0.0, 0.0, 0.0
    tf = N * Td
    for k in range(n):
        noise = ar_noise * noise + math.sqrt(1.0 - ar_noise**2) * noise_std * rng.standard_normal()
        meas = pos + noise
        if quant > 0:
            meas = quant * round(meas / quant)
        y_meas[k] = meas
        # derivative Td s/(N Td s + 1) on -y, exact discretisation of the filter
        if tf > 0:
            a = math.exp(-dt / tf)
            dterm = (Td / tf) * (-meas) - dstate
            dstate = a * dstate + (1 - a) * (Td / tf) * (-meas)
        else:
            dterm = 0.0
        u = Kp * (beta * r[k] - meas + integ + dterm)
        integ += dt / Ti * (r[k] - meas)
        u_log[k] = u
        applied[k] = max(-u_limit, min(u_limit, u)) + d[k]
        # plant over [t_k, t_k+1): input index k-m-1 for eps s, then k-m
        for j, span in ((k - m - 1, eps), (k - m, dt - eps)):
            if span <= 0:
                continue
            acc = b0 * ((applied[j] if j >= 0 else 0.0) + bias)
            pos += vel * span + 0.5 * acc * span * span
            vel += acc * span
    return StepData(t=t, u=u_log, y=y_meas, r=r, d=d if d_step else None, axis="roll", source="synthetic")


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
