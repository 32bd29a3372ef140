"""The one implementation of the time-domain indices IAE, ITAE, RMSE, TV and IAE_d.

Used by the simulation (:func:`tuning.simulate.indices`), by the measured step tests
(``assistant.evaluation.measure``), and so by ``design``, ``evaluate``, ``tune`` and the
report. Definitions (docs/tuning.md, "Indices"), with ``e = r - y`` on the samples
``t_k`` of a window ``[t0, t1)`` and trapezoidal integration on the sample times:

- ``IAE  = ∫ |e| dt / |A|``
- ``ITAE = ∫ (t - t0) |e| dt / |A|``
- ``RMSE = sqrt( ∫ e² dt / (t_last - t_first) ) / |A|``
- ``TV   = Σ |u_{k+1} - u_k| / |A|``

``A`` is the step that excites the window: the set-point step (output units, rad on the rig)
for the set-point window, the disturbance step (input units, V) for the disturbance window,
where ``IAE_d`` is the IAE (rad·s/V), comparable with eq. (25) and with ``Ti/Kp``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["WindowIndices", "window_indices"]


@dataclass(frozen=True)
class WindowIndices:
    """Indices of one window, normalised by the step that excites it (see module doc).

    Attributes
    ----------
    IAE, ITAE, RMSE, TV : float
        ``nan`` when the signals are not finite (an unstable loop).
    """

    IAE: float
    ITAE: float
    RMSE: float
    TV: float


def _fin(x) -> float:
    x = float(x)
    return x if math.isfinite(x) else math.nan


def window_indices(t, e, u, *, t0: float, scale: float = 1.0) -> WindowIndices:
    """IAE, ITAE, RMSE and TV of the samples ``t, e = r - y, u`` of one window.

    Parameters
    ----------
    t : array_like
        Sample times of the window, s, increasing (at least 2 samples).
    e : array_like
        Error ``r - y`` at those times (rad on the rig).
    u : array_like
        Effort at those times (V on the rig).
    t0 : float
        Start of the window (the step time), s: the ITAE weight is ``t - t0``.
    scale : float, optional
        The exciting step ``|A|`` the indices are divided by (> 0). Default 1.

    Returns
    -------
    WindowIndices
    """
    t, e, u = (np.asarray(v, dtype=float).reshape(-1) for v in (t, e, u))
    if not (t.size == e.size == u.size) or t.size < 2:
        raise ValueError(f"t, e, u must have the same length >= 2, got {t.size}, {e.size}, {u.size}")
    a = abs(float(scale))
    if not (math.isfinite(a) and a > 0):
        raise ValueError(f"scale must be finite and non-zero, got {scale!r}")
    ae = np.abs(e)
    with np.errstate(over="ignore", invalid="ignore"):
        iae = np.trapezoid(ae, t) / a
        itae = np.trapezoid((t - t0) * ae, t) / a
        span = t[-1] - t[0]
        rmse = math.sqrt(np.trapezoid(e * e, t) / span) / a if span > 0 else math.nan
        tv = np.sum(np.abs(np.diff(u))) / a
    return WindowIndices(IAE=_fin(iae), ITAE=_fin(itae), RMSE=_fin(rmse), TV=_fin(tv))
