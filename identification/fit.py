"""Output-error fitting of ``b0/s^2 e^{-Ls}`` (and FOPTD/SOPTD) from closed-loop step data.

The model is simulated from the measured plant input ``u + d`` and compared
with the measured angle; the noisy angle is never differentiated. For a fixed
delay (and fixed denominator) the output is linear in ``b0``, the initial
conditions and a constant input bias, so those come from linear least
squares; the delay (and the denominator) are then refined by scipy's bounded
optimisers. Each data window gets its own initial conditions and bias.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import optimize, stats

from identification.data import StepData
from identification.errors import IdentificationError, NotIdentifiableError
from identification.models import IdentifiedAxis, PlantModel, Structure
from identification.response import HeldInput, discretize, filter_first_integral, free_responses
from identification.uncertainty import effective_samples, hac_covariance

__all__ = ["fit_axis", "model_response", "DEFAULT_DELAY_BOUNDS", "DEFAULT_U_LIMIT"]

DEFAULT_DELAY_BOUNDS = (0.0, 0.5)  #: s, search range of L
DEFAULT_U_LIMIT = 10.0  #: V, actuator limit of the rig
_MIN_SAMPLES = 20


@dataclass
class _Windows:
    """Fit samples of every window: original-grid indices or a uniform resampled grid."""

    t: list[np.ndarray]
    y: list[np.ndarray]
    keep: list[np.ndarray]  # cost mask (False = saturated sample)
    spans: list[tuple[float, float]]
    warnings: list[str] = field(default_factory=list)
    n_saturated: int = 0
    n_total: int = 0


@dataclass
class _Solution:
    theta: np.ndarray  # nonlinear parameters: L [, a0 [, a1]]
    beta: np.ndarray  # linear: b0, then per window nuisance
    design: np.ndarray  # columns at the kept samples
    y: np.ndarray
    resid: np.ndarray
    n_nuisance: int


def _parse_structure(structure: str | Structure) -> str:
    value = structure.value if isinstance(structure, Structure) else str(structure).lower()
    if value not in ("di", "foptd", "soptd", "auto"):
        raise IdentificationError(f"structure must be one of di, foptd, soptd, auto; got {structure!r}")
    return value


def _parse_windows(data: StepData, window) -> list[tuple[float, float]]:
    if window is None:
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


def _select(data: StepData, spans, saturated, uniform_dt: float | None, history: float = 0.0) -> _Windows:
    """Samples of each window; ``history`` (s): the input before the log start is unknown, so the first
    ``history`` s of the log (the largest delay) are left out of the cost."""
    win = _Windows([], [], [], [])
    for t0, t1 in spans:
        if uniform_dt is None:
            idx = np.nonzero((data.t >= t0) & (data.t <= t1))[0]
            t, y, sat = data.t[idx], data.y[idx], saturated[idx]
        else:
            t = t0 + uniform_dt * np.arange(int(np.floor((t1 - t0) / uniform_dt + 1e-9)) + 1)
            y = np.interp(t, data.t, data.y)
            sat = np.interp(t, data.t, saturated.astype(float)) > 0.0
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
        win.spans.append((t0, t1))
    if not win.t:
        reason = "; ".join(win.warnings) or "no samples"
        raise NotIdentifiableError(f"no usable data window ({reason}); the input is saturated throughout or the window is too short")
    return win


class _DoubleIntegrator:
    """Columns ``[∫∫u(t-L), 1, τ, τ²/2]`` (the last three per window)."""

    n_theta = 1

    def __init__(self, held: HeldInput, win: _Windows) -> None:
        self.held = held
        self.win = win
        blocks = []
        for t, keep, (t0, _) in zip(win.t, win.keep, win.spans):
            tau = t[keep] - t0
            blocks.append(np.column_stack([np.ones_like(tau), tau, tau * tau / 2.0]))
        self.nuisance = _block_diag(blocks)
        self.t_kept = np.concatenate([t[k] for t, k in zip(win.t, win.keep)])
        self.y = np.concatenate([y[k] for y, k in zip(win.y, win.keep)])

    def columns(self, theta: np.ndarray) -> np.ndarray:
        forced = self.held.second(self.t_kept - theta[0])
        return np.column_stack([forced, self.nuisance])


class _Rational:
    """``1/den(s)`` driven by the delayed input, free responses and a bias response per window."""

    def __init__(self, held: HeldInput, win: _Windows, dt: float, order: int) -> None:
        self.held, self.win, self.dt, self.order = held, win, dt, order
        self.n_theta = 1 + order
        self.y = np.concatenate([y[k] for y, k in zip(win.y, win.keep)])

    def den(self, theta: np.ndarray) -> np.ndarray:
        return np.array([1.0, theta[1]]) if self.order == 1 else np.array([1.0, theta[2], theta[1]])

    def columns(self, theta: np.ndarray) -> np.ndarray:
        sg = discretize(self.den(theta), self.dt)
        forced, blocks = [], []
        for t, keep, (t0, _) in zip(self.win.t, self.win.keep, self.win.spans):
            x = self.held.first(t - theta[0])
            forced.append(filter_first_integral(sg, x)[keep])
            free = free_responses(sg, t.size)
            bias = filter_first_integral(sg, t - t0)
            blocks.append(np.column_stack([free, bias])[keep])
        return np.column_stack([np.concatenate(forced), _block_diag(blocks)])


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


def _linear_solve(design: np.ndarray, y: np.ndarray) -> np.ndarray:
    scale = np.linalg.norm(design, axis=0)
    scale[scale == 0.0] = 1.0
    coef, *_ = np.linalg.lstsq(design / scale, y, rcond=None)
    return coef / scale


def _solve_di(model: _DoubleIntegrator, bounds: tuple[float, float], dt: float) -> np.ndarray:
    """Delay by a grid over ``bounds`` then bounded scalar refinement; nuisance projected out once."""
    q, _ = np.linalg.qr(model.nuisance)
    y_perp = model.y - q @ (q.T @ model.y)

    def ssr(L: float) -> float:
        x = model.held.second(model.t_kept - L)
        x = x - q @ (q.T @ x)
        xx = float(x @ x)
        if xx <= 1e-300:
            return float(y_perp @ y_perp)
        return float(y_perp @ y_perp) - float(x @ y_perp) ** 2 / xx

    lo, hi = bounds
    step = max(dt / 2.0, (hi - lo) / 200.0) if hi > lo else 1.0  # a bracket only: refined below
    grid = np.arange(lo, hi + step / 2.0, step) if hi > lo else np.array([lo])
    costs = np.array([ssr(L) for L in grid])
    k = int(np.argmin(costs))
    if hi > lo:
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        res = optimize.minimize_scalar(ssr, bounds=(a, b), method="bounded", options={"xatol": 1e-6})
        L = float(res.x) if res.fun <= costs[k] else float(grid[k])
    else:
        L = float(grid[0])
    return np.array([L])


def _rational_starts(order: int, bounds: tuple[float, float], hints: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Starting points: hints (e.g. from simpler fits), then a small grid of delays and denominators."""
    lo, hi = bounds
    delays = sorted({lo, lo + 0.2 * (hi - lo), lo + 0.5 * (hi - lo)})
    dens = [(0.0,), (1.0,), (10.0,)] if order == 1 else [(0.0, 0.0), (1.0, 2.0), (10.0, 7.0)]
    return [np.asarray(h, dtype=float) for h in hints] + [np.array([L, *a]) for L in delays for a in dens]


