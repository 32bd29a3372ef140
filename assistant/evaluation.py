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
from typing import Any, TypeGuard

import numpy as np

from tuning.performance import window_indices

__all__ = ["Measured", "KeepCriteria", "Decision", "PREFERENCES", "measure", "hold_effort_tv", "hold_noise_through",
           "decide", "ms_advice"]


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
    TV_hold: float | None = None  # effort TV per second while holding a settled set-point (V/s): the noise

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


def hold_effort_tv(t: Any, u: Any, t0: float, t1: float) -> float | None:
    """Total variation of the effort per second over ``[t0, t1)``, V/s (``None`` with < 3 samples).

    Measured while a settled set-point is held, it is the effort noise the loop makes
    out of sensor noise and quantization (what wears actuators and heats motors).
    """
    t, u = np.asarray(t, dtype=float).reshape(-1), np.asarray(u, dtype=float).reshape(-1)
    sel = _window(t, t0, t1)
    if np.count_nonzero(sel) < 3:
        return None
    ts, us = t[sel], u[sel]
    span = float(ts[-1] - ts[0])
    tv = window_indices(ts, np.zeros_like(ts), us, t0=float(ts[0]), scale=1.0).TV  # the one TV
    return float(tv) / span if span > 0 else None


def hold_noise_through(t: Any, u: Any, t0: float, t1: float, ratio: Any) -> float | None:
    """The hold's effort noise (TV per second, V/s) a new controller would make of the noise of ``[t0, t1)``.

    The effort recorded while a settled set-point is held is the sensor noise through the old
    loop's ``C S``; through the new loop it is that effort filtered by ``ratio(omega)`` =
    ``C_new S_new / (C_old S_old)`` (rad/s -> complex): applied bin by bin to the FFT of the
    detrended effort, the trend kept, then measured as :func:`hold_effort_tv` measures it.
    ``None`` with fewer than 8 samples.
    """
    from scipy.signal import detrend

    t, u = np.asarray(t, dtype=float).reshape(-1), np.asarray(u, dtype=float).reshape(-1)
    sel = _window(t, t0, t1)
    if np.count_nonzero(sel) < 8:
        return None
    ts, us = t[sel], u[sel]
    dt = float(np.median(np.diff(ts)))
    wiggle = detrend(us, type="linear")
    spectrum = np.fft.rfft(wiggle)
    w = 2.0 * math.pi * np.fft.rfftfreq(len(wiggle), dt)
    h = np.ones(len(w), dtype=complex)
    h[1:] = np.asarray(ratio(w[1:]), dtype=complex)
    predicted = (us - wiggle) + np.fft.irfft(spectrum * h, len(wiggle))
    return hold_effort_tv(ts, predicted, float(ts[0]), float(ts[-1]) + 0.5 * dt)


#: ``--prefer``: what the keep decision must see improve, and what it may trade.
PREFERENCES = ("balanced", "disturbance", "tracking")


