"""What a fitted structure leaves out: an unmodelled-lag bound from a richer fit.

The reference is the fitted model with one or two more (equal) lags, ``G_ref = k G(s) e^{-(L' - L)s} / (tau s + 1)^m``,
``m`` in {1, 2} (the better fit; a higher-order tail has more phase than one lag gives), its gain, delay and lag
fitted by output error (the model simulated from the recorded input, each window's free response,
input bias and the fit's unrecorded steps re-estimated, as ``model_response`` does). The gap between the two is
reported as the smallest ``tau_u`` whose lag weight covers it over the band a PID's crossover can reach::

    |G_ref(jw) / (k G(jw)) - 1| <= |tau_u jw / (tau_u jw + 1)|   for 0 < w <= w_max

(``k``, the static gain ratio, is reported apart: a lag weight is 0 at w = 0), ``w_max`` the frequency where the
model's phase lag beyond its integrators reaches 180 deg. So ``k G(s)/(tau_u s + 1)``'s multiplicative disk
holds the richer fit: a design that keeps its robustness for every plant ``G (1 + W Delta)``, ``|Delta| <= 1``,
``W = tau_u s/(tau_u s + 1)``, keeps it on the process too.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from scipy import optimize, signal

from identification.models import PlantModel
from identification.response import HeldInput, discretize, filter_first_integral, free_responses
from identification.uncertainty import effective_samples

__all__ = ["unmodelled_lag"]

_TAUS = 4  # lags tried per order (log-spaced), each with its delay searched: the cost of the bound (30-60 % of a fit)


class _OutputError:
    """Sum of squares of ``b0/den(s) e^{-Ls}`` simulated from the input on each window's uniform grid, the
    window's free response, input bias and steps projected out (``b0`` shared)."""

    def __init__(self, held: HeldInput, spans: Sequence[tuple[float, float]], t: np.ndarray, y: np.ndarray, dt: float,
                 steps: Sequence[float]) -> None:
        self.held, self.dt = held, dt
        self.grids, self.ys, self.steps = [], [], []
        for t0, t1 in spans:
            tg = t0 + dt * np.arange(int(np.floor((t1 - t0) / dt + 1e-9)) + 1)
            if tg.size < 8:
                continue
            self.grids.append(tg)
            self.ys.append(np.interp(tg, t, y))
            self.steps.append([ts for ts in steps if t0 < ts < t1])
        self.n = int(sum(g.size for g in self.grids))

    def prepare(self, den: np.ndarray):
        sg = discretize(den, self.dt)
        qs = []
        for tg, st in zip(self.grids, self.steps):
            cols = [free_responses(sg, tg.size), filter_first_integral(sg, tg - tg[0])[:, None]]
            cols += [filter_first_integral(sg, np.maximum(tg - ts, 0.0))[:, None] for ts in st]
            x = np.column_stack(cols)
            scale = np.linalg.norm(x, axis=0)
            scale[scale == 0.0] = 1.0
            q, r = np.linalg.qr(x / scale)
            qs.append(q[:, np.abs(np.diag(r)) > 1e-10 * max(1.0, float(np.abs(np.diag(r)).max()))])
        return sg, qs

    def residual(self, prepared, L: float, zero: float = 0.0) -> tuple[float, np.ndarray, float]:
        """``(ssr, residual, b0)`` at delay ``L``; ``zero`` ``beta`` (s): the numerator ``1 - beta s`` (an inverse
        response), its forced response ``x - beta x'``."""
        sg, qs = prepared
        xs, ys = [], []
        for tg, y, q in zip(self.grids, self.ys, qs):
            f = filter_first_integral(sg, self.held.first(tg - L))
            if zero:
                f = f - zero * np.gradient(f, self.dt)
            xs.append(f - q @ (q.T @ f))
            ys.append(y - q @ (q.T @ y))
        x, yv = np.concatenate(xs), np.concatenate(ys)
        xx = float(x @ x)
        b0 = float(x @ yv) / xx if xx > 1e-300 else 0.0
        r = yv - b0 * x
        return float(r @ r), r, b0

    def best_delay(self, prepared, lo: float, hi: float) -> tuple[float, float, np.ndarray, float]:
        """``(L, ssr, residual, b0)`` with ``L`` searched in ``[lo, hi]``."""
        if hi - lo <= 1e-9:
            ssr, r, b0 = self.residual(prepared, lo)
            return lo, ssr, r, b0
        with np.errstate(all="ignore"):
            res = optimize.minimize_scalar(lambda L: self.residual(prepared, float(L))[0], bounds=(lo, hi),
                                           method="bounded", options={"xatol": self.dt / 4.0})
        L = float(res.x)
        ssr, r, b0 = self.residual(prepared, L)
        return L, ssr, r, b0