def _solve_rational(model: _Rational, bounds: tuple[float, float], hints: Sequence[np.ndarray]) -> np.ndarray:
    def resid(theta: np.ndarray) -> np.ndarray:
        design = model.columns(theta)
        return model.y - design @ _linear_solve(design, model.y)

    lower = [bounds[0]] + [-np.inf] * model.order
    upper = [max(bounds[1], bounds[0] + 1e-9)] + [np.inf] * model.order
    starts = []
    for x0 in _rational_starts(model.order, bounds, hints):
        x0[0] = float(np.clip(x0[0], lower[0], upper[0]))
        with np.errstate(over="ignore", invalid="ignore"):
            cost = float(np.sum(resid(x0) ** 2))
        starts.append((cost if np.isfinite(cost) else np.inf, len(starts), x0))
    best = None
    for _, _, x0 in sorted(starts, key=lambda s: s[:2])[:3]:  # refine only the three most promising starts
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                res = optimize.least_squares(resid, x0, bounds=(lower, upper), x_scale=[0.05] + [1.0] * model.order, max_nfev=60)
        except (ValueError, np.linalg.LinAlgError):
            continue  # a start whose discretisation fails (e.g. overflow) is just not a candidate
        if np.isfinite(res.cost) and (best is None or res.cost < best.cost):
            best = res
    if best is None:
        raise NotIdentifiableError("the rational model fit failed from every start")
    return np.asarray(best.x, dtype=float)


