"""The (b0, L) box a robust design holds: intervals of ``b0`` and ``L`` with the model's other parameters held.

A box corner moves ``b0`` or ``L`` alone, the denominator at its estimate. The fit's own intervals (``b0_ci``,
``L_ci``) are marginal: the other parameters re-fitted at each value. Where they trade off with ``b0`` or ``L``
(an SOPTD's ``b0`` with ``a0``, an integrating SOPTD's with ``a1``, the delay with the lags), a corner at a marginal
bound is a plant the data exclude (on ``e^{-s}/(10 s + 1)^2``'s step test: ``L`` up to 4.3 s for 1.0 with the lags
held; ``b0`` ±57 % on ``e^{-s}/(s (s + 1))``'s), and a design held there is far slower than the data call for. The
interval of one parameter with the others held is the Fisher information's diagonal: ``z σ / |∂ŷ/∂θ|`` from the
simulated response (:func:`identification.fit.model_response`, each window's free response and bias re-estimated),
``σ`` the residual's standard deviation inflated by its autocorrelation (``n / n_eff``).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
from scipy import stats

from identification.data import StepData
from identification.models import IdentifiedAxis, Structure
from identification.uncertainty import effective_samples

__all__ = ["conditional_box", "box_b0_interval", "box_of"]


def conditional_box(data: StepData, ident: IdentifiedAxis, *, confidence: float = 0.95,
                    u_limit: float | None = None) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """``((b0_lo, b0_hi), (L_lo, L_hi))``: each parameter's interval with the others held at the fit (module doc).

    Parameters
    ----------
    data : StepData
        The record ``ident`` was fitted to.
    ident : IdentifiedAxis
        A fit of a rational structure (FOPTD, SOPTD); the double integrator's box is its own intervals.
    confidence : float, optional
        Two-sided level. Default 0.95.
    u_limit : float or None, optional
        The fit's actuator limit (V); None for none (``mavtune identify --no-u-limit``). Default None.

    Returns
    -------
    tuple or None
        None for the double integrator, or where the response does not move with a parameter.
    """
    from identification.fit import model_response

    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    m = ident.model
    if m.structure is Structure.DI:
        return None
    t, y0 = model_response(data, ident, u_limit=u_limit)
    resid = np.interp(t, data.t, data.y) - y0
    n = resid.size
    if n < 8:
        return None
    sigma = float(np.std(resid)) * math.sqrt(n / max(1.0, effective_samples(resid - resid.mean())))
    z = float(stats.norm.ppf(0.5 + confidence / 2.0))
    out = []
    for name in ("b0", "L"):
        v = float(getattr(m, name))
        h = 1e-3 * abs(v) if name == "b0" else max(1e-3 * abs(v), 0.05 * data.dt)
        lo_v = v - h if (name == "b0" or v - h >= 0.0) else v
        ys = []
        for x in (lo_v, v + h):
            ys.append(model_response(data, replace(ident, model=replace(m, **{name: x})), u_limit=u_limit)[1])
        sens = float(np.linalg.norm((ys[1] - ys[0]) / (v + h - lo_v)))
        if not (math.isfinite(sens) and sens > 0.0):
            return None
        half = z * sigma / sens
        out.append((max(0.0, v - half) if name == "L" else v - half, v + half))
    (b_lo, b_hi), L_iv = out
    if not b_lo * b_hi > 0.0:
        return None  # (the sign of the gain is open even with the rest held: no box)
    return (b_lo, b_hi), L_iv


def box_of(entry: Any) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The box an identified-axis JSON carries (``extra["box_ci"]``, from :func:`conditional_box`), or None."""
    box: Any = (entry.get("extra") or {}).get("box_ci") if isinstance(entry, dict) else None
    try:
        (b_lo, b_hi), (l_lo, l_hi) = ((float(a), float(b)) for a, b in (box["b0"], box["L"]))
    except (TypeError, KeyError, ValueError):
        return None
    if not all(math.isfinite(v) for v in (b_lo, b_hi, l_lo, l_hi)) or not b_lo * b_hi > 0.0:
        return None
    return (b_lo, b_hi), (l_lo, l_hi)


def box_b0_interval(b0: float, b0_ci: Any, extra: Any = None) -> tuple[float, float]:
    """The ``b0`` interval of a robust design's (b0, L) box: ``b0_ci``, or for an SOPTD whose static gain the data
    fix better than ``b0`` (``extra`` ``static_gain``, ``static_gain_se``, ``a1_ci``), the static gain's 95 %
    interval as a fraction of ``b0``.

    The box varies ``b0`` with ``a0`` and ``a1`` held: where ``b0`` and ``a0`` trade off (the time scale is what the
    data leave open, the fit's "poorly determined" warning), ``b0``'s own interval (often +-25 %) is the time scale's
    uncertainty, and a box corner at its end is a gain the data exclude (the static gain, to +-2 %).
    """
    lo, hi = (float(v) for v in b0_ci)
    if not isinstance(extra, dict) or "a1_ci" not in extra:
        return lo, hi
    gain, se = extra.get("static_gain"), extra.get("static_gain_se")
    if not isinstance(gain, (int, float)) or not isinstance(se, (int, float)) or gain == 0:
        return lo, hi
    rel = 1.959964 * float(se) / abs(float(gain))
    if not (math.isfinite(rel) and 0.0 < rel and 2.0 * rel * abs(b0) < hi - lo):
        return lo, hi
    return max(lo, b0 * (1.0 - rel)), min(hi, b0 * (1.0 + rel))