@dataclass(frozen=True)
class KeepCriteria:
    """When a re-tested design is kept: the whole loop, not one index.

    ``prefer="balanced"`` (default) keeps an axis only if disturbance rejection
    (``metric``, IAE_d) improved by more than ``min_improvement``, lies within
    ``max_prediction_error`` of the prediction, AND set-point tracking and effort noise
    are not worse beyond the tolerances: tracking holds if the set-point ``IAE`` grew by
    at most ``iae_tolerance`` (relative) or if the overshoot grew by at most
    ``overshoot_tolerance_pct`` points and the settling time is within
    ``settling_tolerance`` (relative) of the reference model's (the prediction's); the
    effort noise ``TV_hold`` is judged against its own prediction (the noise of the hold
    before through the design's ``C S``, :func:`hold_noise_through`): at most
    ``1 + tv_hold_tolerance`` times it, and within the user's noise cap (the measured
    ratio times the design's noise gain at most the cap, same tolerance). Without a
    prediction it may grow by at most the factor ``tv_hold_max_ratio`` of before.
    ``prefer="disturbance"`` trades tracking and effort for disturbance rejection (they
    are reported, not required); ``prefer="tracking"`` requires the set-point IAE to
    improve and IAE_d, effort noise not worse beyond the same tolerances.

    Parameters
    ----------
    metric : str, optional
        Disturbance index: ``IAE_d`` (default; falls back to ``IAE`` when the
        vehicle has no disturbance injection) or another field of :class:`Measured`.
    min_improvement : float, optional
        Relative improvement of the preferred index required. Default 0.
    max_prediction_error : float, optional
        Largest ``|after - predicted|/predicted`` of ``metric``. Default 0.25.
    prefer : str, optional
        ``balanced`` (default), ``disturbance`` or ``tracking``.
    iae_tolerance : float, optional
        Set-point IAE may grow by this fraction. Default 0.25.
    overshoot_tolerance_pct : float, optional
        Overshoot may grow by this many percentage points. Default 5.
    settling_tolerance : float, optional
        Settling time within this fraction above the reference model's. Default 0.25.
    tv_hold_max_ratio : float, optional
        Without a prediction of the hold's noise: it may grow by this factor. Default 4.
    tv_hold_tolerance : float, optional
        The hold's noise may exceed its prediction by this fraction (a noise figure of a
        few seconds of data scatters by tens of percent). Default 0.5.
    """

    metric: str = "IAE_d"
    min_improvement: float = 0.0
    max_prediction_error: float = 0.25
    prefer: str = "balanced"
    iae_tolerance: float = 0.25
    overshoot_tolerance_pct: float = 5.0
    settling_tolerance: float = 0.25
    tv_hold_max_ratio: float = 4.0
    tv_hold_tolerance: float = 0.5

    def __post_init__(self) -> None:
        if self.metric not in Measured.__dataclass_fields__:
            raise ValueError(f"metric must be one of {', '.join(Measured.__dataclass_fields__)}, got {self.metric!r}")
        if not 0 <= self.min_improvement < 1:
            raise ValueError(f"min_improvement must be in [0, 1), got {self.min_improvement}")
        if not self.max_prediction_error > 0:
            raise ValueError(f"max_prediction_error must be > 0, got {self.max_prediction_error}")
        if self.prefer not in PREFERENCES:
            raise ValueError(f"prefer must be one of {', '.join(PREFERENCES)}, got {self.prefer!r}")
        for name in ("iae_tolerance", "overshoot_tolerance_pct", "settling_tolerance", "tv_hold_tolerance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.tv_hold_max_ratio) and self.tv_hold_max_ratio >= 1):
            raise ValueError(f"tv_hold_max_ratio must be a finite factor >= 1, got {self.tv_hold_max_ratio}")


@dataclass(frozen=True)
class Decision:
    """``kept`` or ``reverted`` and why, with the indices it weighed (before, after, predicted)."""

    decision: str
    reason: str
    metric: str
    before: float | None = None
    after: float | None = None
    predicted: float | None = None
    checks: dict[str, Any] | None = None  # per criterion: before, after, limit, ok

    @property
    def kept(self) -> bool:
        return self.decision == "kept"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _ok(v: Any) -> TypeGuard[float]:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def _tracking(before: Measured, after: Measured, predicted: Measured | None, c: KeepCriteria) -> tuple[bool, dict]:
    """Set-point tracking not worse beyond the tolerances (IAE, or overshoot + settling against the reference)."""
    iae_limit = before.IAE * (1 + c.iae_tolerance) if _ok(before.IAE) else None
    iae_ok = iae_limit is not None and _ok(after.IAE) and after.IAE <= iae_limit
    os_limit = before.overshoot_pct + c.overshoot_tolerance_pct if _ok(before.overshoot_pct) else -math.inf
    ref_settling = predicted.settling_s if predicted is not None and _ok(predicted.settling_s) else before.settling_s
    settle_limit = None if not _ok(ref_settling) else ref_settling * (1 + c.settling_tolerance)
    shape_ok = (_ok(after.overshoot_pct) and after.overshoot_pct <= os_limit and settle_limit is not None and _ok(after.settling_s)
                and after.settling_s <= settle_limit)
    return iae_ok or shape_ok, {
        "IAE": {"before": before.IAE, "after": after.IAE, "limit": iae_limit, "ok": iae_ok},
        "overshoot_pct": {"before": before.overshoot_pct, "after": after.overshoot_pct, "limit": os_limit},
        "settling_s": {"before": before.settling_s, "after": after.settling_s, "reference": ref_settling,
                       "limit": settle_limit, "ok": shape_ok}}


def _effort(before: Measured, after: Measured, predicted: Measured | None, c: KeepCriteria,
            noise: tuple[float, float] | None) -> tuple[bool, dict]:
    """The hold's noise against its prediction and the noise cap (or, unpredicted, against a multiple of before)."""
    p = predicted.TV_hold if predicted is not None else None
    if not _ok(after.TV_hold) or not (_ok(p) and p > 0 or _ok(before.TV_hold)):
        return True, {"TV_hold": {"before": before.TV_hold, "after": after.TV_hold, "predicted": p, "limit": None,
                                  "ok": True, "note": "not measured"}}
    if not (_ok(p) and p > 0):
        assert before.TV_hold is not None  # checked above: measured when there is no prediction
        limit = before.TV_hold * c.tv_hold_max_ratio
        ok = after.TV_hold <= limit
        return ok, {"TV_hold": {"before": before.TV_hold, "after": after.TV_hold, "predicted": None, "limit": limit,
                                "ok": ok, "basis": f"x{c.tv_hold_max_ratio:g} of before (no prediction)"}}
    limit = p * (1 + c.tv_hold_tolerance)
    basis = f"prediction +{c.tv_hold_tolerance:.0%}"
    row: dict[str, Any] = {"before": before.TV_hold, "after": after.TV_hold, "predicted": p}
    if noise is not None and _ok(noise[0]) and _ok(noise[1]) and noise[0] > 0:
        # The measured/predicted ratio scales the design's noise gain: that must stay within the user's cap.
        design_V, cap_V = noise
        row.update(noise_V_design=design_V, noise_max_V=cap_V, noise_V_measured=design_V * after.TV_hold / p)
        cap_limit = p * cap_V / design_V * (1 + c.tv_hold_tolerance)
        if cap_limit < limit:
            limit, basis = cap_limit, f"noise cap {cap_V:.3g} V per sensor step +{c.tv_hold_tolerance:.0%}"
    ok = after.TV_hold <= limit
    row.update(limit=limit, ok=ok, basis=basis)
    return ok, {"TV_hold": row}


def decide(before: Measured, after: Measured, predicted: Measured | None,
           criteria: KeepCriteria = KeepCriteria(), *, noise: tuple[float, float] | None = None) -> Decision:
    """Keep the new gains only if the whole loop is better as ``criteria.prefer`` asks (see :class:`KeepCriteria`).

    ``noise``: ``(design's noise gain x sensor step, the user's cap)``, V per sensor step, to judge the
    hold's measured noise against the cap as well as against ``predicted.TV_hold``.
    """
    metric = criteria.metric
    if getattr(before, metric) is None or getattr(after, metric) is None:
        metric = "IAE"  # no disturbance injection on this vehicle
    b, a = getattr(before, metric), getattr(after, metric)
    p = getattr(predicted, metric) if predicted is not None else None
    track_ok, checks = _tracking(before, after, predicted, criteria)
    effort_ok, effort = _effort(before, after, predicted, criteria, noise)
    checks.update(effort)
    common = dict(metric=metric, before=b, after=a, predicted=p, checks=checks)

    def reverted(why: str) -> Decision:
        return Decision("reverted", why, **common)

    if not _ok(a):
        return reverted(f"{metric} after the change is not measurable")
    if not _ok(b) or b <= 0:
        return reverted(f"{metric} before the change is not measurable, so no improvement is shown")
    gain = (b - a) / b
    checks[metric] = {"before": b, "after": a, "predicted": p, "improvement": gain}
    if criteria.prefer == "tracking":
        if not (_ok(before.IAE) and _ok(after.IAE) and before.IAE > 0
                and (before.IAE - after.IAE) / before.IAE > criteria.min_improvement):
            return reverted(f"set-point IAE did not improve: {after.IAE:.4g} after vs {before.IAE:.4g} before "
                            f"(--prefer tracking)")
        if a > b * (1 + criteria.iae_tolerance):
            return reverted(f"{metric} worse beyond {criteria.iae_tolerance:.0%}: {a:.4g} after vs {b:.4g} before")
    elif gain <= criteria.min_improvement:
        return reverted(f"{metric} did not improve: {a:.4g} after vs {b:.4g} before")
    err = None
    if _ok(p) and p > 0:
        err = abs(a - p) / p
        if err > criteria.max_prediction_error:
            return reverted(f"{metric} {a:.4g} is {err:.0%} off the prediction {p:.4g} "
                            f"(limit {criteria.max_prediction_error:.0%})")
    if criteria.prefer != "disturbance":
        if not track_ok:
            return reverted(f"set-point tracking worse: IAE {before.IAE:.4g} -> {after.IAE:.4g} "
                            f"(limit +{criteria.iae_tolerance:.0%}), overshoot {before.overshoot_pct:.1f} -> "
                            f"{after.overshoot_pct:.1f} %, settling {_s(before.settling_s)} -> {_s(after.settling_s)} "
                            f"(reference {_s(checks['settling_s']['reference'])}); --prefer disturbance trades it")
        if not effort_ok:
            e = checks["TV_hold"]
            return reverted(f"effort noise beyond its limit: TV during the hold {before.TV_hold:.4g} -> "
                            f"{after.TV_hold:.4g} V/s (predicted {_s(e.get('predicted'))}, limit {e['limit']:.4g}: "
                            f"{e['basis']}); --prefer disturbance trades it")
    pred = "no prediction to compare" if err is None else \
        f"{err:.0%} from the prediction {p:.4g} (limit {criteria.max_prediction_error:.0%})"
    traded = "" if criteria.prefer != "disturbance" or (track_ok and effort_ok) else \
        " (tracking/effort traded: --prefer disturbance)"
    unit = _UNITS.get(metric, "")
    return Decision("kept", f"{metric} {b:.4g} -> {a:.4g}{unit} ({gain:.0%} better), {pred}; "
                            f"{_tracking_words(checks, criteria)}, {_effort_words(checks, criteria)}{traded}", **common)


_UNITS = {"IAE_d": " rad·s/V", "IAE": " rad·s"}


def _tracking_words(checks: dict, c: KeepCriteria) -> str:
    """The set-point check of a kept axis with the tolerance it applied (the IAE's, or the shape's when IAE grew more)."""
    iae = checks["IAE"]
    if not (_ok(iae["before"]) and _ok(iae["after"])):
        return "set-point IAE not measured"
    words = f"set-point IAE {iae['before']:.4g} -> {iae['after']:.4g} rad·s"
    if "ok" not in iae:  # the set-point IAE is the decision's metric itself (no disturbance injection)
        return words
    if iae["before"] > 0:
        words += f" ({iae['after'] / iae['before'] - 1:+.0%}"
        words += f", within +{c.iae_tolerance:.0%})" if iae["ok"] else f", beyond +{c.iae_tolerance:.0%})"
    if not iae["ok"]:
        o, t = checks["overshoot_pct"], checks["settling_s"]
        verdict = "within" if t["ok"] else "beyond"
        words += (f", shape {verdict} tolerance: overshoot {_s(o['before'])} -> {_s(o['after'])} % "
                  f"(limit +{c.overshoot_tolerance_pct:g} points), settling {_s(t['after'])} s "
                  f"(limit {_s(t['limit'])} s: the reference's {_s(t['reference'])} s +{c.settling_tolerance:.0%})")
    return words


def _effort_words(checks: dict, c: KeepCriteria) -> str:
    tv = checks["TV_hold"]
    if tv.get("limit") is None:
        return "effort TV_hold not measured"
    ratio = f"x{tv['after'] / tv['before']:.2g}" if tv["before"] > 0 else ""
    verdict = "within" if tv["ok"] else "beyond"
    if not _ok(tv.get("predicted")):  # judged against the old loop's noise
        return f"effort TV_hold {_s(tv['before'])} -> {_s(tv['after'])} V/s ({ratio + ', ' if ratio else ''}{verdict} x{c.tv_hold_max_ratio:g})"
    return (f"effort TV_hold {_s(tv['before'])} -> {_s(tv['after'])} V/s ({ratio + '; ' if ratio else ''}predicted "
            f"{_s(tv['predicted'])} V/s, {verdict} its limit {tv['limit']:.4g} V/s: {tv['basis']})")

def _s(v: Any) -> str:
    return "-" if not _ok(v) else f"{v:.3g}"


MS_ADVICE_CAP = 2.0  # the highest --ms-max the advice suggests (the paper's own designs run at Ms 2.25-2.35)


def ms_advice(current_ms: float, ms_max: float) -> str:
    """Why a design at ``ms_max`` cannot beat current gains of robustness ``current_ms``, and what would.

    Used when the design predicts no improvement. Ms is printed with as many digits as it
    takes to show it above the bound; the suggested ``--ms-max`` is the current gains' Ms
    rounded *up* to 0.01 (so never the bound already in force), at most
    :data:`MS_ADVICE_CAP`. Empty when the current gains are not less robust than the bound.
    """
    if not (math.isfinite(current_ms) and math.isfinite(ms_max)) or current_ms <= ms_max:
        return ""
    digits = next((d for d in range(3, 8) if float(f"{current_ms:.{d}g}") > ms_max), 8)
    shown = f"{current_ms:.{digits}g}"
    head = f"the current gains have Ms {shown}, above the {ms_max:g} the design keeps"
    match = math.ceil(current_ms * 100 - 1e-9) / 100
    if match <= MS_ADVICE_CAP:
        return f"{head} (--ms-max {match:g} designs at that robustness)"
    if ms_max < MS_ADVICE_CAP:
        return f"{head} (--ms-max {MS_ADVICE_CAP:g} designs closer to it; Ms {shown} itself is beyond the advised {MS_ADVICE_CAP:g})"
    return f"{head} (Ms {shown} is beyond the advised {MS_ADVICE_CAP:g}: --ms-max {match:g} would match it)"