def _solution(model, theta: np.ndarray) -> _Solution:
    design = model.columns(theta)
    beta = _linear_solve(design, model.y)
    return _Solution(theta, beta, design, model.y, model.y - design @ beta, design.shape[1] - 1)


def _jacobian(model, sol: _Solution) -> np.ndarray:
    cols = [sol.design]
    for i in range(sol.theta.size):
        h = 1e-5 if i == 0 else 1e-5 * max(1.0, abs(sol.theta[i]))
        up, dn = sol.theta.copy(), sol.theta.copy()
        up[i] += h
        dn[i] -= h
        cols.append(((model.columns(up) - model.columns(dn)) @ sol.beta / (2.0 * h))[:, None])
    return np.column_stack(cols)


def _rational_dt(data: StepData) -> float:
    # rational models run on a uniform grid, at most 200 Hz (enough for attitude dynamics; 400 Hz logs halve)
    return max(data.dt, 0.005)


def _fit_structure(data: StepData, structure: str, spans, *, delay_bounds, u_limit, confidence, hints=()):
    u_in, saturated = _input(data, u_limit)
    dt = data.dt  # a median over the log: computed once
    held = HeldInput.bridging_gaps(data.t, u_in, dt)
    uniform = None if structure == "di" else _rational_dt(data)
    win = _select(data, spans, saturated, uniform, history=delay_bounds[1])
    n_kept = sum(int(k.sum()) for k in win.keep)
    if structure == "di":
        model = _DoubleIntegrator(held, win)
    else:
        model = _Rational(held, win, uniform, 1 if structure == "foptd" else 2)
    n_params = model.n_theta + 1 + sum(model.order + 1 if structure != "di" else 3 for _ in win.t)
    if n_kept < max(_MIN_SAMPLES, n_params + 5):
        raise NotIdentifiableError(f"too short: {n_kept} usable samples for {n_params} parameters")
    u_fit = np.concatenate([np.interp(t, data.t, u_in) for t in win.t])
    if np.ptp(u_fit) <= 1e-12 * max(1.0, np.abs(u_fit).max()):
        raise NotIdentifiableError("no excitation: the plant input is constant in the fitted window(s)")
    if structure == "di":
        theta = _solve_di(model, delay_bounds, dt)
    else:
        theta = _solve_rational(model, delay_bounds, hints)
    sol = _solution(model, theta)
    jac = _jacobian(model, sol)
    n_lin = sol.beta.size
    rows = [0, n_lin] + list(range(n_lin + 1, n_lin + sol.theta.size))
    cov, bandwidth = hac_covariance(jac, sol.resid, rows=rows)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return _report(data, structure, win, model, sol, se, bandwidth, saturated, u_in, delay_bounds, dt, confidence)


