"""Step tests of processes of any order with a known truth, for the model-mismatch tests and bench.

``step_test``: an open-loop step of the input of ``num/den e^{-Ls}`` (python-control order), sampled every
``dt`` with white noise on ``y``. ``closed_loop_step``: the same process under a discrete PI(D) that samples the
noisy output every ``dt`` and holds its effort, a set-point step. Both are exact: the plant's state-space model
is discretised by its matrix exponential (zero-order hold), the fractional part of the delay as two held
sub-intervals per sample (as in :mod:`testkit.closedloop`).

``ls_reference``: the direct least-squares fit of FOPTD / SOPTD (``scipy.optimize.least_squares`` on the
simulated response to the recorded input) that the identification is compared with.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import linalg, optimize, signal

from identification import StepData

__all__ = ["step_test", "closed_loop_step", "simulate_input", "ls_reference", "NOISE"]

NOISE = 0.005  #: white output noise, fraction of the step response's size (0.5 %)


def _ss(num, den):
    a, b, c, d = signal.tf2ss(np.atleast_1d(np.asarray(num, float)), np.asarray(den, float))
    return a, b[:, 0], c[0], float(d[0, 0])


def _zoh(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n], m[:n, n] = a * h, b * h
    e = linalg.expm(m)
    return e[:n, :n], e[:n, n]


def simulate_input(num, den, L: float, t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Noise-free output of ``num/den e^{-Ls}`` at the uniform times ``t`` (s) for the held input ``u``
    (``u[k]`` from ``t[k]`` to ``t[k+1]``, ``u[0]`` before ``t[0]``), starting at rest at that input's equilibrium
    (a process with a pole at 0 starts at rest at 0).

    Exact: over each sample the plant gets ``u[k-m-1]`` for the fraction ``eps`` of the delay, then ``u[k-m]``;
    ``x+ = Ad x + Ad2 Bd1 u[k-m-1] + Bd2 u[k-m]`` filtered as two discrete transfer functions (``lfilter``).
    """
    a, b, c, d = _ss(num, den)
    dt = float(t[1] - t[0])
    m = int(math.floor(L / dt + 1e-12))
    eps = L - m * dt
    ad1, bd1 = _zoh(a, b, eps)
    ad2, bd2 = _zoh(a, b, dt - eps)
    ad = ad2 @ ad1
    gain0 = float(c @ -np.linalg.solve(a, b) + d) if abs(np.linalg.det(a)) > 1e-12 else 0.0
    v = u - u[0]
    shifted = [np.concatenate([np.zeros(min(lag, v.size)), v[: max(v.size - lag, 0)]]) for lag in (m + 1, m)]
    y = np.full(t.size, gain0 * u[0]) + d * shifted[1]
    for bcol, x in ((ad2 @ bd1, shifted[0]), (bd2, shifted[1])):
        num_d, den_d = signal.ss2tf(ad, bcol[:, None], c[None, :], np.zeros((1, 1)))
        y += signal.lfilter(np.ravel(num_d), np.ravel(den_d), x)
    return y


def step_test(num, den, L: float = 0.0, *, t_end: float, dt: float, t_step: float, amplitude: float = 1.0,
              noise: float = NOISE, seed: int = 0, axis: str = "roll") -> StepData:
    """Open-loop step test: ``u`` 0 then ``amplitude`` from ``t_step`` (s); ``y`` with white noise of ``noise``
    times the static gain's response (or, for an integrating process, of the response at ``t_end``)."""
    n = int(round(t_end / dt)) + 1
    t = dt * np.arange(n)
    u = np.where(t >= t_step - 1e-9, amplitude, 0.0)
    y0 = simulate_input(num, den, L, t, u)
    scale = float(np.ptp(y0)) or 1.0
    rng = np.random.default_rng(seed)
    return StepData(t=t, u=u, y=y0 + noise * scale * rng.standard_normal(n), axis=axis, source="synthetic open-loop step")