def _band(model: PlantModel, dt: float, t_scale: float) -> np.ndarray:
    """Frequencies (rad/s) from ``w_max/1000`` up to ``w_max``: where the model's phase lag beyond its integrators
    reaches 180 deg (a PID's crossover lies below), at most half the Nyquist frequency."""
    w = np.geomspace(1e-3 / t_scale, min(1e3 / t_scale, math.pi / (2.0 * dt)), 400)
    _, h = signal.freqs(model.num, model.den, worN=w)
    integrators = len(model.den) - len(np.trim_zeros(np.asarray(model.den, dtype=float), "b"))
    excess = np.unwrap(np.angle(h)) + integrators * math.pi / 2.0 - w * model.L
    over = np.flatnonzero(excess <= -math.pi)
    w_max = float(w[over[0]]) if over.size else float(w[-1])
    return np.geomspace(w_max / 1000.0, w_max, 200)


def unmodelled_lag(held: HeldInput, spans: Sequence[tuple[float, float]], t: np.ndarray, y: np.ndarray, dt: float,
                   model: PlantModel, steps: Sequence[float], delay_bounds: tuple[float, float], *,
                   zero: bool = False) -> dict[str, Any]:
    """The ``unmodelled`` field of an identified axis: the lag bound of the richer fit.

    Parameters
    ----------
    held : HeldInput
        The plant input the fit used.
    spans : sequence of (float, float)
        The fitted windows, s.
    t, y : ndarray
        The data's times (s) and output.
    dt : float
        Sample interval, s.
    model : PlantModel
        The fitted model.
    steps : sequence of float
        Times (s) of the fit's unrecorded input steps.
    delay_bounds : (float, float)
        The fit's delay search range, s.
    zero : bool, optional
        Also try the richer fit with a right-half-plane zero, ``k G (1 - beta s) e^{-(L' - L)s}/(tau s + 1)``
        (an inverse response, which no lag holds), kept where it is the better by BIC (two parameters more than the
        model). Default False (the phantom-step check's richer fit: lags only).

    Returns
    -------
    dict
        ``weight`` (``[[tau_u, 0], [tau_u, 1]]``: ``W(s) = tau_u s/(tau_u s + 1)`` as ``tuning.Unmodelled``'s
        ``(num, den)``, when the richer fit is significant and a lag bounds the gap; else ``None``), ``lag_s``
        (``None``: the weight holds the bound), ``source`` ("identification"), ``kind`` ("lag"), ``tau`` (s, the
        bound ``tau_u``; 0 when no lag fits better than none, ``None`` when no lag covers the gap in the band),
        ``gain_ratio`` (``k``), ``band`` ([w_min, w_max] rad/s), ``max_rel_error`` (the largest
        ``|G_ref/(k G) - 1|`` in the band), ``significant`` (the richer fit is better by BIC, with its residual's
        effective sample size), and the reference: ``reference_lag`` (s, its ``tau``), ``reference_lags``
        (``m``), ``reference_L`` (s), ``ssr_ratio`` (its sum of squares over the model's, both by output error);
        ``gain_max`` with the weight ``max(1, k)``, the bound of ``|G_ref/G|`` (its lags only attenuate), else None;
        ``phase_lag_max`` with the weight the most phase lag of ``G_ref`` beyond ``G`` over all frequencies (rad; None
        without the weight, when the richer fit's delay is the longer or from 1.5 rad); ``reference_zero`` (s, the
        reference's ``beta``; 0 without a zero: with one there is no weight, only the reference, a lag weight's lens
        does not hold an inverse response).
    """
    oe = _OutputError(held, spans, t, y, dt, steps)
    den = np.asarray(model.den, dtype=float)
    a = model.a
    t_sum = (a[1] / a[0] if model.order == 2 else 1.0 / a[0]) if a[0] > 0 else 0.0
    t_scale = max(model.L + t_sum, 10.0 * dt)
    lo, hi = delay_bounds
    base = oe.prepare(den)
    L0 = model.L  # the model as fitted, simulated
    ssr0, r0, _ = oe.residual(base, L0)
    best = (ssr0, 0.0, 1, L0, r0)

    def fit_lag(tau: float, m: int, search: bool = False):
        """``(L, ssr, residual)`` of the model with ``m`` lags ``tau``: the delay shortened by the lags' sum (what
        they add at low frequency), or searched around it."""
        prep = oe.prepare(np.polymul(den, np.poly(np.full(m, -1.0 / tau)) * tau**m))
        if search:
            return oe.best_delay(prep, max(lo, model.L - 2.0 * m * tau - dt), min(max(hi, lo), model.L + dt))[:3]
        L = max(lo, model.L - m * tau)
        return (L,) + oe.residual(prep, L)[:2]

    for m in (1, 2):  # one lag more, or two equal ones (a higher-order tail: one lag underestimates its phase)
        if m == 2 and best[1] == 0.0:
            break  # no lag helped: two will not
        for tau in np.geomspace(dt, 2.0 * t_scale / m, _TAUS):
            L, ssr, r = fit_lag(float(tau), m)
            if ssr < best[0]:
                best = (ssr, float(tau), m, L, r)
    ssr, tau, m, L_ref, resid = best
    if tau > 0:  # refine the lag around the best of the grid, then its delay
        step = (2.0 * t_scale / dt) ** (1.0 / (_TAUS - 1))
        res = optimize.minimize_scalar(lambda x: fit_lag(math.exp(x), m)[1], bounds=(math.log(tau / step), math.log(tau * step)),
                                       method="bounded", options={"xatol": 0.25})
        if res.fun < ssr:
            tau = math.exp(float(res.x))
        L_s, ssr_s, r_s = fit_lag(tau, m, search=True)
        if ssr_s <= ssr or res.fun < ssr:
            L_ref, ssr, resid = L_s, ssr_s, r_s
    n_eff = effective_samples(resid) if resid.size > 8 else 1.0
    # one more parameter (the lag): BIC's price
    significant = bool(tau > 0 and n_eff * math.log(max(ssr0, 1e-300) / max(ssr, 1e-300)) > math.log(max(n_eff, 2.0)))
    beta = 0.0
    if zero:
        z = _fit_zero(oe, den, model.L, t_scale, dt, lo)
        if z is not None:
            beta_z, tau_z, L_z, ssr_z, r_z = z
            n_z = effective_samples(r_z) if r_z.size > 8 else 1.0
            # two parameters more than the model (the zero and its lag), one more than the lag alone
            gain_z = n_z * math.log(max(ssr0, 1e-300) / max(ssr_z, 1e-300)) - 2.0 * math.log(max(n_z, 2.0))
            gain_l = (n_eff * math.log(max(ssr0, 1e-300) / max(ssr, 1e-300)) - math.log(max(n_eff, 2.0))) if tau > 0 else 0.0
            # and only where the data show the inverse response itself: the zero's undershoot, beyond 3 sigma of the
            # misfit (on a lag-only process a zero only stands in for a delay: 1 - beta s ~ e^{-beta s})
            if gain_z > 0.0 and gain_z > gain_l and _undershoot_seen(oe, den, tau_z, beta_z, r_z):
                beta, tau, m, L_ref, ssr, resid, significant = beta_z, tau_z, 1, L_z, ssr_z, r_z, True
    w = _band(model, dt, t_scale)
    # lag_s / weight: the bound in tuning.Unmodelled's terms (what `mavtune design --model-file` reads)
    out: dict[str, Any] = {"lag_s": None, "weight": None, "gain_max": None, "phase_lag_max": None, "source": "identification",
                           "kind": "lag", "tau": 0.0, "gain_ratio": 1.0, "band": [float(w[0]), float(w[-1])],
                           "max_rel_error": 0.0, "significant": significant, "reference_lag": tau,
                           "reference_lags": m, "reference_L": L_ref, "ssr_ratio": float(ssr / ssr0) if ssr0 > 0 else 1.0,
                           "reference_zero": beta}
    if tau <= 0.0:  # no lag fits better than none
        return out
    if beta > 0.0:
        # the reference with its zero: k from its b0; no lag weight (|1 - beta jw| grows: no lens of lags holds it)
        k = float(oe.residual(oe.prepare(np.polymul(den, [tau, 1.0])), L_ref, beta)[2] / model.b0)
        w_r = 1j * w
        delta = np.abs((1.0 - beta * w_r) * np.exp(-w_r * (L_ref - model.L)) / (tau * w_r + 1.0) - 1.0)
        out.update(tau=None, gain_ratio=k, max_rel_error=float(delta.max()))
        return out
    s = 1j * w
    ratio = np.exp(-s * (L_ref - model.L)) / (tau * s + 1.0) ** m  # G_ref / (k G), k = G_ref(0)/G(0)
    # the reference's static gain over the model's (same denominator but the lag: the ratio of the b0)
    k = float(oe.residual(oe.prepare(np.polymul(den, np.poly(np.full(m, -1.0 / tau)) * tau**m)), L_ref)[2] / model.b0)
    delta = np.abs(ratio - 1.0)
    need = np.where(delta < 1.0, delta / (w * np.sqrt(np.maximum(1.0 - delta**2, 1e-300))), np.inf)
    tau_u = float(np.max(need))
    out.update(tau=tau_u if math.isfinite(tau_u) else None, gain_ratio=k, max_rel_error=float(delta.max()))
    if significant and math.isfinite(tau_u) and tau_u > 0.0:
        # the multiplicative weight W = tau_u s/(tau_u s + 1) itself: it covers the gap (a lag_s corner would be
        # one plant of its set, model/(tau_u s + 1), whose gap to the model is |W| exactly)
        out["weight"] = [[tau_u, 0.0], [tau_u, 1.0]]
        # |G_ref/G| = k/|tau jw + 1|^m <= k: the lags only attenuate (tuning.Unmodelled's lens, not the whole disk)
        out["gain_max"] = max(1.0, k)
        # and arg(G_ref/G) = (L - L_ref) w - m atan(tau w) >= -phase_lag_max at every frequency (none when the
        # richer fit's delay is the longer: its lag then grows without bound)
        if L_ref <= model.L + 1e-12:
            w_all = np.geomspace(float(w[0]), float(w[-1]) * 1e3, 2000)
            lag = max(0.0, -float(np.min((model.L - L_ref) * w_all - m * np.arctan(tau * w_all))))
            out["phase_lag_max"] = lag if lag < 1.5 else None
    return out