def _report(data, structure, win, model, sol, se, bandwidth, saturated, u_in, delay_bounds, dt, confidence):
    z = float(stats.norm.ppf(0.5 + confidence / 2.0))
    b0, L = float(sol.beta[0]), float(sol.theta[0])
    se_b0, se_L = float(se[0]), float(se[1])
    if b0 == 0.0:
        raise NotIdentifiableError("no excitation: the fitted b0 is exactly zero")
    ssr = float(sol.resid @ sol.resid)
    centred = np.concatenate([y[k] - y[k].mean() for y, k in zip(win.y, win.keep)])
    sst = float(centred @ centred)
    r2 = 1.0 - ssr / sst if sst > 0 else 0.0
    n = sol.y.size
    k_params = sol.beta.size + sol.theta.size + 1
    n_eff = effective_samples(sol.resid)
    log_like = n_eff * np.log(max(ssr / n, 1e-300))
    warnings = list(win.warnings)
    sat_frac = win.n_saturated / max(1, win.n_total)
    if sat_frac > 0.5:
        warnings.append(f"saturated: the input is at its limit in {100 * sat_frac:.0f} % of the fitted samples")
    if abs(se_b0) > 0.1 * abs(b0):
        warnings.append(f"no excitation: b0 is poorly determined (standard error {100 * se_b0 / abs(b0):.0f} % of b0)")
    lo, hi = delay_bounds
    tol = max(dt / 20.0, 1e-4)
    if hi > lo and L >= hi - tol:
        warnings.append(f"delay at the search bound: L = {L:.4g} s = upper bound; widen delay_bounds")
    if hi > lo and lo > 0 and L <= lo + tol:
        warnings.append(f"delay at the search bound: L = {L:.4g} s = lower bound; widen delay_bounds")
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
    }
    if structure == "di":
        nuis = sol.beta[1:].reshape(-1, 3)
        extra["bias"] = [float(c / b0) for c in nuis[:, 2]]  # input units (V): c = b0 d0
        model_obj = PlantModel.double_integrator(b0, L)
    else:
        order = model.order
        nuis = sol.beta[1:].reshape(-1, order + 1)
        extra["bias"] = [float(c / b0) for c in nuis[:, -1]]
        a0 = float(sol.theta[1])
        extra["a0_ci"] = [a0 - z * float(se[2]), a0 + z * float(se[2])]
        if order == 1:
            model_obj = PlantModel(b0=b0, a0=a0, L=L)
        else:
            a1 = float(sol.theta[2])
            extra["a1_ci"] = [a1 - z * float(se[3]), a1 + z * float(se[3])]
            model_obj = PlantModel(b0=b0, a0=a0, a1=a1, b1=0.0, L=L)
    spans = win.spans
    return IdentifiedAxis(
        model=model_obj,
        b0_ci=(b0 - z * se_b0, b0 + z * se_b0),
        L_ci=(max(0.0, L - z * se_L), L + z * se_L),
        fit_r2=float(r2),
        axis=data.axis,
        window=(float(spans[0][0]), float(spans[-1][1])),
        residual_std=float(np.std(sol.resid)),
        n_samples=int(n),
        warnings=warnings,
        extra=extra,
    )


def fit_axis(
    data: StepData,
    structure: str | Structure = "di",
    window=None,
    *,
    delay_bounds: tuple[float, float] = DEFAULT_DELAY_BOUNDS,
    u_limit: float | None = DEFAULT_U_LIMIT,
    confidence: float = 0.95,
    strict: bool = False,
) -> IdentifiedAxis:
    """Fit a plant model to one axis's closed-loop data by output error.

    Parameters
    ----------
    data : StepData
        The axis's samples; the plant input is ``data.u + data.d``.
    structure : {"di", "foptd", "soptd", "auto"}, optional
        ``di`` is ``b0/s^2 e^{-Ls}``; ``foptd`` ``b0/(s + a0) e^{-Ls}``;
        ``soptd`` ``b0/(s^2 + a1 s + a0) e^{-Ls}`` (``b1 = 0``); ``auto`` fits
        all three and keeps the one with the lowest BIC (criteria and reason
        in ``extra``). Default ``"di"``.
    window : (float, float) or list of them or None, optional
        Time window(s) ``(t0, t1)`` in s to fit; each window has its own
        initial angle, rate and input bias, ``b0`` and ``L`` are shared.
        Default ``None``: all the data.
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

    Returns
    -------
    IdentifiedAxis
        Model, intervals (Newey-West covariance, honest for correlated
        residuals), ``fit_r2``, warnings; ``extra`` has the standard errors,
        the per-window input bias (input units), AIC/BIC and, for ``auto``,
        ``criteria`` and ``reason``.

    Raises
    ------
    NotIdentifiableError
        No usable samples, constant input, too few samples; and under
        ``strict`` any warning.
    IdentificationError
        Bad arguments.
    """
    if not isinstance(data, StepData):
        raise IdentificationError(f"data must be a StepData, got {type(data).__name__}")
    kind = _parse_structure(structure)
    try:
        lo, hi = (float(v) for v in delay_bounds)
    except (TypeError, ValueError):
        raise IdentificationError(f"delay_bounds must be (low, high) in s, got {delay_bounds!r}") from None
    if not (0.0 <= lo <= hi and np.isfinite(hi)):
        raise IdentificationError(f"delay_bounds must satisfy 0 <= low <= high, got {delay_bounds!r}")
    if not 0.0 < confidence < 1.0:
        raise IdentificationError(f"confidence must be in (0, 1), got {confidence!r}")
    spans = _parse_windows(data, window)
    opts = dict(delay_bounds=(lo, hi), u_limit=u_limit, confidence=confidence)
    if kind != "auto":
        result = _fit_structure(data, kind, spans, **opts)
    else:
        result = _fit_auto(data, spans, opts)
    if strict and result.warnings:
        raise NotIdentifiableError("; ".join(result.warnings))
    return result


