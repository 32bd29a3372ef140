"""Measured performance of a step test, and the keep-or-revert decision.

Indices of the paper's Section IV computed on recorded samples by
:func:`tuning.performance.window_indices` (the one implementation; trapezoidal
integration on the sample times):

- set-point window ``[t_step, t_dist)`` (or ``[t_step, t_off)`` without a
  disturbance): ``IAE = ∫|r - y| dt / |A|``, ``ITAE = ∫(t - t_step)|r - y| dt / |A|``,
  ``RMSE = sqrt(1/T ∫(r - y)^2 dt) / |A|`` and ``TV = Σ|Δu| / |A|`` (V/rad),
  all normalised by the step ``A`` (rad) so they compare with a unit-step
  prediction; ``overshoot_pct`` and ``settling_s`` (2 % band, docs/architecture.md);
- disturbance window ``[t_dist, t_off)``: ``IAE_d = ∫|r - y| dt / |V|`` in
  rad·s/V, the disturbance part normalised by the step ``V`` (volts) as in eq. (25).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tuning.performance import window_indices

__all__ = ["Measured", "KeepCriteria", "Decision", "measure", "decide"]


@dataclass(frozen=True)
class Measured:
    """Indices of one response (see module doc for definitions and units)."""

    IAE: float
    ITAE: float
    RMSE: float
    TV: float
    IAE_d: float | None
    overshoot_pct: float
    settling_s: float | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _window(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return (t >= t0) & (t < t1)


def measure(t: Any, r: Any, y: Any, u: Any, *, t_step: float, t_off: float, amplitude: float,
            t_dist: float | None = None, volts: float = 0.0, band: float = 0.02) -> Measured:
    """Indices of a recorded (or simulated) step test.

    Parameters
    ----------
    t, r, y, u : array_like
        Time (s), set-point (rad), output (rad) and effort (V), same length.
    t_step : float
        When the set-point step of ``amplitude`` rad was applied (s).
    t_off : float
        When the step (and the disturbance) were removed (s).
    amplitude : float
        Set-point step (rad), non-zero.
    t_dist : float or None, optional
        When the disturbance step of ``volts`` was applied (s); ``None`` for
        none (then ``IAE_d`` is ``None``). Default ``None``.
    volts : float, optional
        Disturbance step (V). Default 0.
    band : float, optional
        Settling band as a fraction of ``amplitude``. Default 0.02.

    Returns
    -------
    Measured
    """
    t, r, y, u = (np.asarray(v, dtype=float).reshape(-1) for v in (t, r, y, u))
    if not (t.size == r.size == y.size == u.size):
        raise ValueError(f"t, r, y, u must have the same length, got {t.size}, {r.size}, {y.size}, {u.size}")
    if amplitude == 0 or not math.isfinite(amplitude):
        raise ValueError(f"amplitude must be finite and non-zero, got {amplitude}")
    if not t_step < t_off:
        raise ValueError(f"t_step ({t_step}) must come before t_off ({t_off})")
    if t_dist is not None and not (t_step < t_dist < t_off):
        raise ValueError(f"t_dist ({t_dist}) must lie between t_step ({t_step}) and t_off ({t_off})")
    if t_dist is not None and volts == 0:
        raise ValueError("volts must be non-zero when t_dist is given")
    a = abs(amplitude)
    sp_end = t_dist if t_dist is not None else t_off
    sel = _window(t, t_step, sp_end)
    if np.count_nonzero(sel) < 3:
        raise ValueError(f"fewer than 3 samples in the set-point window [{t_step:.3f}, {sp_end:.3f}) s")
    ts, es, ys, us = t[sel], (r - y)[sel], y[sel], u[sel]
    sp_ix = window_indices(ts, es, us, t0=t_step, scale=a)
    iae, itae, rmse, tv = sp_ix.IAE, sp_ix.ITAE, sp_ix.RMSE, sp_ix.TV
    sign = math.copysign(1.0, amplitude)
    overshoot = max(0.0, float(np.max(sign * (ys - amplitude))) / a * 100.0)
    outside = np.flatnonzero(np.abs(ys - amplitude) > band * a)
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == ys.size - 1:
        settling = None  # never settled inside the window
    else:
        settling = float(ts[outside[-1] + 1] - t_step)
    iae_d = None
    if t_dist is not None:
        seld = _window(t, t_dist, t_off)
        if np.count_nonzero(seld) < 3:
            raise ValueError(f"fewer than 3 samples in the disturbance window [{t_dist:.3f}, {t_off:.3f}) s")
        iae_d = window_indices(t[seld], (r - y)[seld], u[seld], t0=t_dist, scale=volts).IAE
    return Measured(IAE=float(iae), ITAE=float(itae), RMSE=float(rmse), TV=tv,
                    IAE_d=None if iae_d is None else float(iae_d), overshoot_pct=overshoot, settling_s=settling)


@dataclass(frozen=True)
class KeepCriteria:
    """When a re-tested design is kept.

    Parameters
    ----------
    metric : str, optional
        Index that must improve: ``IAE_d`` (default; falls back to ``IAE``
        when the vehicle has no disturbance injection) or any other field of
        :class:`Measured`.
    min_improvement : float, optional
        Relative improvement required, ``(before - after)/before``. Default 0
        (any improvement).
    max_prediction_error : float, optional
        Largest ``|after - predicted|/predicted`` of ``metric``. Default 0.25.
    """

    metric: str = "IAE_d"
    min_improvement: float = 0.0
    max_prediction_error: float = 0.25

    def __post_init__(self) -> None:
        if self.metric not in Measured.__dataclass_fields__:
            raise ValueError(f"metric must be one of {', '.join(Measured.__dataclass_fields__)}, got {self.metric!r}")
        if not 0 <= self.min_improvement < 1:
            raise ValueError(f"min_improvement must be in [0, 1), got {self.min_improvement}")
        if not self.max_prediction_error > 0:
            raise ValueError(f"max_prediction_error must be > 0, got {self.max_prediction_error}")


@dataclass(frozen=True)
class Decision:
    """``kept`` or ``reverted`` and why."""

    decision: str
    reason: str
    metric: str
    before: float | None = None
    after: float | None = None
    predicted: float | None = None

    @property
    def kept(self) -> bool:
        return self.decision == "kept"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def decide(before: Measured, after: Measured, predicted: Measured | None,
           criteria: KeepCriteria = KeepCriteria()) -> Decision:
    """Keep the new gains only if ``after`` beats ``before`` and is close to ``predicted``."""
    metric = criteria.metric
    if getattr(before, metric) is None or getattr(after, metric) is None:
        metric = "IAE"  # no disturbance injection on this vehicle
    b, a = getattr(before, metric), getattr(after, metric)
    p = getattr(predicted, metric) if predicted is not None else None
    common = dict(metric=metric, before=b, after=a, predicted=p)
    if a is None or not math.isfinite(a):
        return Decision("reverted", f"{metric} after the change is not measurable", **common)
    if b is None or not math.isfinite(b) or b <= 0:
        return Decision("reverted", f"{metric} before the change is not measurable, so no improvement is shown",
                        **common)
    if (b - a) / b <= criteria.min_improvement:
        return Decision("reverted", f"{metric} did not improve: {a:.4g} after vs {b:.4g} before", **common)
    if p is not None and math.isfinite(p) and p > 0:
        err = abs(a - p) / p
        if err > criteria.max_prediction_error:
            return Decision("reverted", f"{metric} {a:.4g} is {err:.0%} off the prediction {p:.4g} "
                                        f"(limit {criteria.max_prediction_error:.0%})", **common)
        return Decision("kept", f"{metric} {b:.4g} -> {a:.4g} ({(b - a) / b:.0%} better), "
                                f"{err:.0%} from the prediction {p:.4g}", **common)
    return Decision("kept", f"{metric} {b:.4g} -> {a:.4g} (no prediction to compare)", **common)
