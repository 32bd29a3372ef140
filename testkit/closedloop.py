"""Synthetic closed-loop step data with a known truth, for the identification tests and bench.

``simulate``: a double integrator ``b0/s^2`` with an input delay ``L`` (not a multiple of
the sample time) under a discrete 2-DOF PID with derivative filter, as on the
rig: the controller samples the quantized, noisy angle every ``dt`` and holds
its effort; the plant integrates the held, delayed, saturated effort plus an
unknown constant bias and a known disturbance step exactly.

``closed_loop`` / ``random_case`` / ``identify``: the truth table of unrecorded input
disturbances (tests/test_ident_disturbance.py), simulated with scipy: the plant's and the
PID's state-space models discretised exactly (zero-order hold), the fractional part of the
delay as two held sub-intervals per sample.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from identification import StepData, find_steps, fit_axis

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




def _zoh(a, b, h):
    """Exact ZOH matrices ``(Ad, Bd)`` of ``x' = a x + b u`` over ``h`` s (scipy)."""
    c = np.zeros((1, a.shape[0]))
    ad, bd, *_ = signal.cont2discrete((a, b, c, np.zeros((1, 1))), h, method="zoh")
    return ad, bd


NOISE = math.radians(0.02)  # rad, white measurement noise on top of the 0.04 deg quantization


def closed_loop(b0, L, *, t_end=60.0, dt=0.01, bias=0.0, loads=(), setpoints=(), noise_std=NOISE,
                quant=QUANT, seed=0, pid=None):
    """Closed-loop data of ``b0/s^2 e^{-Ls}``: ``loads`` ``[(t, volts), ...]`` and ``bias`` (V) act at the plant
    input before the delay and are not logged; ``setpoints`` ``[(t, rad), ...]`` (held) are not logged either.

    The PID is ``Kp (beta r - y + (r - y)/(Ti s) - Td s/(N Td s + 1) y)`` with the gains of
    ``default_pid(b0, L)`` (or ``pid``), discretised by ZOH of its state-space form.
    """
    rng = np.random.default_rng(seed)
    g = pid or default_pid(b0, L)
    n = int(round(t_end / dt)) + 1
    t = dt * np.arange(n)
    r = np.zeros(n)
    for ts, level in sorted(setpoints):
        r[t >= ts] = level
    d = np.full(n, bias)
    for ts, volts in loads:
        d[t >= ts] += volts
    # plant x = [angle, rate]
    a_p, b_p = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [b0]])
    m = int(math.floor(L / dt + 1e-12))
    eps = L - m * dt
    # over [t_k, t_k+1) the plant gets the input of sample k-m-1 for eps s, then that of k-m
    sub = [(lag, _zoh(a_p, b_p, h)) for lag, h in ((m + 1, eps), (m, dt - eps)) if h > 1e-12]
    # controller states: integral of the error, derivative filter state (Td s/(N Td s + 1) = (1/N)(1 - 1/(N Td s + 1)))
    tf = g["N"] * g["Td"]
    a_c = np.array([[0.0, 0.0], [0.0, -1.0 / tf]])
    b_c = np.array([[1.0 / g["Ti"], 0.0], [0.0, 1.0 / tf]])  # inputs [e, y]
    c_full = np.zeros((1, 2))
    ad_c, bd_c, *_ = signal.cont2discrete((a_c, b_c, c_full, np.zeros((1, 2))), dt, method="zoh")
    x_p, x_c = np.zeros(2), np.zeros(2)
    applied = np.zeros(n)
    u_log, y_log = np.zeros(n), np.zeros(n)
    noise = noise_std * rng.standard_normal(n)
    for k in range(n):
        meas = x_p[0] + noise[k]
        meas = quant * round(meas / quant) if quant > 0 else meas
        y_log[k] = meas
        deriv = (g["Td"] / tf) * (meas - x_c[1])  # Td s/(N Td s + 1) y = (Td/tf)(y - low-passed y)
        u = g["Kp"] * (g["beta"] * r[k] - meas + x_c[0] - deriv)
        x_c = ad_c @ x_c + bd_c @ np.array([r[k] - meas, meas])
        u_log[k] = u
        applied[k] = u + d[k]
        for lag, (ad, bd) in sub:
            x_p = ad @ x_p + bd[:, 0] * (applied[k - lag] if k >= lag else 0.0)
    return StepData(t=t, u=u_log, y=y_log, axis="roll", source="synthetic, unrecorded disturbances")


def random_case(seed):
    """One row of the truth table: plant, bias, set-point steps and 0-3 load steps, all seeded."""
    rng = np.random.default_rng(1000 + seed)
    b0 = float(np.exp(rng.uniform(np.log(0.05), np.log(0.5))))
    L = float(rng.uniform(0.03, 0.2))
    bias = float(rng.uniform(-0.5, 0.5))
    times = np.cumsum(rng.uniform(4.0, 8.0, size=12)) - 2.0
    setpoints = [(float(ts), math.radians(float(rng.uniform(-8.0, 8.0)))) for ts in times if ts < 58.0]
    n_loads = seed % 4  # 0, 1, 2, 3 in turn: six cases each
    loads = [(float(rng.uniform(5.0, 55.0)), float(rng.choice([-1, 1]) * rng.uniform(0.5, 3.0))) for _ in range(n_loads)]
    return dict(b0=b0, L=L, bias=bias, setpoints=setpoints, loads=loads, seed=seed)


def identify(case):
    """What ``mavtune identify log.csv`` does: windows found without a set-point, then the default fit."""
    data = closed_loop(case["b0"], case["L"], bias=case["bias"], loads=case["loads"], setpoints=case["setpoints"],
                       seed=case["seed"])
    return data, fit_axis(data, None, find_steps(data) or None)