def closed_loop_step(num, den, L: float, pid: dict, *, t_end: float, dt: float, t_step: float, amplitude: float = 1.0,
                     noise: float = NOISE, seed: int = 0, axis: str = "roll") -> StepData:
    """Closed-loop set-point step of ``num/den e^{-Ls}`` under ``Kp (beta r - y + (r - y)/(Ti s) - Td s/(N Td s + 1) y)``
    (``pid``: ``Kp, Ti`` and optional ``Td`` (0), ``N`` (0.1), ``beta`` (1)), sampled and held every ``dt``.

    White noise of ``noise · amplitude`` on the measured ``y``; ``u`` (the effort) and ``y`` are logged, the
    set-point ``r`` too.
    """
    a, b, c, d = _ss(num, den)
    Kp, Ti = float(pid["Kp"]), float(pid["Ti"])
    Td, N, beta = float(pid.get("Td", 0.0)), float(pid.get("N", 0.1)), float(pid.get("beta", 1.0))
    n = int(round(t_end / dt)) + 1
    t = dt * np.arange(n)
    r = np.where(t >= t_step - 1e-9, amplitude, 0.0)
    m = int(math.floor(L / dt + 1e-12))
    eps = L - m * dt
    sub = [(lag, _zoh(a, b, h)) for lag, h in ((m + 1, eps), (m, dt - eps)) if h > 1e-12]
    rng = np.random.default_rng(seed)
    e_noise = noise * abs(amplitude) * rng.standard_normal(n)
    x = np.zeros(a.shape[0])
    integ, filt = 0.0, 0.0
    tf = N * Td
    alpha = math.exp(-dt / tf) if tf > 0 else 0.0
    u, y_log = np.zeros(n), np.zeros(n)
    for k in range(n):
        meas = c @ x + d * (u[k - m] if k >= m else 0.0) + e_noise[k]
        y_log[k] = meas
        deriv = (Td / tf) * (meas - filt) if tf > 0 else 0.0
        u[k] = Kp * (beta * r[k] - meas + integ - deriv)
        integ += dt / Ti * (r[k] - meas)
        if tf > 0:
            filt = alpha * filt + (1.0 - alpha) * meas
        for lag, (ad, bd) in sub:
            x = ad @ x + bd * (u[k - lag] if k >= lag else 0.0)
    return StepData(t=t, u=u, y=y_log, r=r, axis=axis, source="synthetic closed-loop step")


def ls_reference(data: StepData, structure: str, *, delay_max: float, start: dict | None = None) -> dict:
    """Direct least-squares fit of ``K e^{-Ls}/(T s + 1)`` (``foptd``) or ``K e^{-Ls}/((T1 s + 1)(T2 s + 1))``
    (``soptd``): the model simulated from the recorded input (at rest at its first value) against ``y``
    (``scipy.optimize.least_squares``), multi-started over the delay (``soptd`` also from ``start``, a ``foptd``
    result: its lag split in two).

    Returns ``{"K", "T" (list, s), "L" (s), "r2"}`` of the best fit (``r2`` about the mean of ``y``).
    """
    t, u, y = data.t, data.u, data.y
    sst = float(np.sum((y - y.mean()) ** 2))

    def model(p):
        den = np.array([1.0])
        for tau in p[1:-1]:
            den = np.polymul(den, [tau, 1.0])
        return simulate_input([p[0]], den, p[-1], t, u)

    span = float(t[-1] - t[0])
    k0 = float(np.ptp(y) / max(np.ptp(u), 1e-12))
    if structure == "foptd":
        starts = [[k0, T0, L0] for L0 in (0.05 * delay_max, 0.3 * delay_max) for T0 in (0.02 * span, 0.1 * span)]
    else:
        starts = [[k0, 0.01 * span, 0.005 * span, 0.1 * delay_max]]
        if start is not None:
            T = start["T"][0]
            starts += [[start["K"], 0.6 * T, 0.4 * T, start["L"]], [start["K"], 0.5 * T, 0.5 * T, 0.5 * start["L"]]]
    best = None
    for p0 in starts:
        n_lags = len(p0) - 2
        lo = [-np.inf] + [1e-6] * n_lags + [0.0]
        hi = [np.inf] + [10.0 * span] * n_lags + [max(delay_max, 1e-9)]
        p0 = list(np.clip(p0, np.array(lo) + 1e-9, np.array(hi) - 1e-9))
        res = optimize.least_squares(lambda p: model(p) - y, p0, bounds=(lo, hi), x_scale="jac", max_nfev=100)
        if best is None or res.cost < best.cost:
            best = res
    assert best is not None
    ssr = 2.0 * float(best.cost)
    return {"K": float(best.x[0]), "T": [float(v) for v in best.x[1:-1]], "L": float(best.x[-1]), "r2": 1.0 - ssr / sst}
