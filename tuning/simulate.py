"""Fixed-step closed-loop simulation with the true input delay (a delay buffer, not Padé).

The paper's scenario: a set-point step at t = 0, then a step disturbance at the plant
input at ``d_time`` (eq. (1): ``Y = G e^{-Ls} (U + D)``, so the delay applies to d too).
The plant's rational part is discretised exactly (zero-order hold), the controller with
Tustin's rule, and the delay is an exact shift register of ``L/dt`` samples (``dt`` is
chosen so that ``L/dt`` is an integer).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from identification.models import PlantModel
from tuning.errors import SpecError
from tuning.pid import PID2DOF

__all__ = ["Scenario", "SimResult", "SimIndices", "default_scenario", "simulate_closed_loop", "indices"]

_MAX_STEPS = 400_000
#: Largest steps x states of one simulation (8 bytes each: 400 MB).
_MAX_CELLS = 50_000_000


@dataclass(frozen=True)
class Scenario:
    """Set-point step then disturbance step.

    Parameters
    ----------
    t_end : float
        Simulated time in s.
    d_time : float
        Time of the disturbance step in s (``0 < d_time < t_end``).
    r_step : float, optional
        Set-point step (output units, rad on the rig). Default 1.
    d_step : float, optional
        Disturbance step at the plant input (V on the rig). Default -1 (the paper's).
    dt_max : float, optional
        Largest step in s; the step used divides L exactly. Default 0.002.
    """

    t_end: float
    d_time: float
    r_step: float = 1.0
    d_step: float = -1.0
    dt_max: float = 0.002

    def __post_init__(self) -> None:
        for name in ("t_end", "d_time", "r_step", "d_step", "dt_max"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SpecError(f"{name} must be a finite number, got {v!r}")
        if self.t_end <= 0 or self.dt_max <= 0:
            raise SpecError("t_end and dt_max must be > 0 s")
        if not 0 < self.d_time < self.t_end:
            raise SpecError(f"d_time must be in (0, t_end={self.t_end:g}) s, got {self.d_time:g}")

    def step(self, L: float) -> float:
        """The simulation step (s): at most ``dt_max`` and ``t_end/_MAX_STEPS``, dividing L."""
        dt = max(self.dt_max, self.t_end / _MAX_STEPS)
        if L > 0:
            dt = L / math.ceil(L / dt - 1e-9)
        return dt

    def to_dict(self) -> dict:
        return asdict(self)


def default_scenario(model: PlantModel, pid: PID2DOF, *, r_step: float = 1.0, d_step: float = -1.0) -> Scenario:
    """The default test: disturbance at ``5 Ti + 10 L`` (set-point response settled), run twice as long.

    The step is kept at most 0.004 s (well below the 0.01 s on-board period) and at most 1/5000 of the run,
    but not below L/400 (slow processes with long delays).
    """
    d_time = 5.0 * pid.Ti + 10.0 * model.L
    t_end = 2.0 * d_time
    dt = min(0.004, t_end / 5000)
    if model.L > 0:
        dt = max(dt, model.L / 400.0)  # a long delay needs no finer step than L/400 (and no 3000-sample delay line)
    return Scenario(t_end=t_end, d_time=d_time, r_step=r_step, d_step=d_step, dt_max=dt)


@dataclass
class SimResult:
    """Simulated signals on the fixed time grid.

    Attributes
    ----------
    t : ndarray
        Time, s.
    r, y : ndarray
        Set-point and output (rad on the rig).
    u : ndarray
        Controller effort (V).
    d : ndarray
        Disturbance at the plant input, before the delay (V).
    scenario : Scenario
    """

    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    d: np.ndarray
    scenario: Scenario

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


def simulate_closed_loop(
    model: PlantModel,
    pid: PID2DOF,
    *,
    t_end: float | None = None,
    dt: float | None = None,
    r_step: float = 1.0,
    d_step: float = -1.0,
    d_time: float | None = None,
    scenario: Scenario | None = None,
) -> SimResult:
    """Simulate the 2-DOF PID on the delayed plant for the set-point/disturbance scenario.

    Parameters
    ----------
    model : PlantModel
    pid : PID2DOF
        Must be proper (``alpha > 0`` needs ``tau > 0``).
    t_end, d_time : float or None, optional
        Run length and disturbance time in s; ``None`` takes :func:`default_scenario`'s.
    dt : float or None, optional
        Largest step in s (the step used divides L). Default 0.004 or t_end/5000.
    r_step, d_step : float, optional
        Set-point step and disturbance step. Defaults 1 and -1.
    scenario : Scenario or None, optional
        Overrides the four arguments above.

    Returns
    -------
    SimResult
    """
    import control

    if scenario is None:
        base = default_scenario(model, pid, r_step=r_step, d_step=d_step)
        t_end = base.t_end if t_end is None else t_end
        d_time = (base.d_time if t_end == base.t_end else t_end / 2) if d_time is None else d_time
        scenario = Scenario(t_end=t_end, d_time=d_time, r_step=r_step, d_step=d_step,
                            dt_max=(min(0.004, t_end / 5000) if dt is None else dt))
    step = scenario.step(model.L)
    n_steps = int(round(scenario.t_end / step)) + 1
    kd = int(round(model.L / step))

    plant = control.ss(control.tf(model.num, model.den))
    Ap, Bp = _zoh(np.asarray(plant.A, dtype=float), np.asarray(plant.B, dtype=float), step)
    Cp = np.asarray(plant.C, dtype=float)
    Ac, Bc, Cc, Dc = _tustin(pid.state_space(), step)
    npl, nc = Ap.shape[0], Ac.shape[0]
    nx = npl + kd + nc
    if n_steps * nx > _MAX_CELLS:
        raise SpecError(f"simulation of {scenario.t_end:.4g} s at a {step:.3g} s step with a {kd}-sample delay line "
                        f"needs {n_steps} x {nx} states (limit {_MAX_CELLS:.0e}): shorten t_end or coarsen the step")
    ip, iz, ic = slice(0, npl), slice(npl, npl + kd), slice(npl + kd, nx)
    # Output rows over the augmented state X = [plant, delay line, controller], inputs v = [r, d].
    y_row = np.zeros(nx)
    y_row[ip] = Cp[0]
    u_row = np.zeros(nx)
    u_row[ic] = Cc[0]
    u_row += Dc[0, 1] * y_row
    u_in = np.array([Dc[0, 0], 0.0])
    w_row, w_in = u_row, u_in + np.array([0.0, 1.0])  # plant input before the delay: u + d
    A = np.zeros((nx, nx))
    Bv = np.zeros((nx, 2))
    if kd > 0:
        delayed_row = np.zeros(nx)
        delayed_row[npl + kd - 1] = 1.0
        delayed_in = np.zeros(2)
        A[npl, :] = w_row
        Bv[npl, :] = w_in
        for j in range(1, kd):
            A[npl + j, npl + j - 1] = 1.0
    else:
        delayed_row, delayed_in = w_row, w_in
    A[ip, ip] = Ap
    A[ip, :] += Bp @ delayed_row[None, :]
    Bv[ip, :] += Bp @ delayed_in[None, :]
    A[ic, :] = Bc[:, 1:2] @ y_row[None, :]
    A[ic, ic] += Ac
    Bv[ic, 0] = Bc[:, 0]

    t = np.arange(n_steps) * step
    r = np.full(n_steps, float(scenario.r_step))
    d = np.where(t >= scenario.d_time - 0.5 * step, float(scenario.d_step), 0.0)
    v = np.stack([r, d], axis=1)
    X = np.zeros((n_steps, nx))
    x = np.zeros(nx)
    BvT = Bv @ v.T
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(n_steps):
            X[k] = x
            x = A @ x + BvT[:, k]
            if not np.isfinite(x).all():
                X[k + 1 :] = np.nan
                break
        y = X @ y_row
        u = X @ u_row + v @ u_in
    return SimResult(t=t, r=r, y=y, u=u, d=d, scenario=scenario)


# Discretisation with numpy: on the shared 2-core machine scipy 1.17's batched
# linalg.solve/expm cost ~20 ms per call under load (numpy's LAPACK call ~30 us), and a
# simulation needs two of them. Results equal control.c2d's (tests/test_tuning_simulate.py).
def _zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via exp([[A, B], [0, 0]] dt)."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * dt, B * dt
    norm = np.max(np.sum(np.abs(M), axis=1)) if M.size else 0.0
    if norm > 0.5:
        import scipy.linalg

        E = scipy.linalg.expm(M)
    else:
        # Taylor series: 20 terms are exact to rounding for ||M|| <= 0.5 (0.5^20/20! ~ 4e-25).
        E = np.eye(n + m)
        term = np.eye(n + m)
        for j in range(1, 21):
            term = term @ M / j
            E = E + term
    return E[:n, :n], E[:n, n:]


def _tustin(sys, dt: float):
    """Bilinear (Tustin) discretisation of a state space, as ``control.c2d(..., "tustin")``."""
    A, B, C, D = (np.asarray(M, dtype=float) for M in (sys.A, sys.B, sys.C, sys.D))
    n = A.shape[0]
    inv = np.linalg.inv(np.eye(n) - A * dt / 2)
    Ad = inv @ (np.eye(n) + A * dt / 2)
    Bd = inv @ B * dt
    Cd = C @ inv
    Dd = D + C @ Bd / 2
    return Ad, Bd, Cd, Dd


@dataclass(frozen=True)
class SimIndices:
    """Time-domain indices of one simulation, set-point and disturbance parts apart.

    Computed by :func:`tuning.performance.window_indices` (the one definition, docs/tuning.md):
    errors ``e = r - y``, trapezoidal integration. Set-point part ``0 <= t < d_time``,
    normalised by ``|r_step|``; disturbance part ``t >= d_time`` (ITAE weighted by
    ``t - d_time``), normalised by ``|d_step|`` (so ``IAE_d`` is per unit disturbance,
    comparable with eq. (25)). ``TV = TV_setpoint + TV_disturbance``. Non-finite
    (unstable) give nan; ``u_peak`` is the largest ``|u|`` of the run.
    """

    IAE: float
    ITAE: float
    RMSE: float
    TV: float
    IAE_d: float
    ITAE_d: float
    RMSE_d: float
    TV_setpoint: float
    TV_disturbance: float
    overshoot_pct: float
    settling_s: float
    u_peak: float

    def to_dict(self) -> dict:
        return asdict(self)


def indices(sim: SimResult) -> SimIndices:
    """IAE, ITAE, RMSE, TV and the disturbance-part indices of ``sim`` (:mod:`tuning.performance`)."""
    from tuning.performance import window_indices

    t = sim.t
    sc = sim.scenario
    e = sim.r - sim.y
    sp = t < sc.d_time
    dp = ~sp
    r0 = sc.r_step
    nan4 = (math.nan,) * 4
    s_ix = window_indices(t[sp], e[sp], sim.u[sp], t0=0.0, scale=r0) if r0 != 0 and sp.sum() > 1 else None
    d_ix = (window_indices(t[dp], e[dp], sim.u[dp], t0=sc.d_time, scale=sc.d_step)
            if sc.d_step != 0 and dp.sum() > 1 else None)
    iae, itae, rmse, tv_s = (s_ix.IAE, s_ix.ITAE, s_ix.RMSE, s_ix.TV) if s_ix else nan4
    iae_d, itae_d, rmse_d, tv_d = (d_ix.IAE, d_ix.ITAE, d_ix.RMSE, d_ix.TV) if d_ix else nan4
    y_sp = sim.y[sp]
    with np.errstate(invalid="ignore"):
        overshoot = max(0.0, float(100.0 * (np.max(y_sp / r0) - 1.0))) if r0 != 0 else math.nan
    outside = np.nonzero(~(np.abs(e[sp]) <= 0.02 * abs(r0)))[0]
    settling = float(t[sp][outside[-1] + 1]) if len(outside) and outside[-1] + 1 < sp.sum() else (0.0 if not len(outside) else math.nan)

    def fin(x: float) -> float:
        x = float(x)
        return x if math.isfinite(x) else math.nan

    return SimIndices(
        IAE=iae, ITAE=itae, RMSE=rmse, TV=fin(tv_s + tv_d) if s_ix and d_ix else fin(tv_s if s_ix else tv_d),
        IAE_d=iae_d, ITAE_d=itae_d, RMSE_d=rmse_d, TV_setpoint=tv_s, TV_disturbance=tv_d,
        overshoot_pct=fin(overshoot), settling_s=fin(settling), u_peak=fin(np.max(np.abs(sim.u))),
    )
