"""Fitting ``b0/s^2 e^{-Ls}``, ``b0/(s + a0) e^{-Ls}`` and ``b0/(s^2 + a1 s + a0) e^{-Ls}`` from closed-loop data.

Every structure is fitted in its *integral* form: integrating the model equation
``y^(k) + ... + a0 y = b0 (u(t - L) + d(t))`` ``k`` times from each window's start gives

    y = b0 I^k u(t - L) - a_{k-1} I y - ... + sum_i c_i tau^i / i! + sum_j s_j (t - t_j)_+^k / k!

which for a fixed delay ``L`` and fixed disturbance times ``t_j`` is *linear* in ``b0``, the
denominator, the initial conditions and constant input bias (``c_i``) and the sizes of the
unrecorded input steps (``s_j = b0 Δ_j``). The input integrals are exact for the held input at any
``L``; the output integrals are trapezoidal (no differentiation of a noisy signal). So the delay is one
scalar minimisation of a concentrated sum of squares, and everything else is linear least squares.

Unrecorded input changes (a gust, a payload shift) are found from the data: a local change-point scan of the
output less a model that the steps do not spoil (a trimmed fit in pieces) proposes them, the delay and the step
times are refined together (variable projection), and the number of steps is chosen by BIC with the residuals'
effective sample size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from scipy import integrate, optimize, stats
from threadpoolctl import threadpool_limits

from identification.data import StepData
from identification.exceptions import IdentificationError, NotIdentifiableError
from identification.models import DisturbanceStep, IdentifiedAxis, PlantModel, Structure
from identification.response import HeldInput, discretize, filter_first_integral, free_responses
from identification.uncertainty import effective_samples, hac_covariance
from identification.lagbound import _OutputError, unmodelled_lag

__all__ = ["fit_axis", "model_response", "default_structure", "DEFAULT_DELAY_BOUNDS", "DEFAULT_U_LIMIT"]

DEFAULT_DELAY_BOUNDS = (0.0, 0.5)  #: s, search range of L
DEFAULT_U_LIMIT = 10.0  #: V, actuator limit of the rig
_MIN_SAMPLES = 20
# The rate loop's FOPTD with a0 held at its physical bound 0, b0/s e^{-Ls} (_fit_structure): internal, not a structure
# of fit_axis
_A0_AT_BOUND = "foptd, a0 = 0"
# integration order k, number of denominator terms
_ORDER = {"di": (2, 0), "foptd": (1, 1), "soptd": (2, 2), _A0_AT_BOUND: (1, 0)}
_QUIET_LEAD = 20  # samples: an input still this long from the log start was still before it (a test from rest)
_QUIET_TOL = 0.03  # "still": within this fraction of the input's range of its first value
_STEP_EDGE = 0.3  # s: no disturbance step this close to a window's ends (it would be a bias or nothing)
_STEP_PENALTY = 3.0  # BIC penalty per step in units of log(n_eff): its size, its time, and the search over times
_ZONE_WEIGHT = 4.0  # extra penalty (x _STEP_PENALTY) of a step where a recorded input change's response misfits


@dataclass
class _Windows:
    """Fit samples of every window (original grid)."""

    t: list[np.ndarray]
    y: list[np.ndarray]
    keep: list[np.ndarray]  # cost mask (False = saturated sample or before the known input history)
    spans: list[tuple[float, float]]
    warnings: list[str] = field(default_factory=list)
    n_saturated: int = 0
    n_total: int = 0


def _parse_structure(structure, data: StepData) -> str:
    if structure is None:
        return default_structure(data)
    value = structure.value if isinstance(structure, Structure) else str(structure).lower()
    if value not in ("di", "foptd", "soptd", "auto"):
        raise IdentificationError(f"structure must be one of di, foptd, soptd, auto (or None); got {structure!r}")
    return value


def default_structure(data: StepData) -> str:
    """The structure the data call for: ``foptd`` (rate loop, ``b0/(s + a0)``) where ``y`` is a body rate,
    else ``di`` (the attitude angle of a hovering vehicle, ``b0/s^2``)."""
    return "foptd" if data.loop == "rate" else "di"


def _parse_windows(data: StepData, window) -> list[tuple[float, float]]:
    if window is None:
        if data.segments:
            return [(float(a), float(b)) for a, b in data.segments]
        return [(float(data.t[0]), float(data.t[-1]))]
    items = [window] if np.ndim(window) == 1 and len(window) == 2 and np.isscalar(window[0]) else list(window)
    out = []
    for item in items:
        try:
            t0, t1 = (float(v) for v in item)
        except (TypeError, ValueError):
            raise IdentificationError(f"window must be (t0, t1) in s or a list of them, got {window!r}") from None
        if not t1 > t0:
            raise IdentificationError(f"window end must be after its start, got {t0:g}:{t1:g}")
        lo, hi = max(t0, data.t[0]), min(t1, data.t[-1])
        if hi - lo <= 0:
            raise IdentificationError(f"window {t0:g}:{t1:g} s lies outside the data ({data.t[0]:g}..{data.t[-1]:g} s)")
        out.append((float(lo), float(hi)))
    return out


def _input(data: StepData, u_limit: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Plant input with the actuator limit applied, and the saturated-sample flags."""
    if u_limit is None:
        return data.plant_input, np.zeros(len(data), dtype=bool)
    if not u_limit > 0:
        raise IdentificationError(f"u_limit must be > 0 (or None), got {u_limit!r}")
    saturated = np.abs(data.u) >= u_limit * (1.0 - 1e-9)
    u = np.clip(data.u, -u_limit, u_limit)
    return (u if data.d is None else u + data.d), saturated


def _select(data: StepData, spans, saturated, history: float = 0.0) -> _Windows:
    """Samples of each window; ``history`` (s): the input before the log start is unknown, so the first
    ``history`` s of the log (the largest delay) are left out of the cost."""
    win = _Windows([], [], [], [])
    for t0, t1 in spans:
        idx = np.nonzero((data.t >= t0) & (data.t <= t1))[0]
        t, y, sat = data.t[idx], data.y[idx], saturated[idx]
        if t.size < 4:
            win.warnings.append(f"window {t0:g}:{t1:g} s dropped: fewer than 4 samples")
            continue
        if sat.mean() > 0.9:
            win.warnings.append(f"window {t0:g}:{t1:g} s dropped: the input is saturated in {100 * sat.mean():.0f} % of it")
            continue
        keep = ~sat & (t >= data.t[0] + history)
        if keep.sum() < 4:
            win.warnings.append(f"window {t0:g}:{t1:g} s dropped: fewer than 4 samples after the log's first {history:g} s")
            continue
        win.t.append(t)
        win.y.append(y)
        win.keep.append(keep)
        win.n_saturated += int(sat.sum())
        win.n_total += int(sat.size)
        win.spans.append((float(t[0]), float(t[-1])))
    if not win.t:
        reason = "; ".join(win.warnings) or "no samples"
        raise NotIdentifiableError(f"no usable data window ({reason}); the input is saturated throughout or the window is too short")
    return win


def _block_diag(blocks: Sequence[np.ndarray]) -> np.ndarray:
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r : r + b.shape[0], c : c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out


def _orth(x: np.ndarray) -> np.ndarray:
    """Orthonormal basis of the columns of ``x`` (column-scaled QR; rank-deficient columns dropped)."""
    if x.shape[1] == 0:
        return np.zeros((x.shape[0], 0))
    scale = np.linalg.norm(x, axis=0)
    scale[scale == 0.0] = 1.0
    q, r = np.linalg.qr(x / scale)
    good = np.abs(np.diag(r)) > 1e-10 * max(1.0, float(np.abs(np.diag(r)).max()))
    return q[:, good]


def _linear_solve(design: np.ndarray, y: np.ndarray) -> np.ndarray:
    scale = np.linalg.norm(design, axis=0)
    scale[scale == 0.0] = 1.0
    coef, *_ = np.linalg.lstsq(design / scale, y, rcond=None)
    return coef / scale