def _fit_zero(oe: _OutputError, den: np.ndarray, L0: float, t_scale: float, dt: float, lo: float):
    """The model times ``(1 - beta s)/(tau s + 1)`` with its delay shortened by ``beta + tau`` (what the zero and the
    lag add at low frequency), fitted by output error from a grid of ``(beta, tau)``: ``(beta, tau, L, ssr,
    residual)``, or None where no point keeps a delay >= ``lo`` and a positive gain."""
    best = None

    def at(lb: float, lt: float):
        b, tau = math.exp(lb), math.exp(lt)
        L = L0 - b - tau
        if L < lo:
            return None
        ssr, r, b0 = oe.residual(oe.prepare(np.polymul(den, [tau, 1.0])), L, b)
        return None if b0 <= 0.0 else (ssr, r, L)

    grid = np.log(np.geomspace(max(dt, 0.02 * t_scale), 0.6 * max(L0, dt), 5))
    for lb in grid:
        for lt in grid:
            got = at(float(lb), float(lt))
            if got is not None and (best is None or got[0] < best[0]):
                best = (got[0], float(lb), float(lt), got[2], got[1])
    if best is None:
        return None
    with np.errstate(all="ignore"):
        res = optimize.minimize(lambda x: (at(float(x[0]), float(x[1])) or (np.inf,))[0], [best[1], best[2]],
                                method="Nelder-Mead", options={"xatol": 0.02, "fatol": 1e-9 * best[0], "maxiter": 80})
    if res.success or res.fun < best[0]:
        got = at(float(res.x[0]), float(res.x[1]))
        if got is not None and got[0] < best[0]:
            best = (got[0], float(res.x[0]), float(res.x[1]), got[2], got[1])
    ssr, lb, lt, L, r = best
    return math.exp(lb), math.exp(lt), L, ssr, r


def _undershoot_seen(oe: _OutputError, den: np.ndarray, tau: float, beta: float, resid: np.ndarray) -> bool:
    """Whether the richer fit's inverse response (its unit step response's undershoot, times the record's output
    range) exceeds three standard deviations of its misfit: what the data show, not what a zero can fit."""
    t_end = 20.0 * max(beta, tau, sum(abs(1.0 / r) for r in np.roots(den) if abs(r) > 1e-9) or 1.0)
    _, y = signal.step((np.polymul([1.0], [-beta, 1.0]), np.polymul(den, [tau, 1.0])),
                       T=np.linspace(0.0, t_end, 2000))
    final = float(y[-1])
    if final == 0.0 or not np.isfinite(final):
        return False
    dip = max(0.0, -float(np.min(y)) / abs(final) if final > 0 else float(np.max(y)) / abs(final))
    span = max(float(np.ptp(g)) for g in oe.ys) if oe.ys else 0.0
    return dip * span > 3.0 * float(np.std(resid))