def _fit_auto(data: StepData, spans, opts) -> IdentifiedAxis:
    fits = {"di": _fit_structure(data, "di", spans, **opts)}
    L0 = fits["di"].model.L
    hints = {"foptd": [np.array([L0, 0.0])], "soptd": [np.array([L0, 0.0, 0.0])]}
    for kind in ("foptd", "soptd"):
        try:
            fits[kind] = _fit_structure(data, kind, spans, hints=hints[kind], **opts)
        except NotIdentifiableError as exc:
            fits["di"].warnings.append(f"auto: {kind} not fitted ({exc})")
            continue
        if kind == "foptd":  # first order plus a fast pole at 1/L: a start for the second order
            m = fits["foptd"].model
            p = 1.0 / max(m.L, 0.05)
            hints["soptd"].append(np.array([max(m.L - 1.0 / p, 0.0), m.a0 * p, m.a0 + p]))
    # One effective sample size for all candidates, else the criteria don't compare: that of the best-fitting
    # model's residuals (a wrong model's residuals are correlated by the misfit, not by the noise).
    n = fits["di"].n_samples
    n_eff = min(fits.values(), key=lambda f: f.extra["ssr"]).extra["n_eff"]
    criteria = {}
    for kind, f in fits.items():
        log_like = n_eff * np.log(max(f.extra["ssr"] / n, 1e-300))
        k = f.extra["n_params"]
        criteria[kind] = {
            "aic": float(log_like + 2 * k),
            "bic": float(log_like + k * np.log(max(n_eff, 2.0))),
            "fit_r2": f.fit_r2,
            "n_params": k,
        }
    ranked = sorted(fits, key=lambda kind: criteria[kind]["bic"])
    best = ranked[0]
    runner = ranked[1] if len(ranked) > 1 else None
    reason = f"{best} has the lowest BIC ({criteria[best]['bic']:.1f}"
    reason += f"; next {runner} {criteria[runner]['bic']:.1f}" if runner else ""
    reason += f"; n_eff = {n_eff:.0f} of {n} samples)"
    chosen = fits[best]
    chosen.extra["criteria"] = criteria
    chosen.extra["reason"] = reason
    chosen.extra["structure_choice"] = best
    return chosen


def model_response(data: StepData, ident: IdentifiedAxis, *, u_limit: float | None = DEFAULT_U_LIMIT) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the identified model from the data's input over its fitted windows.

    The model parameters are those of ``ident``; each window's initial
    conditions and bias are re-estimated (linear least squares), as in the fit.

    Returns
    -------
    t, y_model : ndarray
        Times (s) and simulated output; windows are concatenated.
    """
    m = ident.model
    kind = "di" if m.structure is Structure.DI else ("foptd" if m.order == 1 else "soptd")
    spans = ident.extra.get("windows") or [list(ident.window)]
    u_in, saturated = _input(data, u_limit)
    held = HeldInput.bridging_gaps(data.t, u_in, data.dt)
    win = _select(data, [tuple(s) for s in spans], np.zeros_like(saturated), None if kind == "di" else _rational_dt(data))
    if kind == "di":
        model = _DoubleIntegrator(held, win)
        theta = np.array([m.L])
    else:
        model = _Rational(held, win, _rational_dt(data), m.order)
        theta = np.array([m.L, m.a0] + ([] if m.order == 1 else [float(m.a1)]))
    design = model.columns(theta)
    nuis = _linear_solve(design[:, 1:], model.y - m.b0 * design[:, 0])
    y_model = m.b0 * design[:, 0] + design[:, 1:] @ nuis
    return np.concatenate(win.t), y_model