class _Integral:
    """The integral form of one structure on the kept samples of every window.

    Columns: ``[forced(L), -I^1 y ... (n_a, shared), nuisance tau^i/i! (k + 1 per window, the last is the
    bias), steps (t - t_j)_+^k/k!]``.
    """

    def __init__(self, held: HeldInput, win: _Windows, kind: str, parent: tuple["_Integral", np.ndarray] | None = None,
                 same_windows: bool = False) -> None:
        """``parent``: a model on the same held input and a superset of the samples, and the indices of these
        samples in it (the forced columns, which do not depend on the windows, are taken from it);
        ``same_windows``: the windows are some of the parent's, whole (so are the grid's projected columns)."""
        self.held, self.win, self.kind = held, win, kind
        self.parent = parent
        self.same_windows = same_windows
        self.k, self.n_a = _ORDER[kind]
        self.t = np.concatenate([t[m] for t, m in zip(win.t, win.keep)])
        self.y = np.concatenate([y[m] for y, m in zip(win.y, win.keep)])
        self.window_of = np.concatenate([np.full(int(m.sum()), i) for i, m in enumerate(win.keep)])
        self.t0 = np.array([t[0] for t in win.t])
        blocks, yregs = [], []
        for t, y, keep in zip(win.t, win.y, win.keep):
            tau = t[keep] - t[0]
            blocks.append(np.column_stack([tau**i / math.factorial(i) for i in range(self.k + 1)]))
            ints, x = [], y
            for _ in range(self.n_a):
                x = integrate.cumulative_trapezoid(x, t, initial=0.0)
                ints.append(x[keep])
            yregs.append(np.column_stack(ints) if ints else np.zeros((int(keep.sum()), 0)))
        self.yregs = -np.concatenate(yregs)  # coefficients a_{k-1}, ..., a0 (I^1 y pairs with the highest)
        self.nuisance = _block_diag(blocks)
        self.rows = [np.flatnonzero(self.window_of == i) for i in range(len(win.t))]
        self._grids: dict = {}
        self._blockq: tuple | None = None
        self._grids_blocked: dict = {}
        self._last_forced: tuple[float, np.ndarray] | None = None
        self.zones: list[tuple[float, float]] = []  # response zones of recorded input changes (_response_zones)
        self.changes: list[float] = []  # times of the recorded input changes (_recorded_changes)
        self.step_zones: list[tuple[float, float]] = []  # and of the steps found, in a record that has recorded ones

    @property
    def n_lin_fixed(self) -> int:
        return 1 + self.n_a + self.nuisance.shape[1]

    def forced(self, L: float | np.ndarray) -> np.ndarray:
        if self.parent is not None:
            return self.parent[0].forced(L)[self.parent[1]]
        if np.ndim(L) == 0:  # the searches over step times ask for one delay many times: keep the last
            if self._last_forced is None or self._last_forced[0] != float(L):
                s = self.t - float(L)
                self._last_forced = (float(L), self.held.integral(s, self.k))
            return self._last_forced[1]
        s = self.t[:, None] - np.atleast_1d(L)[None, :]
        return self.held.integral(s.ravel(), self.k).reshape(s.shape)

    def delay_grid(self, bounds: tuple[float, float], dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The delays of the coarse search (step half a sample, at most 200) and their forced columns, cached."""
        key = (bounds, dt)
        if key not in self._grids and self.parent is not None:
            grid, x = self.parent[0].delay_grid(bounds, dt)
            self._grids[key] = (grid, x[self.parent[1]])
        if key not in self._grids:
            lo, hi = bounds
            step = max(dt / 2.0, (hi - lo) / 200.0)  # a bracket only: refined by the scalar search
            grid = np.arange(lo, hi + step / 2.0, step)
            self._grids[key] = (grid, self.forced(grid))
        return self._grids[key]

    def step_column(self, t_step: float, w: int) -> np.ndarray:
        col = np.zeros(self.t.size)
        r = self.rows[w]
        dt = np.maximum(self.t[r] - t_step, 0.0)
        col[r] = dt**self.k / math.factorial(self.k)
        return col

    def fixed(self, steps: Sequence[tuple[float, int]]) -> np.ndarray:
        cols = [self.yregs, self.nuisance] + [self.step_column(ts, w)[:, None] for ts, w in steps]
        return np.column_stack(cols)

    def design(self, L: float, steps) -> np.ndarray:
        return np.column_stack([self.forced(L), self.fixed(steps)])

    def blocked_grid(self, bounds: tuple[float, float], dt: float) -> np.ndarray:
        """The forced columns of :meth:`delay_grid` with the windows' polynomials projected out, cached."""
        key = (bounds, dt)
        if key not in self._grids_blocked:
            if self.parent is not None and self.same_windows:
                self._grids_blocked[key] = self.parent[0].blocked_grid(bounds, dt)[self.parent[1]]
            else:
                self._grids_blocked[key] = self.projector([])._blocks(self.delay_grid(bounds, dt)[1])
        return self._grids_blocked[key]

    def projector(self, steps) -> "_Projector":
        """The projection onto the complement of the columns that do not depend on ``L`` (``fixed(steps)``)."""
        return _Projector(self, steps)


class _Projector:
    """``x - P x`` for the columns ``fixed(steps)`` of a model: each window's polynomial block by block (the
    windows' rows are contiguous; one QR per window, once per model), then the few shared columns (``-I y``,
    steps) as projected. Many short windows (the pieces of the trimmed fit: 15 windows, 45 columns) cost a tenth
    of one QR of all the columns."""

    def __init__(self, model: _Integral, steps) -> None:
        if model._blockq is None:
            width = model.k + 1
            q_all = np.zeros((model.t.size, width))
            for i, rows in enumerate(model.rows):
                sl = slice(int(rows[0]), int(rows[-1]) + 1)
                qb = _orth(model.nuisance[sl, i * width : (i + 1) * width])
                q_all[sl, : qb.shape[1]] = qb
            model._blockq = (q_all, np.array([int(r[0]) for r in model.rows]), model.window_of)
        self.q_all, self.starts, self.block_of = model._blockq
        shared = [model.yregs] + [model.step_column(ts, w)[:, None] for ts, w in steps]
        self.q = _orth(self._blocks(np.column_stack(shared)))

    def _blocks(self, x: np.ndarray) -> np.ndarray:
        if x.ndim == 1:
            coef = np.add.reduceat(self.q_all * x[:, None], self.starts, axis=0)  # (windows, k+1)
            return x - np.einsum("nk,nk->n", self.q_all, coef[self.block_of])
        out = np.array(x, dtype=float, copy=True)
        ends = list(self.starts[1:]) + [x.shape[0]]
        for a, b in zip(self.starts, ends):  # matrices: a product per window (BLAS)
            qb = self.q_all[a:b]
            out[a:b] -= qb @ (qb.T @ out[a:b])
        return out

    def shared(self, x: np.ndarray) -> np.ndarray:
        """``x`` (the windows' polynomials already out) less its part in the shared columns."""
        return x - self.q @ (self.q.T @ x)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.shared(self._blocks(x))


def _ssr_of_delays(model: _Integral, perp: "_Projector", y_perp: np.ndarray, Ls: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
    """Concentrated residual sum of squares at each delay (the other columns projected out by ``perp``);
    ``x``: the forced columns at ``Ls`` with the windows' polynomials already projected out."""
    grid = x is not None
    x = perp.shared(x) if x is not None else perp(model.forced(Ls))
    xx = np.einsum("ij,ij->j", x, x)
    xy = x.T @ y_perp
    coef = np.where(xx > 1e-300, xy / np.maximum(xx, 1e-300), 0.0)
    if grid:  # a bracket only: yy - xy^2/xx (its rounding matters only between grid points of noise-free data)
        return float(y_perp @ y_perp) - coef * xy
    # the residual itself, not yy - xy^2/xx: on noise-free data that difference is all rounding
    r = y_perp[:, None] - x * coef
    return np.einsum("ij,ij->j", r, r)


def _solve_delay(model: _Integral, steps, bounds: tuple[float, float], dt: float, near: float | None = None) -> tuple[float, float]:
    """Delay by a grid over ``bounds`` (or only around ``near``) then bounded scalar refinement; returns ``(L, ssr)``."""
    perp = model.projector(steps)
    y_perp = perp(model.y)
    lo, hi = bounds
    if not hi > lo:
        return float(lo), float(_ssr_of_delays(model, perp, y_perp, np.array([lo]))[0])
    grid = model.delay_grid(bounds, dt)[0]
    x = model.blocked_grid(bounds, dt)  # the windows' polynomials out of the grid's columns: once per model
    if near is not None:  # a local search: the grid points within 3 of `near`
        i = int(np.clip(np.searchsorted(grid, near), 0, grid.size - 1))
        sel = slice(max(i - 3, 0), min(i + 4, grid.size))
        grid, x = grid[sel], x[:, sel]
    costs = _ssr_of_delays(model, perp, y_perp, grid, x)
    k = int(np.argmin(costs))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = optimize.minimize_scalar(lambda L: float(_ssr_of_delays(model, perp, y_perp, np.array([L]))[0]),
                                   bounds=(a, b), method="bounded", options={"xatol": 1e-6})
    at_grid = float(_ssr_of_delays(model, perp, y_perp, np.array([grid[k]]))[0])  # as the scalar search computes it
    if res.fun <= at_grid:
        return float(res.x), float(res.fun)
    return float(grid[k]), at_grid


def _step_scores(model: _Integral, q: np.ndarray, r: np.ndarray, w: int, taus: np.ndarray) -> np.ndarray:
    """Residual reduction of one added step at each time of ``taus`` in window ``w`` (a matched filter).

    ``r`` is orthogonal to the columns ``q``; the reduction is ``(c·r)^2 / |c - q qᵀc|^2`` for the step column
    ``c = (t - tau)_+^k / k!``. Expanding ``(t - tau)^k`` in powers of ``t`` turns every inner product into
    reverse cumulative sums, so all candidate times cost O(n p) together (times relative to the window start).
    """
    rows = model.rows[w]
    k = model.k
    t = model.t[rows] - model.t[rows][0]
    tau = taus - model.t[rows][0]
    rw, qw = r[rows], q[rows]
    pos = np.searchsorted(t, tau, side="right")  # first sample after each candidate

    def tail(x: np.ndarray) -> np.ndarray:  # sum over j >= pos of x[j], for every candidate
        cs = np.concatenate([np.cumsum(x[::-1], axis=0)[::-1], np.zeros((1,) + x.shape[1:])])
        return cs[pos]

    powers = [t**m for m in range(2 * k + 1)]
    fact = math.factorial(k)
    num = np.zeros(tau.size)
    proj = np.zeros((tau.size, qw.shape[1]))
    for m in range(k + 1):
        coef = math.comb(k, m) * (-tau) ** (k - m) / fact
        num += coef * tail(powers[m] * rw)
        proj += coef[:, None] * tail(powers[m][:, None] * qw)
    cc = np.zeros(tau.size)
    for m in range(2 * k + 1):
        cc += math.comb(2 * k, m) * (-tau) ** (2 * k - m) * tail(powers[m]) / fact**2
    den = cc - np.einsum("ij,ij->i", proj, proj)
    ok = den > 1e-9 * np.maximum(cc, 1e-300)
    return np.where(ok, num * num / np.where(ok, den, 1.0), 0.0)


def _joint_ssr(model: _Integral, q0: np.ndarray, y0: np.ndarray, L: float, t_step: float, w: int) -> float:
    """Residual sum of squares with the forced response at ``L`` and one more step at ``t_step`` (window ``w``),
    the other columns projected out by ``q0``."""
    x = np.column_stack([model.forced(L), model.step_column(t_step, w)])
    x = x - q0 @ (q0.T @ x)
    g = x.T @ x
    b = x.T @ y0
    try:
        coef = np.linalg.solve(g + 1e-14 * np.trace(g) * np.eye(2), b)
    except np.linalg.LinAlgError:
        return float(y0 @ y0)
    return float(y0 @ y0 - b @ coef)


def _max_steps(win: _Windows, disturbances) -> int:
    if disturbances in (None, "auto"):
        duration = sum(t1 - t0 for t0, t1 in win.spans)
        return int(min(8, max(2, round(duration / 8.0))))
    try:
        n = int(disturbances)
    except (TypeError, ValueError):
        raise IdentificationError(f"disturbances must be 'auto' or a count >= 0, got {disturbances!r}") from None
    if n < 0 or n != disturbances:
        raise IdentificationError(f"disturbances must be 'auto' or a count >= 0, got {disturbances!r}")
    return n


@dataclass
class _Fit:
    L: float
    steps: list
    ssr: float
    path: list  # (n_steps, ssr) of the forward selection
    criteria: list = field(default_factory=list)
    capped: bool = False


def _criterion(model: _Integral, ssr: float, steps: Sequence[tuple[float, int]], n_eff: float) -> float:
    """BIC of a fit with the unrecorded ``steps``: each costs ``_STEP_PENALTY log(n_eff)``, more in a response zone."""
    pen = sum(_step_weight(model, ts) for ts, _ in steps)
    return n_eff * math.log(max(ssr / model.y.size, 1e-300)) + _STEP_PENALTY * pen * math.log(max(n_eff, 2.0))


def _step_weight(model: _Integral, ts: float) -> float:
    """1, or ``1 + _ZONE_WEIGHT`` for a step in the response zone of a recorded input change (``model.zones``), or
    infinite in the zone's first fifth (the rise, ``L + T_sum``: there a step is the structure's misfit)."""
    for a, b in model.zones + [z for z in model.step_zones if z[0] < ts]:
        if a <= ts <= b:
            return math.inf if ts <= a + 0.2 * (b - a) else 1.0 + _ZONE_WEIGHT
    return 1.0


def _recorded_changes(data: StepData, u_in: np.ndarray) -> list[float]:
    """Times (s) of the recorded input changes: where the plant input or the set-point jumps by a quarter of its
    range or more in one sample and then holds its new level (:func:`_held_jumps`): an open-loop step, a set-point
    step. None from a signal whose jumps come more than once per 5 s.

    A signal that moves on after its jump is not a step test's input: a proportional kick (the set-point's step is
    there too), a derivative spike, and in a rate loop both the effort and the reference (the attitude controller's
    output, which jumps at an attitude step and decays with the error; PX4's rate set-point would open a zone every
    few seconds and the load steps of its torque disturbances were judged as misfit).
    """
    dur = float(np.ptp(data.t))
    times: list[float] = []
    for x in (u_in, data.r):
        if x is None:
            continue
        idx = _held_jumps(data.t, np.asarray(x, dtype=float))
        if idx.size <= dur / 5.0:
            times += [float(data.t[j]) for j in idx]
    return sorted(set(times))


def _held_jumps(t: np.ndarray, x: np.ndarray, hold: float = 0.5) -> np.ndarray:
    """Indices ``j`` where ``x`` jumps by a quarter of its range or more from ``x[j-1]`` and stays within
    ``_QUIET_TOL`` of its range of ``x[j]`` for ``hold`` s and at least ``_QUIET_LEAD`` samples."""
    span = float(np.ptp(x)) if x.size else 0.0
    if not span > 0.0:
        return np.array([], dtype=int)
    dt = float(np.median(np.diff(t)))
    n = max(_QUIET_LEAD, int(math.ceil(hold / dt)) if dt > 0 else _QUIET_LEAD)
    jumps = np.flatnonzero(np.abs(np.diff(x)) >= 0.25 * span) + 1
    held = [j for j in jumps if j + n <= x.size and float(np.max(np.abs(x[j : j + n] - x[j]))) <= _QUIET_TOL * span]
    return np.asarray(held, dtype=int)


def _settle_sum(model: _Integral, coef: np.ndarray) -> float:
    """``T_sum`` (s) of the fit ``coef = [b0, a...]``: ``a1/a0`` or ``1/a0``, the sum of its time constants; 0 if it
    does not settle (an integrator, ``a0 <= 0``)."""
    a = coef[1 : 1 + model.n_a]  # a_{k-1} first
    if not model.n_a or not a[-1] > 0.0:
        return 0.0
    return max(float(a[-2] / a[-1]) if model.n_a == 2 else float(1.0 / a[-1]), 0.0)


def _response_zones(model: _Integral, changes: Sequence[float], L0: float, coef: np.ndarray) -> list[tuple[float, float]]:
    """Where structural misfit is expected: from each recorded input change (:func:`_recorded_changes`) for
    ``5 (L + T_sum)``, the time the fit without steps (``coef`` at ``L0``: the fit in pieces, which a load does not
    spoil) takes to settle (``T_sum = a1/a0`` or ``1/a0``, the sum of its time constants; 0 if it does not settle).

    A process of higher order than the structure leaves its misfit there, and a step of the input fits that well
    (on ``1/(s+1)^3`` a first-order fit placed three 0.5-1.7 s after the real one; on ``1/(s+1)^4``, eight, with
    the delay at 8.9 s for 1.8); a load step there must explain ``1 + _ZONE_WEIGHT`` times the evidence.
    """
    if not changes:
        return []
    length = 5.0 * (L0 + _settle_sum(model, coef))
    duration = sum(t1 - t0 for t0, t1 in model.win.spans)
    length = min(length, 0.5 * duration)
    # from a little before the change: a step fitted to the misfit of the change's first moments (an inverse
    # response) lands up to a few tenths of a second before it
    return [(tc - 0.05 * length, tc + length) for tc in changes] if length > 0 else []


def _best_step(model: _Integral, L: float, steps: list, dt: float) -> tuple[float, int, float] | None:
    """The one more step that reduces the residual most, anywhere in the data: ``(time, window, SSR reduction)``.

    The forced response at ``L`` and the ``steps`` given are in the model; the matched filter scores every
    sample time (more than ``_STEP_EDGE`` from a window's ends, two samples from a step already placed), then a
    scalar search places the best one between samples.
    """
    q = _orth(model.design(L, steps))
    r = model.y - q @ (q.T @ model.y)
    best = None
    for w, rows in enumerate(model.rows):
        t = model.t[rows]
        taus = t[(t > t[0] + _STEP_EDGE) & (t < t[-1] - _STEP_EDGE)]
        for ts, ww in steps:
            if ww == w:
                taus = taus[np.abs(taus - ts) > 2.0 * dt]
        if taus.size == 0:
            continue
        scores = _step_scores(model, q, r, w, taus)
        # ranked by the evidence a step needs where it is (a response zone asks more): a load elsewhere is not
        # hidden behind a larger misfit the criterion refuses
        weight = np.ones(taus.size)
        for a, b in model.zones:
            weight[(taus >= a) & (taus <= b)] = 1.0 + _ZONE_WEIGHT
            weight[(taus >= a) & (taus <= a + 0.2 * (b - a))] = np.inf
        i = int(np.argmax(scores / weight))
        if best is None or scores[i] / weight[i] > best[5]:
            best = (float(taus[i]), w, float(scores[i]), float(taus[max(i - 1, 0)]), float(taus[min(i + 1, taus.size - 1)]),
                    float(scores[i] / weight[i]))
    if best is None or not best[2] > 0.0:
        return None
    tau, w, score, a, b, _ = best
    q0 = _orth(model.fixed(steps))
    y0 = model.y - q0 @ (q0.T @ model.y)
    ssr_here = float(r @ r)
    res = optimize.minimize_scalar(lambda x: _joint_ssr(model, q0, y0, L, float(x), w), bounds=(a, b), method="bounded",
                                   options={"xatol": 1e-4})
    if ssr_here - float(res.fun) > score:
        return float(res.x), w, ssr_here - float(res.fun)
    return tau, w, score


def _refine_jointly(model: _Integral, L: float, steps: list, bounds, reach: float = 1.0) -> tuple[float, list, float]:
    """Delay and step times together by Gauss-Newton on the residual with the linear parameters projected
    out (variable projection, ``scipy.optimize.least_squares`` with Kaufman's Jacobian): a later step and a
    longer delay trade off along a valley that coordinate searches cross only slowly. Each step time stays
    within ``reach`` s of its start, inside its window. Returns ``(L, steps, ssr)``."""
    windows = [w for _, w in steps]
    spans = model.win.spans
    lo = [bounds[0]] + [max(ts - reach, spans[w][0] + _STEP_EDGE) for ts, w in steps]
    hi = [max(bounds[1], bounds[0] + 1e-9)] + [max(min(ts + reach, spans[w][1] - _STEP_EDGE), lo[1 + j] + 1e-9)
                                               for j, (ts, w) in enumerate(steps)]
    q0 = _orth(np.column_stack([model.yregs, model.nuisance]))
    y0 = model.y - q0 @ (q0.T @ model.y)
    k = model.k
    cache: dict = {}

    def evaluate(theta: np.ndarray):
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            L_, times = float(theta[0]), theta[1:]
            x = np.column_stack([model.forced(L_)] + [model.step_column(float(ts), w) for ts, w in zip(times, windows)])
            x = x - q0 @ (q0.T @ x)
            scale = np.maximum(np.linalg.norm(x, axis=0), 1e-300)
            qx, rx = np.linalg.qr(x / scale)
            try:
                coef = np.linalg.solve(rx, qx.T @ y0) / scale
            except np.linalg.LinAlgError:
                coef = np.linalg.lstsq(x, y0, rcond=None)[0]
            resid = y0 - x @ coef
            # d(column)/d(theta): each nonlinear parameter moves one column (Kaufman: the projection's own
            # derivative is left out)
            s = model.t - L_
            cols = [-model.held.integral(s, k - 1) * coef[0]]
            for j, (ts, w) in enumerate(zip(times, windows)):
                col = np.zeros(model.t.size)
                rr = model.rows[w]
                col[rr] = -np.maximum(model.t[rr] - ts, 0.0) ** (k - 1) / math.factorial(k - 1) * (model.t[rr] > ts)
                cols.append(col * coef[1 + j])
            d = np.column_stack(cols)
            d = d - q0 @ (q0.T @ d)
            d = d - qx @ (qx.T @ d)
            cache[key] = (resid, -d)
        return cache[key]

    x0 = np.clip(np.array([L] + [ts for ts, _ in steps]), lo, hi)
    r0 = evaluate(x0)[0]
    ssr0 = float(r0 @ r0)
    try:
        res = optimize.least_squares(lambda th: evaluate(th)[0], x0, jac=lambda th: evaluate(th)[1], bounds=(lo, hi),
                                     x_scale=[0.01] + [0.05] * len(steps), max_nfev=30)
    except (ValueError, np.linalg.LinAlgError):
        return L, steps, ssr0
    if not 2.0 * res.cost < ssr0:
        return L, steps, ssr0
    return float(res.x[0]), [(float(ts), w) for ts, w in zip(res.x[1:], windows)], 2.0 * float(res.cost)


def _ssr(model: _Integral, L: float, steps) -> tuple[float, np.ndarray]:
    """Residual sum of squares and residual of the linear fit at ``L`` with ``steps``."""
    perp = model.projector(steps)
    y, x = perp(model.y), perp(model.forced(L))
    xx = float(x @ x)
    resid = y - x * (float(x @ y) / xx) if xx > 1e-300 else y
    return float(resid @ resid), resid


def _shared_coef(model: _Integral, L: float) -> np.ndarray:
    """``[b0, a...]`` of the linear fit at ``L`` without steps (Frisch-Waugh: the windows' polynomials projected out)."""
    blocks = model.projector([])._blocks
    x = blocks(np.column_stack([model.forced(L), model.yregs]))
    return _linear_solve(x, blocks(model.y))


def _scan_steps(model: _Integral, L: float, coef: np.ndarray, dt: float, max_steps: int, half: float = 0.75) -> list:
    """Candidate step times from a local change-point scan: ``[(time, window), ...]``, strongest first.

    With the shared model (``coef = [b0, a...]`` at ``L``) taken out of the output, what is left of each window is
    its initial-condition polynomial plus ``sum_j s_j (t - t_j)_+^k / k!`` plus noise. Around every sample a
    ``2 half`` s neighbourhood is fitted with its own polynomial and one step there: its residual reduction is one
    correlation with the step column made orthogonal to the polynomial (a matched filter of fixed shape, so a
    step elsewhere does not pull it, unlike a fit over the whole window). Matching pursuit: the strongest peak
    is taken and its step (local size) subtracted, while the peak is over 20 times the typical (median) score,
    the noise's; then each step is taken out and placed again with the others subtracted (two sweeps; a step
    next to a stronger one was first placed with that one still in), and dropped if it is no longer a peak.
    Steps closer than 0.3 s are one.
    """
    rest = model.y - np.column_stack([model.forced(L), model.yregs]) @ coef
    k = model.k
    fact = math.factorial(k)
    h = max(8, int(round(half / dt)))
    scans = []
    for w, rows in enumerate(model.rows):
        t = model.t[rows]
        hw = min(h, (t.size - 1) // 2)
        if hw < 8:
            continue
        s = dt * np.arange(-hw, hw + 1)
        qp, _ = np.linalg.qr(np.column_stack([s**m for m in range(k + 1)]))
        step = np.maximum(s, 0.0) ** k / fact
        kern = step - qp @ (qp.T @ step)
        kern /= np.sqrt(float(kern @ kern))
        centres = np.arange(hw, t.size - hw)
        inside = (t[centres] > t[0] + _STEP_EDGE) & (t[centres] < t[-1] - _STEP_EDGE)
        scans.append(dict(w=w, t=t, e=rest[rows].copy(), kern=kern, gain=float(kern @ step), centres=centres, inside=inside))
    if not scans:
        return []

    def peak(sc: dict, near: float | None = None, taken=()) -> tuple[float, float, float]:
        """(score, time, size) of the best step in ``sc``'s window (within 0.3 s of ``near`` if given) that stands
        out of the noise (score 0 if none); ``taken``: ``(time, score)`` of the steps placed there."""
        corr = np.correlate(sc["e"], sc["kern"], mode="valid")
        tc = sc["t"][sc["centres"]]
        ok = sc["inside"] & (np.abs(tc - near) < 0.3 if near is not None else True)
        # a step placed a little off leaves a misfit in proportion to it: near one, stand out of that too
        threshold = np.full(tc.size, 20.0 * typical)
        for ts, score in taken:
            ok &= np.abs(tc - ts) > 0.3
            threshold += np.where(np.abs(tc - ts) < 2.0 * half, 0.005 * score, 0.0)
        raw = corr * corr
        ok &= raw > threshold
        # only a local maximum: next to a step placed (a little off), the misfit's own peak is excluded, its
        # shoulder would be taken
        ok[1:-1] &= (raw[1:-1] >= raw[:-2]) & (raw[1:-1] >= raw[2:])
        scores = np.where(ok, raw, 0.0)
        i = int(np.argmax(scores))
        ts = float(tc[i])
        if 0 < i < scores.size - 1:  # between samples: the vertex of the parabola
            a, b, c = raw[i - 1], raw[i], raw[i + 1]
            if a - 2.0 * b + c < 0.0:
                ts += float(np.clip(0.5 * (a - c) / (a - 2.0 * b + c), -0.5, 0.5)) * dt
        return float(scores[i]), ts, float(corr[i]) / sc["gain"]

    def move(sc: dict, ts: float, size: float) -> None:
        sc["e"] -= size * np.maximum(sc["t"] - ts, 0.0) ** k / fact

    typical = float(np.median(np.concatenate([np.correlate(sc["e"], sc["kern"], mode="valid")[sc["inside"]] ** 2
                                              for sc in scans]))) / 0.455  # chi^2(1) median: the noise's scale
    picks: list = []  # [score, time, size, scan]
    for _ in range(max_steps):
        found = [(peak(sc, taken=[(p[1], p[0]) for p in picks if p[3] is sc]), sc) for sc in scans]
        (score, ts, size), sc = max(found, key=lambda f: f[0][0])
        if not score > 0.0:
            break
        move(sc, ts, size)
        picks.append([score, ts, size, sc])
    for _ in range(2):
        for p in picks:
            if p[3] is None:
                continue
            move(p[3], p[1], -p[2])  # back in
            score, ts, size = peak(p[3], near=p[1], taken=[(o[1], o[0]) for o in picks if o is not p and o[3] is p[3]])
            if not score > 0.0:
                p[3] = None
                continue
            move(p[3], ts, size)
            p[:3] = [score, ts, size]
    out: list = []
    for p in sorted((p for p in picks if p[3] is not None), key=lambda p: -p[0]):
        if not any(o[3] is p[3] and abs(o[1] - p[1]) < 0.3 for o in out):  # a pair that met: one step
            out.append(p)
    return [(p[1], p[3]["w"]) for p in out]


def _in_pieces(model: _Integral, count) -> "_Integral | None":
    """The model on its windows cut into ``count(t0, t1)`` pieces each, with their own initial conditions and bias
    (the forced columns shared with ``model``); ``None`` if fewer than 3 pieces of 8 samples or more."""
    win = model.win
    cut = _Windows([], [], [], [])
    index = []  # the model's row of every kept sample of each piece
    for w, (t, y, keep, (t0, t1)) in enumerate(zip(win.t, win.y, win.keep, win.spans)):
        edges = np.linspace(t0, t1, count(t0, t1) + 1)
        pos = np.cumsum(keep) - 1
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (t >= a) & (t <= b)
            if sel.sum() >= 8 and keep[sel].sum() >= 8:
                cut.t.append(t[sel])
                cut.y.append(y[sel])
                cut.keep.append(keep[sel])
                cut.spans.append((float(t[sel][0]), float(t[sel][-1])))
                index.append(model.rows[w][pos[sel & keep]])
    if len(cut.t) < 3:
        return None
    return _Integral(model.held, cut, model.kind, parent=(model, np.concatenate(index)))


def _trimmed_delay(model: _Integral, bounds, dt: float, ssr_whole: float, L_whole: float, length: float = 4.0) -> tuple[float, np.ndarray]:
    """A delay that unrecorded steps do not spoil: a fit in pieces of about ``length`` s, each with its own
    initial conditions and bias, leaving out the pieces misfitted beyond the others (trimmed least squares).

    A step spoils only the piece it falls in, and the shared ``b0`` and ``L`` of the rest. If the pieces' free
    biases do not explain the data at least twice as well as one bias per window there is nothing to trim and
    ``L_whole`` is returned (about 5 ms for 60 s of 100 Hz). Returns ``(L, [b0, a...])``.
    """
    def whole() -> tuple[float, np.ndarray]:
        return L_whole, _shared_coef(model, L_whole)

    cut = _in_pieces(model, lambda t0, t1: max(1, int((t1 - t0) // length)))
    if cut is None:
        return whole()
    pieces = cut
    if _ssr(pieces, L_whole, [])[0] * 2.0 >= ssr_whole:
        return whole()
    good = np.ones(len(pieces.win.t), dtype=bool)
    L = L_whole
    for _ in range(5):  # a piece that holds a step is misfitted whatever the delay: leave the worst pieces out
        cw = pieces.win
        sub = _Windows([x for x, g in zip(cw.t, good) if g], [x for x, g in zip(cw.y, good) if g],
                       [x for x, g in zip(cw.keep, good) if g], [x for x, g in zip(cw.spans, good) if g])
        rows = np.concatenate([r for r, g in zip(pieces.rows, good) if g])
        kept = _Integral(model.held, sub, model.kind, parent=(pieces, rows), same_windows=True)
        L = _solve_delay(kept, [], bounds, dt)[0]
        coef = _shared_coef(kept, L)
        resid = _ssr(pieces, L, [])[1]
        ms = np.array([float(np.mean(resid[r] ** 2)) for r in pieces.rows])
        # first the better half (a step spoils the shared b0, so every piece misfits), then all that fit as well
        new_good = ms <= (np.median(ms) if good.all() else 4.0 * float(np.median(ms[good])))
        if new_good.sum() < 2 or (new_good == good).all():
            break
        good = new_good
    return L, coef


def _arbitrate_delay(model: _Integral, bounds, dt: float, L_best: float, count: int = 4):
    """The delay among the integral form's best local minima whose model simulates the data best (output error), and
    the delay range of the rest of the fit around it. Returns ``(L, ssr, bounds)``.

    The integral form's sum of squares is an equation error: over a wide delay range (``--delay-max 10`` on a
    closed-loop step test of ``1/(s+1)^4``) it can be lowest at a delay where the model's own integrals of the
    measured output do the fitting (an SOPTD with ``a1 < 0`` at L = 8.4 s, R^2 0.95 simulated, for 0.9995 at
    L = 0.75 s). Simulating each candidate from the input tells them apart.
    """
    lo, hi = bounds
    if not hi > lo:
        return L_best, _solve_delay(model, [], bounds, dt)[1], bounds
    # in pieces, each with its own initial conditions and input bias: an unrecorded load then spoils only the piece
    # it starts in (about equally for every candidate), where the whole windows' fit is wrong at every delay. A piece
    # spans twice the longest delay tried at least: its own initial conditions take up what came before it, so the
    # delay shows only in the response to its own input (PX4's 2 s attitude-step windows, delays up to 0.5 s, cut
    # in 8, chose L = 0.15 s for 0.034 s and a negative gain)
    pm = _in_pieces(model, lambda t0, t1: int(np.clip((t1 - t0) // (2.0 * hi), 1, 8))) or model
    grid = pm.delay_grid(bounds, dt)[0]
    cands = [L_best]
    whole_costs = None
    for m in (model, pm):
        perp = m.projector([])
        costs = _ssr_of_delays(m, perp, perp(m.y), grid, m.blocked_grid(bounds, dt))
        if m is model:
            whole_costs = costs
        inner = np.flatnonzero((costs[1:-1] <= costs[:-2]) & (costs[1:-1] <= costs[2:])) + 1
        ends = [i for i in (0, grid.size - 1) if grid.size > 1 and costs[i] <= costs[1 if i == 0 else i - 1]]
        minima = sorted(list(inner) + ends, key=lambda i: costs[i])[:count]
        cands += [_solve_delay(m, [], bounds, dt, near=float(grid[i]))[0] for i in minima]
    t_all, y_all = np.concatenate(model.win.t), np.concatenate(model.win.y)
    oe = _OutputError(model.held, pm.win.spans, t_all, y_all, dt, [])
    tried: list[float] = []
    best = (np.inf, L_best)
    best_key: tuple[bool, float] | None = None
    for L in cands:
        if any(abs(L - c) < dt for c in tried):
            continue
        tried.append(L)
        den = np.concatenate([[1.0], _shared_coef(pm, L)[1 : 1 + model.n_a], np.zeros(model.k - model.n_a)])
        with np.errstate(all="ignore"):
            ssr_oe = oe.residual(oe.prepare(den), L)[0]
        # an unstable candidate's free responses fit any piece: a stable one first (an unstable plant is still
        # chosen where no candidate is stable)
        key = (bool(np.any(np.roots(den).real > 0.0)), ssr_oe)
        if np.isfinite(ssr_oe) and (best_key is None or key < best_key):
            best, best_key = (ssr_oe, L), key
    L = best[1]
    if abs(L - L_best) < dt:  # the equation error's own minimum: its search range as it was
        return L_best, _ssr(model, L_best, [])[0], bounds
    width = max(0.1 * (hi - lo), 10.0 * dt)
    # and no further than the chosen delay's basin of the equation error the rest of the fit minimises: up to its
    # local maxima on either side. Beyond one, the search slides back into a minimum the simulation rejected (the
    # step test of 1/((s+1)(0.2s+1)(0.04s+1)(0.008s+1)): the simulation chose L = 0, the equation error rises to
    # L = 0.22 s and falls to its own minimum at 0.69 s, a1 < 0; searched over L +- 0.62 s it came back to 0.62 s
    # and a negative gain)
    a, b = max(lo, L - width), min(hi, L + width)
    if whole_costs is not None and grid.size > 2:
        c = whole_costs
        peak = np.flatnonzero((c[1:-1] >= c[:-2]) & (c[1:-1] >= c[2:])) + 1
        left, right = grid[peak][grid[peak] < L - dt / 2.0], grid[peak][grid[peak] > L + dt / 2.0]
        a = max(a, float(left.max())) if left.size else a
        b = min(b, float(right.min())) if right.size else b
    return L, _ssr(model, L, [])[0], (a, b)


def _zone_check(model: _Integral, L: float, steps: list, ssr: float, bounds, dt: float, L0: float, ssr0: float):
    """The steps in response zones against the fit without them, judged with the effective sample size of the fit
    without them (with the steps elsewhere): a structural misfit correlates that residual over the response, so the evidence it gives a
    step counts for few samples, while a load explains most of it (the criterion with all samples, or with a
    many-step fit's whiter residual, took the misfit for eight loads and a delay of 8.9 s for 1.8). The delay is
    searched over its whole range at each trial (the zone steps had pulled it). Returns ``(L, steps, ssr)``."""
    # a load's response misfits as a recorded step's does: the steps found open zones too (two steps 1.1 s apart
    # stood for one load of 1/(s+1)^3 in an FOPTD)
    length = model.zones[0][1] - model.zones[0][0] if model.zones else 0.0
    model.step_zones = [(ts, ts + length) for ts, _ in steps]
    outside = [st for st in steps if _step_weight(model, st[0]) == 1.0]
    L_out = _solve_delay(model, outside, bounds, dt)[0] if outside else L0
    n_eff0 = effective_samples(_ssr(model, L_out, outside)[1])  # the misfit left with the loads elsewhere modelled
    crit = _criterion(model, ssr, steps, n_eff0)
    while any(_step_weight(model, ts) > 1.0 for ts, _ in steps):
        outside = [st for st in steps if _step_weight(model, st[0]) == 1.0]
        trials = [outside] + [steps[:j] + steps[j + 1 :] for j, st in enumerate(steps) if _step_weight(model, st[0]) > 1.0]
        best = None
        for rest in trials:
            L_r, ssr_r = _solve_delay(model, rest, bounds, dt) if rest else (L0, ssr0)
            c_r = _criterion(model, ssr_r, rest, n_eff0)
            if best is None or c_r < best[0]:
                best = (c_r, L_r, ssr_r, rest)
            if rest is outside and c_r < crit:
                break  # all the zone's steps out at once: the usual case of a structural misfit
        assert best is not None
        if best[0] >= crit:
            break
        crit, L, ssr, steps = best
    return L, steps, ssr


def _solve(model: _Integral, bounds, dt: float, max_steps: int) -> _Fit:
    """Delay and the unrecorded input steps, their count by BIC.

    The local scan (:func:`_scan_steps`, on the output less the model of the trimmed fit in pieces) proposes the
    steps, and the delay and their times are refined together. Then forward selection: the step that reduces
    the residual most anywhere (matched filter over every sample time, with the delay and the steps so far in the
    model) is added while it improves the criterion; every step is placed again with the others in the model (a
    step placed while others were missing may sit where it only made up for them); and the least significant
    steps are removed while the criterion improves (backward elimination, with the richest model's effective
    sample size).
    """
    L0, ssr0 = _solve_delay(model, [], bounds, dt)
    if max_steps <= 0:
        return _Fit(L0, [], ssr0, [(0, ssr0)])
    L, coef = _trimmed_delay(model, bounds, dt, ssr0, L0)
    model.zones = _response_zones(model, model.changes, L, coef)
    # a step in a response zone is judged with the effective sample size of the fit without steps (_zone_check):
    # screened so before the joint refinements, the costly part (seconds on a misfit of 8000 samples)
    n_eff0 = effective_samples(_ssr(model, L0, [])[1]) if model.zones else float(model.y.size)
    path = [(0, ssr0)]
    capped = False
    steps = [st for st in _scan_steps(model, L, coef, dt, max_steps) if _step_weight(model, st[0]) == 1.0]
    if steps:  # (the delay is refined with the times; the search over the whole grid comes at the end)
        L, steps, ssr = _refine_jointly(model, L, steps, bounds)
        path.append((len(steps), ssr))
    else:
        L, ssr = L0, ssr0
    # Forward, the criterion with all n samples: a misfit (a step still missing) correlates the residual, and its
    # effective sample size would stall the search; the count is chosen afterwards with the richest model's.
    n = model.y.size
    while True:
        cand = _best_step(model, L, steps, dt)
        # refining moves a real step's reduction a little, never from noise level to significance: skip the work
        if cand is None or _criterion(model, ssr - cand[2], steps + [(cand[0], cand[1])], n) >= _criterion(model, ssr, steps, n):
            break
        if len(steps) >= max_steps:
            capped = True
            break
        trial = steps + [(cand[0], cand[1])]
        if _step_weight(model, cand[0]) > 1.0 and (_criterion(model, ssr - cand[2], trial, n_eff0)
                                                    >= _criterion(model, ssr, steps, n_eff0)):
            break
        L_t, trial, _ = _refine_jointly(model, L, trial, bounds)
        L_t, ssr_t = _solve_delay(model, trial, bounds, dt)
        if _criterion(model, ssr_t, trial, n) >= _criterion(model, ssr, steps, n):
            break
        L, steps, ssr = L_t, trial, ssr_t
        path.append((len(steps), ssr))
    if not steps:
        return _Fit(L0, [], ssr0, path)
    for j in range(len(steps)):  # coordinate descent: each step placed again with all the others in the model
        others = steps[:j] + steps[j + 1 :]
        cand = _best_step(model, L, others, dt)
        if cand is not None and abs(cand[0] - steps[j][0]) > 2.0 * dt:
            trial = others[:j] + [(cand[0], cand[1])] + others[j:]
            L_t, trial, _ = _refine_jointly(model, L, trial, bounds)
            ssr_t = _ssr(model, L_t, trial)[0]
            if ssr_t < ssr:
                L, steps, ssr = L_t, trial, ssr_t
    ssr, resid = _ssr(model, L, steps)
    n_eff = effective_samples(resid)
    crit = _criterion(model, ssr, steps, n_eff)
    while steps:  # backward elimination
        trials = [(_criterion(model, ssr_j, rest, n_eff), ssr_j, j) for j in range(len(steps))
                  for rest in [steps[:j] + steps[j + 1 :]] for ssr_j in [_ssr(model, L, rest)[0]]]
        c_rm, ssr_rm, j = min(trials)
        if c_rm >= crit:
            break
        steps = steps[:j] + steps[j + 1 :]
        ssr, crit = ssr_rm, c_rm
        path.append((len(steps), ssr))
    c0 = _criterion(model, ssr0, [], n_eff)
    if not steps or c0 <= crit:
        return _Fit(L0, [], ssr0, path, criteria=[crit, c0])
    if model.zones:
        L, steps, ssr = _zone_check(model, L, steps, ssr, bounds, dt, L0, ssr0)
        if not steps:
            return _Fit(L0, [], ssr0, path + [(0, ssr0)], criteria=[crit, c0])
    L, steps, _ = _refine_jointly(model, L, sorted(steps), bounds)
    L, ssr = _solve_delay(model, steps, bounds, dt)
    if capped and len(steps) == max_steps:  # at the cap: would one more step pass the criterion the count is chosen by?
        cand = _best_step(model, L, steps, dt)
        capped = cand is not None and _criterion(model, ssr - cand[2], steps + [(cand[0], cand[1])], n_eff) < _criterion(model, ssr, steps, n_eff)
    return _Fit(L, steps, ssr, path, criteria=[crit, c0], capped=capped and len(steps) == max_steps)


def _history(data: StepData, u_in: np.ndarray, delay_max: float) -> float:
    """Seconds at the log's start left out of the cost because the input before the log is unknown.

    An effort that moves from the first sample: the first ``delay_max`` s are left out (the delay could reach back
    before the log). An input that stays within ``_QUIET_TOL`` of its range of its first value for ``_QUIET_LEAD``
    samples or more is a test started from rest (open loop, or a loop at rest feeding back its noise): it is taken
    to have held that value before the log too (``HeldInput``), and nothing is left out.
    Leaving out ``delay_max`` there would drop the rest before the step, the samples that tell the input bias from
    the response (with ``--delay-max 10`` on a step at 8 s the fit saw a ramp and returned a negative gain).
    """
    span = float(np.ptp(u_in)) if u_in.size else 0.0
    # still: within a few % of the input's range (a closed loop at rest feeds back only its noise)
    moved = np.flatnonzero(np.abs(u_in - u_in[0]) > _QUIET_TOL * span)
    lead = int(moved[0]) if moved.size else u_in.size
    return 0.0 if lead >= _QUIET_LEAD else delay_max


def _fit_structure(data: StepData, structure: str, spans, *, delay_bounds, u_limit, confidence, disturbances="auto",
                   a0_at_bound: bool = False):
    """``a0_at_bound``: the rate loop's FOPTD with ``a0`` held at 0 (``b0/s e^{-Ls}``), see the end."""
    u_in, saturated = _input(data, u_limit)
    dt = data.dt  # a median over the log: computed once
    held = HeldInput.bridging_gaps(data.t, u_in, dt)
    win = _select(data, spans, saturated, history=_history(data, u_in, delay_bounds[1]))
    model = _Integral(held, win, _A0_AT_BOUND if a0_at_bound else structure)
    model.changes = _recorded_changes(data, u_in)
    n_kept = model.y.size
    n_params = model.n_lin_fixed + 1
    if n_kept < max(_MIN_SAMPLES, n_params + 5):
        raise NotIdentifiableError(f"too short: {n_kept} usable samples for {n_params} parameters")
    u_fit = np.concatenate([np.interp(t, data.t, u_in) for t in win.t])
    if np.ptp(u_fit) <= 1e-12 * max(1.0, np.abs(u_fit).max()):
        raise NotIdentifiableError("no excitation: the plant input is constant in the fitted window(s)")
    search = delay_bounds
    if structure != "di":  # the rational structures' equation error can be lowest at a wrong delay: simulate to choose
        search = _arbitrate_delay(model, delay_bounds, dt, _solve_delay(model, [], delay_bounds, dt)[0])[2]
    sol = _solve(model, search, dt, _max_steps(win, disturbances))
    u_scale = float(np.percentile(np.abs(u_fit - np.median(u_fit)), 95))
    # an input held between a few changes (a step test: 95 % of it can sit at one level, the percentile 0): its
    # range. Not an effort that moves every sample with rare large peaks (ArduCopter's rate loop: its range would
    # drop its real load steps as small)
    if np.mean(np.abs(np.diff(u_fit)) <= 1e-9 * float(np.ptp(u_fit))) >= 0.9:
        u_scale = max(u_scale, float(np.ptp(u_fit)))
    # Steps that are not significant, or a pair that cancels, are dropped and the rest refitted: one weak step a
    # round (two close steps can each be insignificant and together not); every round drops one, so it ends by
    # the break with the estimates of the steps kept.
    for _ in range(len(sol.steps) + 1):
        beta, resid, se, bandwidth, gain_se = _estimate(model, sol)
        s0 = model.n_lin_fixed
        n_a = model.n_a
        sizes = beta[s0:] / beta[0] if beta[0] != 0 else np.zeros(len(sol.steps))
        size_se = se[2 + n_a : 2 + n_a + len(sol.steps)] / max(abs(beta[0]), 1e-300)
        times = np.array([ts for ts, _ in sol.steps])
        # two steps within 0.3 s that largely cancel are one step (or none) fitted as a collinear pair
        pair = np.zeros(times.size, dtype=bool)
        for i in range(times.size):
            for j in range(i + 1, times.size):
                if abs(times[i] - times[j]) < 0.3 and abs(sizes[i] + sizes[j]) < 0.5 * max(abs(sizes[i]), abs(sizes[j])):
                    pair[[i, j]] = True
        weak = ((np.abs(sizes) < 3.0 * size_se) | (np.abs(sizes) < 0.01 * u_scale)) & ~pair
        if not (weak.any() or pair.any()):
            break
        if pair.any():
            keep = [st for st, p in zip(sol.steps, pair) if not p]
            group = [st for st, p in zip(sol.steps, pair) if p]
            keep.append((float(np.mean([ts for ts, _ in group])), group[0][1]))
        else:
            z = np.where(weak, np.abs(sizes) / np.maximum(size_se, 1e-300), np.inf)
            keep = [st for j, st in enumerate(sol.steps) if j != int(np.argmin(z))]
        if keep:  # the steps left had traded off against the dropped ones: delay and times again, together
            L, keep, _ = _refine_jointly(model, sol.L, sorted(keep), search)
        L, ssr = _solve_delay(model, keep, search, dt)
        sol = _Fit(L, keep, ssr, sol.path, sol.criteria, sol.capped and len(keep) == len(sol.steps))
    # steps in a recorded change's response zone (not a found step's: those moved with the refinements)
    zoned = [st for st in sol.steps if any(a <= st[0] <= b for a, b in model.zones)]
    if structure != "di" and zoned:
        rest = [st for st in sol.steps if st not in zoned]
        L_r, ssr_r = _solve_delay(model, rest, search, dt)
        alt = _Fit(L_r, rest, ssr_r, sol.path, sol.criteria)
        if _richer_explains(data, model, win, dt, delay_bounds, sol, beta, alt, _estimate(model, alt)[0]):
            sol = alt
            beta, resid, se, bandwidth, gain_se = _estimate(model, sol)
    z_ci = float(stats.norm.ppf(0.5 + confidence / 2.0))
    if data.loop == "rate" and structure == "foptd" and model.n_a == 1 and beta[1] < 0.0 <= beta[1] + z_ci * se[1]:
        # A body rate's a0 is its aerodynamic damping over the inertia, >= 0 (_report refuses an a0 < 0 beyond its
        # interval). The least-squares fit under that one bound, where the fit without it is past it, lies on it:
        # refitted with a0 = 0 (delay and unrecorded steps again: a0 traded off against L; a PX4 SIH flight's
        # a0 = -0.20 /s, 95 % up to 0.11, came with L = 0.014 s for the 0.046 s of its other flights)
        bound = _fit_structure(data, structure, spans, delay_bounds=delay_bounds, u_limit=u_limit,
                               confidence=confidence, disturbances=disturbances, a0_at_bound=True)
        a0, hi = float(beta[1]), float(beta[1] + z_ci * se[1])
        bound.extra["a0_ci"] = [0.0, hi]  # the unconstrained interval within the bound
        bound.extra["a0_at_bound"] = {"a0": a0, "a0_ci": [float(beta[1] - z_ci * se[1]), hi], "b0": float(beta[0]),
                                      "L": float(sol.L)}
        bound.warnings.append(
            f"a0 held at its physical bound 0: the fit without the bound gave a0 = {a0:.3g} /s (95 % up to {hi:.3g}) "
            f"with L = {sol.L:.4g} s, b0 = {beta[0]:.4g}; a body rate's a0 (damping over inertia) is not negative, and "
            f"the least-squares fit within a0 >= 0 is the integrator b0/s e^{{-Ls}}: b0 = {bound.model.b0:.4g}, "
            f"L = {bound.model.L:.4g} s (their intervals with a0 = 0 given)")
        return bound
    return _report(data, structure, win, model, sol, beta, resid, se, bandwidth, delay_bounds, dt, confidence, u_limit,
                   search, gain_se)


def _open_loop(data: StepData) -> bool:
    """No set-point logged: an open-loop step test, where an inverse response shows as the output's undershoot (the
    unmodelled bound's richer fit then tries a zero, identification.lagbound); a closed loop's controller hides it,
    and a vehicle's rate and angle loops have none to find (the zero's fit would cost 0.1 s of a PX4 tune's Hold)."""
    return data.r is None or not np.any(np.isfinite(np.asarray(data.r, dtype=float)))


def _plant(model: _Integral, beta: np.ndarray, L: float) -> PlantModel:
    a = beta[1 : 1 + model.n_a]
    if model.n_a == 0:  # (only the rational structures come here: the FOPTD at a0 = 0)
        return PlantModel(b0=float(beta[0]), a0=0.0, L=L)
    if model.n_a == 1:
        return PlantModel(b0=float(beta[0]), a0=float(a[0]), L=L)
    return PlantModel(b0=float(beta[0]), a0=float(a[1]), a1=float(a[0]), b1=0.0, L=L)


def _richer_explains(data, model: _Integral, win, dt: float, delay_bounds, sol: _Fit, beta, alt: _Fit, beta_alt) -> bool:
    """Whether the structure with one or two more lags (:func:`identification.lagbound.unmodelled_lag`'s richer
    fit) and without the steps in response zones (``alt``) simulates the data as well as the fit with them
    (``sol``), by output error: then they are the structure's misfit, not loads (the FOPTD of a step test of
    ``1/(s+1)^8`` took a step of -0.35 thirteen seconds after the real one, its static gain 1.5 for 1)."""
    t_all, y_all = data.t, data.y
    try:
        with np.errstate(all="ignore"):
            m_s, m_a = _plant(model, beta, sol.L), _plant(model, beta_alt, alt.L)
            oe_s = _OutputError(model.held, win.spans, t_all, y_all, dt, [ts for ts, _ in sol.steps])
            ssr_s = oe_s.residual(oe_s.prepare(np.asarray(m_s.den, dtype=float)), sol.L)[0]
            oe_a = _OutputError(model.held, win.spans, t_all, y_all, dt, [ts for ts, _ in alt.steps])
            ssr_a, r_a, _ = oe_a.residual(oe_a.prepare(np.asarray(m_a.den, dtype=float)), alt.L)
            ref = unmodelled_lag(model.held, win.spans, t_all, y_all, dt, m_a, [ts for ts, _ in alt.steps], delay_bounds)
    except (np.linalg.LinAlgError, ValueError):
        return False
    ssr_ref = ref["ssr_ratio"] * ssr_a
    if not (np.isfinite(ssr_ref) and np.isfinite(ssr_s) and ssr_s > 0.0):
        return False
    # BIC with the misfit's effective sample size: the lag costs one parameter, each step what _criterion asks of
    # it there (_STEP_PENALTY times its zone weight)
    n_eff = effective_samples(r_a) if r_a.size > 8 else float(r_a.size)
    k = sum(1.0 + _ZONE_WEIGHT for st in sol.steps if st not in alt.steps)
    lag_cost = math.log(max(n_eff, 2.0)) if ref["reference_lag"] > 0 else 0.0
    return bool(n_eff * math.log(max(ssr_ref, 1e-300) / ssr_s) + lag_cost <= _STEP_PENALTY * k * math.log(max(n_eff, 2.0)))


def _estimate(model: _Integral, sol: _Fit):
    """Linear parameters, residual and Newey-West standard errors of ``[b0, a..., L, step sizes, step times]``, and
    the standard error of the static gain (:func:`_static_gain_se`)."""
    design = model.design(sol.L, sol.steps)
    beta = _linear_solve(design, model.y)
    resid = model.y - design @ beta
    # Jacobian: the linear columns, then d/dL and d/dt_j of the model output.
    h = 1e-5
    d_L = beta[0] * (model.forced(sol.L + h) - model.forced(sol.L - h)) / (2.0 * h)
    n_lin = beta.size
    s0 = model.n_lin_fixed
    d_steps = []
    for j, (ts, w) in enumerate(sol.steps):
        col = np.zeros(model.t.size)
        r = model.rows[w]
        dtj = np.maximum(model.t[r] - ts, 0.0)
        col[r] = -beta[s0 + j] * dtj ** (model.k - 1) / math.factorial(model.k - 1)
        d_steps.append(col)
    jac = np.column_stack([design, d_L] + d_steps)
    rows = [0] + list(range(1, 1 + model.n_a)) + [n_lin] + list(range(s0, n_lin)) + list(range(n_lin + 1, n_lin + 1 + len(sol.steps)))
    cov, bandwidth = hac_covariance(jac, resid, rows=rows)
    return beta, resid, np.sqrt(np.maximum(np.diag(cov), 0.0)), bandwidth, _static_gain_se(beta, cov, model.n_a)


def _static_gain_se(beta: np.ndarray, cov: np.ndarray, n_a: int) -> float:
    """Standard error of the static gain ``b0/a0`` (delta method on the covariance of ``[b0, a_{k-1}, ..., a0]``,
    the first ``1 + n_a`` rows of ``cov``); of ``b0`` for the double integrator (``n_a = 0``); infinite where ``a0``
    is 0 (no finite static gain).

    In an SOPTD ``b0`` is the high-frequency coefficient: a step test of a process with more lags than two, or with
    an inverse response, fixes ``b0/a0`` (the level the output settles at) well and ``b0`` and ``a0`` together (the
    time scale) poorly; their errors are correlated, the gain's is smaller than either.
    """
    if n_a == 0:
        return float(math.sqrt(max(float(cov[0, 0]), 0.0)))
    b0, a0 = float(beta[0]), float(beta[n_a])
    if a0 == 0.0:
        return math.inf
    grad = np.array([1.0 / a0, -b0 / a0**2])
    sub = cov[np.ix_([0, n_a], [0, n_a])]
    return float(math.sqrt(max(float(grad @ sub @ grad), 0.0)))


def _likely_cause(model: _Integral, sol: _Fit, bounds, dt: float) -> str:
    """Where unmodelled input changes would explain the misfit: ``; ... near t = 33.70 s``."""
    if sol.steps:
        return ""
    trial = _solve(model, bounds, dt, 1)  # the strongest one
    if not trial.steps:
        return ""
    where = ", ".join(f"{ts:.2f}" for ts, _ in sorted(trial.steps))
    return f"; the misfit is best explained by an unmodelled input change near t = {where} s"


class _NonPositiveGain(NotIdentifiableError):
    """The refusal of a fit whose gain ``b0`` is not positive (:func:`_check_gain`)."""


def _check_gain(b0: float, se_b0: float, cause, gain: float | None = None, gain_se: float | None = None) -> None:
    """Refuse a model whose gain is not positive or not determined (standard error over 50 %).

    ``gain``, ``gain_se``: the static gain ``b0/a0`` and its standard error, given for the SOPTD, whose ``b0`` is the
    high-frequency coefficient: there a ``b0`` over 50 % uncertain with a settling model (``a0 > 0``) whose static
    gain is determined is not refused (the time scale is what the data leave open; :func:`_report` warns of it and
    its interval stays wide, so a robust design on the ``(b0, L)`` box refuses it if it reaches 0).
    """
    if not b0 > 0.0:
        raise _NonPositiveGain(
            f"implausible model: the fitted gain b0 = {b0:.4g} rad/s^2 per input unit is not positive (the output "
            "moves against the effort): the data hold no response this model explains, or the input and output "
            f"fields do not belong together (sign, axis or units){cause()}"
        )
    if se_b0 > 0.5 * b0:
        if gain is not None and gain_se is not None and gain > 0.0 and gain_se <= 0.5 * gain:
            return
        raise NotIdentifiableError(
            f"not identifiable: b0 = {b0:.4g} with a standard error of {100 * se_b0 / b0:.0f} % (the data do not "
            f"determine the gain: too little excitation of the input for the output's disturbances){cause()}"
        )


def _report(data, structure, win, model, sol, beta, resid, se, bandwidth, delay_bounds, dt, confidence, u_limit, search,
            gain_se: float):
    z = float(stats.norm.ppf(0.5 + confidence / 2.0))
    b0, L = float(beta[0]), float(sol.L)
    n_a = model.n_a
    a0_fit = float(beta[n_a]) if n_a else 0.0
    gain = b0 / a0_fit if structure == "soptd" and a0_fit > 0.0 else None
    se_b0, se_a, se_L = float(se[0]), [float(v) for v in se[1 : 1 + n_a]], float(se[1 + n_a])
    n_bias = model.nuisance.shape[1]
    se_steps = se[2 + n_a : 2 + n_a + len(sol.steps)]
    se_times = se[2 + n_a + len(sol.steps) :]
    _check_gain(b0, se_b0, lambda: _likely_cause(model, sol, search, dt), gain, gain_se if gain is not None else None)
    ssr = float(resid @ resid)
    centred = np.concatenate([model.y[r] - model.y[r].mean() for r in model.rows])
    sst = float(centred @ centred)
    r2 = 1.0 - ssr / sst if sst > 0 else 0.0
    n = model.y.size
    k_params = beta.size + 1 + len(sol.steps)
    n_eff = effective_samples(resid)
    log_like = n_eff * np.log(max(ssr / n, 1e-300))
    u_unit = "V" if u_limit is not None else "input units"
    warnings = list(win.warnings)
    sat_frac = win.n_saturated / max(1, win.n_total)
    if sat_frac > 0.5:
        warnings.append(f"saturated: the input is at its limit in {100 * sat_frac:.0f} % of the fitted samples")
    s0 = model.n_lin_fixed
    steps = [
        DisturbanceStep(t=float(ts), size=float(beta[s0 + j] / b0), size_se=float(se_steps[j] / abs(b0)), t_se=float(se_times[j]))
        for j, (ts, _) in enumerate(sol.steps)
    ]
    if gain is not None and abs(se_b0) > 0.1 * abs(b0) and gain_se < 0.5 * abs(se_b0 / b0) * gain:
        # an SOPTD whose static gain the data fix far better than b0: the time scale (b0 and a0 together) is open
        reach = "; its 95 % interval reaches 0: no robust design on the (b0, L) box" if b0 - z * se_b0 <= 0.0 else ""
        warnings.append(f"poorly determined: b0 (the SOPTD's high-frequency gain) has a standard error of "
                        f"{100 * se_b0 / b0:.0f} % of b0 and a0 of {100 * se_a[1] / max(abs(a0_fit), 1e-300):.0f} %, "
                        f"the static gain b0/a0 = {gain:.4g} one of {100 * gain_se / gain:.2g} %: b0 and a0 trade off, the "
                        f"time scale is what the data leave open (the structure misses part of the response{reach}); "
                        "compare the FOPTD")
    elif abs(se_b0) > 0.1 * abs(b0):
        cause = "; the largest unrecorded input change is " + max(steps, key=lambda s: abs(s.size)).describe(u_unit) if steps else ""
        warnings.append(f"poorly determined: b0 has a standard error of {100 * se_b0 / abs(b0):.0f} % of b0 (little "
                        f"excitation for the disturbances in the data{cause})")
    if sol.capped:
        warnings.append(f"the data call for more unrecorded input changes than the {len(steps)} modelled (at most one "
                        "per 8 s of data, at least 2): the model may absorb disturbances; fit shorter windows")
    lo, hi = delay_bounds
    tol = max(dt / 20.0, 1e-4)
    if hi > lo and L >= hi - tol:
        warnings.append(f"delay at the search bound: L = {L:.4g} s = upper bound; widen delay_bounds")
    if hi > lo and L <= lo + tol:
        if lo == 0:
            warnings.append(f"delay at the search bound: L = {L:.4g} s = 0, the lower bound; a sampled loop has some "
                            "delay, so the structure probably lacks a lag the data show")
        else:
            warnings.append(f"delay at the search bound: L = {L:.4g} s = lower bound; widen delay_bounds")
    structured = n_eff < n / 50.0  # residual correlated over > 50 samples: misfit, not noise
    if structured and r2 < 0.999:
        warnings.append(f"structured residual: the misfit is correlated over about {n / max(n_eff, 1.0):.0f} samples "
                        f"(residual {_fmt_rms(resid, data)}); the structure or the disturbance model misses part of the response")
    duration = sum(t1 - t0 for t0, t1 in win.spans)
    if duration < max(1.0, 20 * dt):
        warnings.append(f"too short: {duration:.3g} s of data")
    if r2 < 0.5:
        warnings.append(f"poor fit: R^2 = {r2:.3f}")
    extra: dict = {
        "structure": structure,
        "b0_se": se_b0,
        "L_se": se_L,
        "confidence": confidence,
        "n_eff": n_eff,
        "hac_bandwidth": bandwidth,
        "ssr": ssr,
        "n_params": k_params,
        "aic": float(log_like + 2 * k_params),
        "bic": float(log_like + k_params * np.log(max(n_eff, 2.0))),
        "saturated_fraction": sat_frac,
        # L is the pure delay with the hold modelled exactly; a continuous-time design of a sampled
        # controller sees about half a sample more (the hold's phase lag).
        "hold_delay": dt / 2.0,
        "windows": [list(s) for s in win.spans],
        "disturbance_choice": {
            "count": len(steps),
            "criterion": "BIC",
            "path": [{"steps": k, "ssr": s} for k, s in sol.path],
            "bic": [float(c) for c in sol.criteria],
        },
    }
    if gain is not None:
        extra["static_gain"], extra["static_gain_se"] = gain, gain_se
    nuis = beta[1 + n_a : 1 + n_a + n_bias].reshape(-1, model.k + 1)
    extra["bias"] = [float(c / b0) for c in nuis[:, -1]]  # input units: c = b0 d0
    a = [float(v) for v in beta[1 : 1 + n_a]]  # a_{k-1} first (the columns are -I^i y)
    if data.loop == "rate" and structure == "foptd" and n_a and a[0] + z * se_a[0] < 0.0:
        raise NotIdentifiableError(
            f"implausible model: a0 = {a[0]:.3g} /s (95 % up to {a[0] + z * se_a[0]:.3g}) makes the rate loop unstable "
            "on its own; a multirotor's body rate responds to its controller output as a lag or an integrator. "
            "The data do not identify it (little excitation of the rate loop, or disturbances the model lacks)"
        )
    if structure == "di":
        model_obj = PlantModel.double_integrator(b0, L)
    elif structure == "foptd":  # (n_a 0: a0 held at 0, _fit_structure)
        extra["a0_ci"] = [a[0] - z * se_a[0], a[0] + z * se_a[0]] if n_a else [0.0, 0.0]
        model_obj = PlantModel(b0=b0, a0=a[0] if n_a else 0.0, L=L)
    else:
        extra["a1_ci"] = [a[0] - z * se_a[0], a[0] + z * se_a[0]]
        extra["a0_ci"] = [a[1] - z * se_a[1], a[1] + z * se_a[1]]
        model_obj = PlantModel(b0=b0, a0=a[1], a1=a[0], b1=0.0, L=L)
    spans = win.spans
    out = IdentifiedAxis(
        model=model_obj,
        b0_ci=(b0 - z * se_b0, b0 + z * se_b0),
        L_ci=(max(0.0, L - z * se_L), L + z * se_L),
        fit_r2=float(r2),
        axis=data.axis,
        window=(float(spans[0][0]), float(spans[-1][1])),
        residual_std=float(np.std(resid)),
        n_samples=int(n),
        warnings=warnings,
        extra=extra,
        disturbances=steps,
        loop=data.loop,
        units=data.units,
    )
    try:
        out.unmodelled = unmodelled_lag(model.held, win.spans, data.t, data.y, dt, model_obj, [ts for ts, _ in sol.steps],
                                        delay_bounds, zero=model_obj.structure is not Structure.DI and _open_loop(data))
        extra["unmodelled"] = out.unmodelled  # where bench/quality.py's from-data designs read it
    except (np.linalg.LinAlgError, ValueError) as exc:
        warnings.append(f"unmodelled dynamics not estimated ({exc})")
    if structure != "di":
        # the integral form's R^2 leans on the measured output's integrals: report the simulation's
        extra["fit_r2_integral_form"] = float(r2)
        out.fit_r2 = _simulation_r2(data, out, u_limit)
        if out.fit_r2 < 0.5 and not any(w.startswith("poor fit") for w in warnings):
            warnings.append(f"poor fit: R^2 = {out.fit_r2:.3f} (the model simulated from the input)")
    return out


def _fmt_rms(resid: np.ndarray, data: StepData) -> str:
    rms = float(np.sqrt(np.mean(resid * resid)))
    return f"rms {math.degrees(rms):.3g} deg" if data.loop == "angle" else f"rms {math.degrees(rms):.3g} deg/s"


def _refine_output_error(data: StepData, fit: IdentifiedAxis, opts: dict, skip: float) -> None:
    """Refine ``fit``'s denominator and delay by output error (its simulation from the input; the linear parts,
    ``b0``, each window's free response, bias and step sizes, projected out), in place, where that simulates the
    data better by BIC (one log(n_eff) per parameter moved is not asked: the parameters are the same, only their
    estimate changes; a gain smaller than 1 % of the misfit is left alone). The integral form's estimate is
    consistent but leans on the measured output's integrals: in a step test of 1/(s+1)^3 its SOPTD took a delay
    of 0.03 s for the least-squares fit's 0.39 s at a lower simulated R^2. The intervals are recentred on the
    refined values with the integral form's standard errors; ``extra["output_error_refinement"]`` has both."""
    m = fit.model
    u_in, _ = _input(data, opts["u_limit"])
    held = HeldInput.bridging_gaps(data.t, u_in, data.dt)
    spans = [tuple(w) for w in fit.extra.get("windows") or [list(fit.window)]]
    steps = [d.t for d in fit.disturbances]
    oe = _OutputError(held, spans, data.t, data.y, data.dt, steps)
    lo, hi = opts["delay_bounds"]
    keep = np.concatenate([g >= data.t[0] + skip for g in oe.grids])
    den0 = np.asarray(m.den, dtype=float)[1:]  # monic: the a's, highest power first

    def resid(theta: np.ndarray) -> np.ndarray:
        den = np.concatenate([[1.0], np.exp(theta[:-1])])
        with np.errstate(all="ignore"):
            r = oe.residual(oe.prepare(den), float(np.clip(theta[-1], lo, hi)))[1][keep]
        return r if np.all(np.isfinite(r)) else np.full(r.size, 1e6)

    if np.any(den0 <= 0.0) or not (lo <= m.L <= hi):
        return
    theta0 = np.concatenate([np.log(den0), [m.L]])
    r0 = resid(theta0)
    ssr0 = float(r0 @ r0)
    try:
        res = optimize.least_squares(resid, theta0, bounds=(np.concatenate([np.full(den0.size, -np.inf), [lo]]),
                                                            np.concatenate([np.full(den0.size, np.inf), [hi]])),
                                     x_scale=np.concatenate([np.ones(den0.size), [max(m.L, data.dt * 10)]]),
                                     max_nfev=60 * theta0.size)
    except (np.linalg.LinAlgError, ValueError) as exc:
        fit.warnings.append(f"auto: output-error refinement not done ({exc})")
        return
    ssr1 = 2.0 * float(res.cost)
    if not ssr1 < 0.99 * ssr0:
        return
    den = np.concatenate([[1.0], np.exp(res.x[:-1])])
    L = float(np.clip(res.x[-1], lo, hi))
    b0 = oe.residual(oe.prepare(den), L)[2]
    if not b0 > 0.0:
        return
    before = {"model": m.describe(), "fit_r2": fit.fit_r2}
    new = PlantModel(b0=b0, a0=float(den[-1]), L=L) if den.size == 2 else \
        PlantModel(b0=b0, a0=float(den[2]), a1=float(den[1]), b1=0.0, L=L)
    shift_b, shift_L = b0 - m.b0, L - m.L
    fit.model = new
    fit.b0_ci = (fit.b0_ci[0] + shift_b, fit.b0_ci[1] + shift_b)
    fit.L_ci = (max(0.0, fit.L_ci[0] + shift_L), fit.L_ci[1] + shift_L)
    fit.fit_r2 = _simulation_r2(data, fit, opts["u_limit"])
    try:
        fit.unmodelled = unmodelled_lag(held, spans, data.t, data.y, data.dt, new, steps, (lo, hi), zero=_open_loop(data))
        fit.extra["unmodelled"] = fit.unmodelled
    except (np.linalg.LinAlgError, ValueError) as exc:
        fit.warnings.append(f"unmodelled dynamics not estimated after the output-error refinement ({exc})")
    fit.extra["output_error_refinement"] = {"before": before, "after": {"model": new.describe(), "fit_r2": fit.fit_r2},
                                            "ssr_ratio": ssr1 / ssr0}


def _simulated_residual(data: StepData, ident: IdentifiedAxis, u_limit, skip: float) -> np.ndarray:
    """Output less the model simulated from the input (:func:`model_response`) over the fitted windows, from
    ``skip`` s after the log's start (where the response no longer depends on the input before the log)."""
    with np.errstate(all="ignore"):
        t, y_model = model_response(data, ident, u_limit=u_limit)
        r = np.interp(t, data.t, data.y) - y_model
    return r[t >= data.t[0] + skip]


def _simulation_r2(data: StepData, ident: IdentifiedAxis, u_limit) -> float:
    """R^2 of the model simulated from the input (at least -1: a diverging simulation is just a poor fit)."""
    with np.errstate(all="ignore"):
        t, y_model = model_response(data, ident, u_limit=u_limit)
    if not np.all(np.isfinite(y_model)):
        return -1.0
    y = np.interp(t, data.t, data.y)
    spans = ident.extra.get("windows") or [list(ident.window)]
    sst = 0.0
    for t0, t1 in spans:
        sel = (t >= t0) & (t <= t1)
        sst += float(np.sum((y[sel] - y[sel].mean()) ** 2))
    with np.errstate(all="ignore"):
        ssr = float(np.sum((y - y_model) ** 2))
    return max(-1.0, 1.0 - ssr / sst) if sst > 0 and np.isfinite(ssr) else -1.0


def fit_axis(
    data: StepData,
    structure: str | Structure | None = None,
    window=None,
    *,
    delay_bounds: tuple[float, float] = DEFAULT_DELAY_BOUNDS,
    u_limit: float | None = DEFAULT_U_LIMIT,
    confidence: float = 0.95,
    strict: bool = False,
    disturbances: int | str = "auto",
) -> IdentifiedAxis:
    """Fit a plant model to one axis's closed-loop data.

    Parameters
    ----------
    data : StepData
        The axis's samples; the plant input is ``data.u + data.d``.
    structure : {"di", "foptd", "soptd", "auto"} or None, optional
        ``di`` is ``b0/s^2 e^{-Ls}``; ``foptd`` ``b0/(s + a0) e^{-Ls}``;
        ``soptd`` ``b0/(s^2 + a1 s + a0) e^{-Ls}`` (``b1 = 0``); ``auto`` fits
        all three and keeps the one with the lowest BIC (criteria and reason
        in ``extra``). Default ``None``: by what the data hold
        (:func:`default_structure`: ``foptd`` for a rate loop, ``di`` for an angle).
    window : (float, float) or list of them or None, optional
        Time window(s) ``(t0, t1)`` in s to fit; each window has its own
        initial conditions and input bias, the model is shared.
        Default ``None``: the data's ``segments`` (all the data if none).
    delay_bounds : (float, float), optional
        Search range of ``L`` in s. Default ``(0.0, 0.5)``.
    u_limit : float or None, optional
        Actuator limit of ``|u|`` (V): the input is clipped at it (what the
        plant received), saturated samples are left out of the cost and
        windows saturated in over 90 % of their samples are dropped.
        Default 10. ``None`` disables it.
    confidence : float, optional
        Level of the intervals ``b0_ci``, ``L_ci``. Default 0.95.
    strict : bool, optional
        Raise instead of warning when the data cannot identify the model.
        Default ``False``.
    disturbances : int or "auto", optional
        Most unrecorded input steps to look for (0: none, only a constant
        bias per window). Default ``"auto"``: one per 8 s of data, at most 8 and
        at least 2); the count used is chosen by BIC (``extra["disturbance_choice"]``).

    Returns
    -------
    IdentifiedAxis
        Model, intervals (Newey-West covariance, honest for correlated
        residuals), ``fit_r2``, warnings, the unrecorded input steps found
        (``disturbances``); ``extra`` has the standard errors, the per-window
        input bias (input units), AIC/BIC and, for ``auto``, ``criteria`` and
        ``reason``.

    Raises
    ------
    NotIdentifiableError
        No usable samples, constant input, too few samples, a gain that is not
        positive or not determined; and under ``strict`` any warning.
    IdentificationError
        Bad arguments.
    """
    if not isinstance(data, StepData):
        raise IdentificationError(f"data must be a StepData, got {type(data).__name__}")
    kind = _parse_structure(structure, data)
    try:
        lo, hi = (float(v) for v in delay_bounds)
    except (TypeError, ValueError):
        raise IdentificationError(f"delay_bounds must be (low, high) in s, got {delay_bounds!r}") from None
    if not (0.0 <= lo <= hi and np.isfinite(hi)):
        raise IdentificationError(f"delay_bounds must satisfy 0 <= low <= high, got {delay_bounds!r}")
    if not 0.0 < confidence < 1.0:
        raise IdentificationError(f"confidence must be in (0, 1), got {confidence!r}")
    if disturbances != "auto":
        _max_steps(_Windows([], [], [], [(0.0, 0.0)]), disturbances)  # checks the argument
    spans = _parse_windows(data, window)
    opts: dict[str, Any] = dict(delay_bounds=(lo, hi), u_limit=u_limit, confidence=confidence, disturbances=disturbances)
    # Tall, thin matrices (n x 10-30): BLAS threads only contend (measured 5 ms vs 90 ms a QR on a busy 2-core machine).
    with threadpool_limits(1, user_api="blas"):
        if kind == "soptd":
            result = _fit_soptd(data, spans, opts)
        elif kind != "auto":
            result = _fit_structure(data, kind, spans, **opts)
        else:
            result = _fit_auto(data, spans, opts)
    if strict and result.warnings:
        raise NotIdentifiableError("; ".join(result.warnings))
    return result


def _fit_auto(data: StepData, spans, opts) -> IdentifiedAxis:
    fits: dict[str, IdentifiedAxis] = {}
    failed: dict[str, str] = {}
    for kind in ("di", "foptd", "soptd"):
        try:
            fits[kind] = _fit_soptd(data, spans, opts, fits.get("foptd")) if kind == "soptd" else \
                _fit_structure(data, kind, spans, **opts)
        except NotIdentifiableError as exc:
            failed[kind] = str(exc)
    if not fits:
        raise NotIdentifiableError("; ".join(f"{k}: {m}" for k, m in failed.items()))
    # Ranked by the output error, the model simulated from the input (what a design relies on): the rational
    # structures' integral-form residuals lean on the measured output's integrals and favour the FOPTD (the SOPTD of
    # a step test of 1/(s+1)^3 simulates it better, R^2 0.99923 for 0.99836, and its integral-form BIC was worse).
    # The double integrator's integral form is its simulation. One effective sample size for all candidates, else
    # the criteria don't compare: that of the best-simulating model's residuals (a wrong model's residuals are
    # correlated by the misfit, not by the noise).
    # Compared from where no candidate's response depends on the input before the log: after the seconds the fits
    # left out of their cost (_history) and the longest fitted delay, up to the input's first change (a log that
    # starts with the input at a new level: a held input before it, the assumption, misfits every model there).
    u_in = _input(data, opts["u_limit"])[0]
    moved = np.flatnonzero(np.abs(u_in - u_in[0]) > _QUIET_TOL * float(np.ptp(u_in)))
    first_change = float(data.t[moved[0]] - data.t[0]) if moved.size else 0.0
    skip = max(_history(data, u_in, opts["delay_bounds"][1]), min(max(f.model.L for f in fits.values()), first_change))
    sim = {kind: _simulated_residual(data, f, opts["u_limit"], skip) for kind, f in fits.items()}
    mse = {kind: float(r @ r) / r.size if r.size and np.all(np.isfinite(r)) else math.inf for kind, r in sim.items()}
    best_sim = min(fits, key=lambda kind: mse[kind])
    r_best = sim[best_sim]
    n_eff = effective_samples(r_best) if r_best.size > 8 and np.isfinite(mse[best_sim]) else float(r_best.size)
    n = r_best.size
    criteria = {}
    for kind, f in fits.items():
        log_like = n_eff * np.log(max(mse[kind], 1e-300)) if np.isfinite(mse[kind]) else math.inf
        k = f.extra["n_params"]
        criteria[kind] = {
            "aic": float(log_like + 2 * k),
            "bic": float(log_like + k * np.log(max(n_eff, 2.0))),
            "fit_r2": f.fit_r2,
            "n_params": k,
            "ssr_simulated": float(mse[kind] * sim[kind].size),
        }
    ranked = sorted(fits, key=lambda kind: criteria[kind]["bic"])
    # A process that settles is not an integrator, whatever the criterion says of the misfits: a rational fit whose
    # a0 is positive beyond its interval (a finite static gain) rules the double integrator out.
    settles = [k for k in ("foptd", "soptd") if k in fits and fits[k].extra["a0_ci"][0] > 0.0]
    if ranked[0] == "di" and settles:
        ranked = [k for k in ranked if k != "di"] + ["di"]
    best = ranked[0]
    runner = ranked[1] if len(ranked) > 1 else None
    reason = f"{best} has the lowest BIC ({criteria[best]['bic']:.1f}"
    if settles and "di" in fits and criteria["di"]["bic"] < criteria[best]["bic"]:
        reason = (f"{best} has the lowest BIC but di's ({criteria[best]['bic']:.1f}; di {criteria['di']['bic']:.1f}, "
                  f"ruled out: the process settles, {settles[0]} has a0 > 0 beyond its interval")
        runner = None
    reason += f"; next {runner} {criteria[runner]['bic']:.1f}" if runner else ""
    reason += f"; by the simulated output error, n_eff = {n_eff:.0f} of {n} samples)"
    chosen = fits[best]
    if best != "di":
        _refine_output_error(data, chosen, opts, skip)
    for kind, msg in failed.items():
        chosen.warnings.append(f"auto: {kind} not fitted ({msg})")
    chosen.extra["criteria"] = criteria
    chosen.extra["reason"] = reason
    chosen.extra["structure_choice"] = best
    return chosen


def _fit_soptd(data: StepData, spans, opts: dict, foptd: IdentifiedAxis | None = None) -> IdentifiedAxis:
    """The SOPTD fit: the integral form's (:func:`_fit_structure`), or, where that fails (a gain that is not positive,
    a model that does not settle or simulates the data poorly, or, with ``foptd`` given, worse than that FOPTD), the
    SOPTD limit of the FOPTD refined by output error (:func:`_soptd_from_foptd`) if it simulates the data better.
    ``foptd``: the FOPTD fit if done already (else it is fitted: the comparison costs one FOPTD fit).

    A first-order process leaves the SOPTD's second pole free: the integral form, whose equation holds ``y`` with
    coefficient 1, has no exact solution there, and its sum of squares can be lowest at a delay where the output's
    own integrals do the fitting (the paper's Example 1 tank, ``3.6215/(330.46 s + 1) e^{-11.7 s}``: ``a1 < 0``,
    ``b0 < 0`` at L = 85 s for 11.7), while the FOPTD with a fast real second pole fits as least squares does.
    """
    refused: NotIdentifiableError | None = None
    fit: IdentifiedAxis | None = None
    try:
        fit = _fit_structure(data, "soptd", spans, **opts)
    except _NonPositiveGain as exc:
        refused = exc
    # an SOPTD that simulates the data worse than the FOPTD it nests (the FOPTD is its limit of a fast second pole) is
    # not the least-squares SOPTD: its FOPTD limit refined by output error is tried too, and the better kept (the step
    # test of 1/((s+1)(0.2s+1)(0.04s+1)(0.008s+1)): the integral form at L = 0, R^2 0.99940 for the FOPTD's 0.99946)
    if foptd is None and fit is not None:
        try:
            foptd = _fit_structure(data, "foptd", spans, **opts)
        except NotIdentifiableError as exc:
            fit.warnings.append(f"soptd: the FOPTD to compare with was not fitted ({exc})")
    worse = foptd is not None and fit is not None and fit.fit_r2 < foptd.fit_r2
    if fit is not None and (fit.model.a1 or 0.0) > 0.0 and fit.model.a0 > 0.0 and fit.fit_r2 >= 0.5 and not worse:
        return fit
    if foptd is None:
        try:
            foptd = _fit_structure(data, "foptd", spans, **opts)
        except NotIdentifiableError as exc:
            if fit is not None:
                fit.warnings.append(f"soptd: the FOPTD to start from was not fitted ({exc})")
                return fit
            raise NotIdentifiableError(f"{refused}; the FOPTD to start from was not fitted either ({exc})") from exc
    if fit is None:
        why = f"its gain is not positive: {refused}"
    elif worse and (fit.model.a1 or 0.0) > 0.0 and fit.model.a0 > 0.0:
        why = f"{fit.model.describe()} simulates the data worse than the FOPTD (R^2 {fit.fit_r2:.5f} < {foptd.fit_r2:.5f})"
    else:
        why = f"{fit.model.describe()} does not settle or simulates the data poorly (R^2 {fit.fit_r2:.4f})"
    try:
        limit = _soptd_from_foptd(data, foptd, opts, why)
    except NotIdentifiableError as exc:
        if fit is None:
            raise NotIdentifiableError(f"{refused}; the FOPTD's SOPTD limit is refused too ({exc})") from exc
        return fit
    if limit is not None and (fit is None or limit.fit_r2 > fit.fit_r2):
        return limit
    if fit is None:
        assert refused is not None
        raise refused
    return fit


def _soptd_from_foptd(data: StepData, fo: IdentifiedAxis, opts: dict, why: str) -> IdentifiedAxis | None:
    """The SOPTD ``K/((T1 s + 1)(T2 s + 1)) e^{-Ls}`` from the FOPTD ``K/(T s + 1) e^{-L_f s}``: ``T1 = T`` and a fast
    second pole (``T2`` a tenth of ``T`` or half of ``L_f``, the smaller; ``L = L_f - T2``), then ``T1``, ``T2`` (log,
    so the poles stay real and stable) and ``L`` by output error (``scipy.optimize.least_squares``; ``b0``, each
    window's free response, bias and the FOPTD's unrecorded steps projected out). Intervals from the output error's
    Jacobian (Newey-West, :func:`identification.uncertainty.hac_covariance`). ``None`` if the FOPTD does not settle
    with a positive gain or the refinement fails; refused (:func:`_check_gain`) like an SOPTD fit."""
    m = fo.model
    if not (m.b0 > 0.0 and m.a0 > 0.0):
        return None
    u_in, _ = _input(data, opts["u_limit"])
    dt = data.dt
    held = HeldInput.bridging_gaps(data.t, u_in, dt)
    spans = [tuple(w) for w in fo.extra.get("windows") or [list(fo.window)]]
    steps = [d.t for d in fo.disturbances]
    oe = _OutputError(held, spans, data.t, data.y, dt, steps)
    lo, hi = opts["delay_bounds"]
    skip = _history(data, u_in, hi)
    keep = np.concatenate([g >= data.t[0] + skip for g in oe.grids])

    def den_of(theta: np.ndarray) -> np.ndarray:
        t1, t2 = math.exp(float(theta[0])), math.exp(float(theta[1]))
        return np.array([1.0, 1.0 / t1 + 1.0 / t2, 1.0 / (t1 * t2)])

    def run(theta: np.ndarray) -> tuple[float, np.ndarray, float]:
        with np.errstate(all="ignore"):
            ssr, r, b0 = oe.residual(oe.prepare(den_of(theta)), float(np.clip(theta[2], lo, hi)))
        return ssr, r, b0

    def resid(theta: np.ndarray) -> np.ndarray:
        r = run(theta)[1][keep]
        return r if np.all(np.isfinite(r)) else np.full(r.size, 1e6)

    T = 1.0 / m.a0
    t2 = max(min(0.1 * T, 0.5 * m.L), dt / 4.0)
    theta0 = np.array([math.log(T), math.log(t2), float(np.clip(m.L - t2, lo, hi))])
    try:
        res = optimize.least_squares(resid, theta0, bounds=([-np.inf, -np.inf, lo], [np.inf, np.inf, max(hi, lo + 1e-9)]),
                                     x_scale=np.array([1.0, 1.0, max(m.L, dt * 10)]), max_nfev=200)
    except (np.linalg.LinAlgError, ValueError):
        return None
    theta = res.x if 2.0 * float(res.cost) <= float(np.sum(resid(theta0) ** 2)) else theta0
    den, L = den_of(theta), float(np.clip(theta[2], lo, hi))
    _, r_all, b0 = run(theta)
    if not (b0 > 0.0 and np.all(np.isfinite(r_all))):
        return None
    # Jacobian of the residual in [b0, a1, a0, L] by central differences at fixed b0: the projection of each window's
    # free response and bias moves with the denominator too (a second pole's free response takes up what the delay
    # gives up: on Example 1 the output's projection moved as much as the model's, and the model's derivative alone
    # gave b0 a 0.2 % standard error where any T2 in 0.05-2.5 s fits to a tenth of the noise's variance)
    params = np.array([den[1], den[2], L])

    def resid_at(p: np.ndarray) -> np.ndarray:
        y_perp, x_perp = _projected(oe, np.array([1.0, p[0], p[1]]), float(p[2]))
        return y_perp - b0 * x_perp

    cols = [-_projected(oe, den, L)[1]]
    for j in range(3):
        h = 1e-4 * (max(params[j], dt) if j == 2 else params[j])  # relative (a1, a0 > 0); L: at least 1e-4 sample
        up, down = params.copy(), params.copy()
        up[j] += h
        down[j] = max(down[j] - h, 0.0) if j == 2 else down[j] - h
        cols.append((resid_at(up) - resid_at(down)) / (up[j] - down[j]))
    jac = np.column_stack(cols)[keep]
    if not np.all(np.isfinite(jac)):
        return None
    cov, _ = hac_covariance(jac, r_all[keep])
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    gain = b0 / float(den[2])
    gain_se = _static_gain_se(np.array([b0, den[1], den[2]]), cov, 2)
    _check_gain(b0, float(se[0]), lambda: "", gain, gain_se)
    z = float(stats.norm.ppf(0.5 + float(fo.extra.get("confidence", 0.95)) / 2.0))
    new = PlantModel(b0=b0, a0=float(den[2]), a1=float(den[1]), b1=0.0, L=L)
    t1, t2 = sorted((math.exp(float(theta[0])), math.exp(float(theta[1]))), reverse=True)
    extra = {k: v for k, v in fo.extra.items() if k not in ("fit_r2_integral_form", "unmodelled", "aic", "bic", "ssr")}
    extra.update(structure="soptd", b0_se=float(se[0]), L_se=float(se[3]), n_params=int(fo.extra["n_params"]) + 1,
                 a1_ci=[float(den[1] - z * se[1]), float(den[1] + z * se[1])],
                 a0_ci=[float(den[2] - z * se[2]), float(den[2] + z * se[2])], static_gain=gain, static_gain_se=gain_se,
                 soptd_from_foptd={"foptd": m.describe(), "foptd_fit_r2": fo.fit_r2, "T1": t1, "T2": t2,
                                   "integral_form": why})
    warnings = [w for w in fo.warnings if not w.startswith("poorly determined")]
    warnings.append(f"soptd: the integral form's fit failed ({why.split(' (')[0]}); this is the FOPTD {m.describe()} with a "
                    f"second real pole T2 = {t2:.3g} s (T1 = {t1:.3g} s) refined by output error: the data show "
                    "little of a second lag, prefer the FOPTD")
    if se[0] > 0.1 * b0:
        reach = "; its 95 % interval reaches 0: no robust design on the (b0, L) box" if b0 - z * float(se[0]) <= 0.0 else ""
        warnings.append(f"poorly determined: b0 (the SOPTD's high-frequency gain) has a standard error of "
                        f"{100 * se[0] / b0:.0f} % of b0, the static gain b0/a0 = {gain:.4g} one of {100 * gain_se / gain:.2g} % "
                        f"(the second pole is what the data leave open{reach})")
    out = IdentifiedAxis(model=new, b0_ci=(b0 - z * float(se[0]), b0 + z * float(se[0])),
                         L_ci=(max(0.0, L - z * float(se[3])), L + z * float(se[3])), fit_r2=fo.fit_r2, axis=fo.axis,
                         window=fo.window, residual_std=float(np.std(r_all[keep])), n_samples=fo.n_samples,
                         warnings=warnings, extra=extra, disturbances=list(fo.disturbances), loop=fo.loop, units=fo.units)
    out.fit_r2 = _simulation_r2(data, out, opts["u_limit"])
    try:
        out.unmodelled = unmodelled_lag(held, spans, data.t, data.y, dt, new, steps, (lo, hi), zero=_open_loop(data))
        extra["unmodelled"] = out.unmodelled
    except (np.linalg.LinAlgError, ValueError) as exc:
        warnings.append(f"unmodelled dynamics not estimated ({exc})")
    return out


def _projected(oe: _OutputError, den: np.ndarray, L: float) -> tuple[np.ndarray, np.ndarray]:
    """The output and the forced response of ``1/den(s) e^{-Ls}`` to the input on ``oe``'s grids, each window's free
    response, bias and steps projected out: the residual of :meth:`_OutputError.residual` is ``y - b0 x``."""
    sg, qs = oe.prepare(den)
    ys, xs = [], []
    with np.errstate(all="ignore"):
        for tg, y, q in zip(oe.grids, oe.ys, qs):
            f = filter_first_integral(sg, oe.held.first(tg - L))
            xs.append(f - q @ (q.T @ f))
            ys.append(y - q @ (q.T @ y))
    return np.concatenate(ys), np.concatenate(xs)


class _Simulation:
    """Output-error simulation of a rational model on a uniform grid: forced, free and disturbance responses."""

    def __init__(self, held: HeldInput, t: np.ndarray, den: np.ndarray, dt: float) -> None:
        self.held, self.t, self.dt = held, t, dt
        self.sg = discretize(den, dt)

    def columns(self, L: float, steps: Sequence[float]) -> np.ndarray:
        t = self.t
        forced = filter_first_integral(self.sg, self.held.first(t - L))
        free = free_responses(self.sg, t.size)
        bias = filter_first_integral(self.sg, t - t[0])
        cols = [forced[:, None], free, bias[:, None]]
        for ts in steps:
            cols.append(filter_first_integral(self.sg, np.maximum(t - ts, 0.0))[:, None])
        return np.column_stack(cols)


def model_response(data: StepData, ident: IdentifiedAxis, *, u_limit: float | None = DEFAULT_U_LIMIT) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the identified model from the data's input over its fitted windows.

    The model parameters and the disturbance-step times are those of ``ident``; each window's initial
    conditions, bias and step sizes are re-estimated (linear least squares), as in the fit. The rational
    structures are simulated (output error) on a uniform grid at the median sample time.

    Returns
    -------
    t, y_model : ndarray
        Times (s) and simulated output; windows are concatenated.
    """
    m = ident.model
    spans = [tuple(s) for s in (ident.extra.get("windows") or [list(ident.window)])]
    u_in, _ = _input(data, u_limit)
    dt = data.dt
    held = HeldInput.bridging_gaps(data.t, u_in, dt)
    ts_all = [d.t for d in ident.disturbances]
    out_t, out_y = [], []
    for t0, t1 in spans:
        steps = [ts for ts in ts_all if t0 < ts < t1]
        if m.structure is Structure.DI:
            t = data.t[(data.t >= t0) & (data.t <= t1)]
            forced = held.second(t - m.L)
            tau = t - t0
            others = np.column_stack([np.ones_like(tau), tau, tau * tau / 2.0] + [np.maximum(t - ts, 0.0) ** 2 / 2.0 for ts in steps])
        else:
            t = t0 + dt * np.arange(int(np.floor((t1 - t0) / dt + 1e-9)) + 1)
            cols = _Simulation(held, t, np.asarray(m.den, dtype=float), dt).columns(m.L, steps)
            forced, others = cols[:, 0], cols[:, 1:]
        if t.size < 2:
            continue
        y = np.interp(t, data.t, data.y)
        with np.errstate(over="ignore", invalid="ignore"):
            coef = _linear_solve(others, y - m.b0 * forced) if np.all(np.isfinite(others)) else np.zeros(others.shape[1])
        out_t.append(t)
        out_y.append(m.b0 * forced + others @ coef)
    return np.concatenate(out_t), np.concatenate(out_y)
