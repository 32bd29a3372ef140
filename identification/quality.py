"""Is a fit good enough? Judged against the noise the data carry, not against a fixed R².

A rate loop measured by a noisy gyro (SIH: 0.14 rad/s rms per sample on roll, as on a real frame
with vibration) has most of its output variance in sensor noise that no plant model can predict:
the full-band R² of a right model is then low (0.46 on SIH's roll). What identifies the plant is
the response the tests excite, at the low frequencies where the loop works. So a fit counts as
identified when the model explains that low-frequency content (the R² of the measured and the
simulated output, both low-passed by the same zero-phase filter), its gain is determined (a
narrow interval), and the residual is not structured (the fit's own warning).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from identification.data import StepData
from identification.models import IdentifiedAxis

__all__ = ["LOWBAND_HZ", "lowband_r2", "FitVerdict", "judge_fit"]

# Multirotor attitude tests live below ~2 Hz (an attitude loop of P = 4 /s, a rate-loop crossover of
# 10-15 rad/s); a gyro's noise sits up to its low-pass (PX4: 40 Hz).
LOWBAND_HZ = 2.0
_MAX_B0_HALF_WIDTH = 0.25  # the b0 interval's half-width, relative: what a design's robustness box can take


def lowband_r2(data: StepData, ident: IdentifiedAxis, *, cutoff_hz: float = LOWBAND_HZ,
               u_limit: float | None = None) -> float:
    """R² of the model's simulated output against the measurement, both low-passed at ``cutoff_hz``.

    Parameters
    ----------
    data : StepData
        The data the model was fitted to.
    ident : IdentifiedAxis
        The fit (its windows are used).
    cutoff_hz : float, optional
        Cut-off of the zero-phase 2nd-order Butterworth low-pass, Hz. Default :data:`LOWBAND_HZ`.
    u_limit : float or None, optional
        As given to the fit. Default ``None``.

    Returns
    -------
    float
        At least -1 (a diverging simulation is just a poor fit).
    """
    from scipy import signal

    from identification.fit import model_response

    dt = float(data.dt)
    if not 0 < cutoff_hz < 0.5 / dt:
        raise ValueError(f"cutoff_hz must be in (0, {0.5 / dt:g}) Hz (the Nyquist frequency), got {cutoff_hz!r}")
    with np.errstate(all="ignore"):
        t, y_model = model_response(data, ident, u_limit=u_limit)
    if not np.all(np.isfinite(y_model)):
        return -1.0
    y = np.interp(t, data.t, data.y)
    b, a = signal.butter(2, 2.0 * cutoff_hz * dt)
    pad = 3 * max(len(a), len(b))
    ssr = sst = 0.0
    for t0, t1 in ident.extra.get("windows") or [list(ident.window)]:
        sel = (t >= t0) & (t <= t1)
        if sel.sum() <= pad:
            continue
        y_low = signal.filtfilt(b, a, y[sel])
        m_low = signal.filtfilt(b, a, y_model[sel])
        ssr += float(np.sum((y_low - m_low) ** 2))
        sst += float(np.sum((y_low - y_low.mean()) ** 2))
    return max(-1.0, 1.0 - ssr / sst) if sst > 0 else -1.0


@dataclass(frozen=True)
class FitVerdict:
    """Whether a fit identifies the plant: ``ok``, the figures judged, and a one-line ``reason``."""

    ok: bool
    fit_r2: float
    lowband_r2: float
    b0_half_width: float
    reason: str


_STILL_SETPOINT = 1e-6  # rad: a set-point that moved less has not moved (a held one rounds to ~1e-16)


def _unexcited(data: StepData) -> bool:
    """An angle loop whose recorded set-point is constant and with no recorded disturbance (rate loops'
    set-points move all the time, and open-loop records have none: both are judged by the fit)."""
    if data.loop != "angle" or data.r is None or len(data.r) == 0:
        return False
    r = np.asarray(data.r, dtype=float)
    still = float(np.nanmax(r) - np.nanmin(r)) < _STILL_SETPOINT  # rounding of a held set-point
    undisturbed = data.d is None or not np.any(np.asarray(data.d, dtype=float) != 0.0)
    return still and undisturbed


def judge_fit(data: StepData, ident: IdentifiedAxis, min_r2: float, *, cutoff_hz: float = LOWBAND_HZ,
              u_limit: float | None = None) -> FitVerdict:
    """Judge ``ident`` against the noise ``data`` carry.

    Accepted when the full-band R² reaches ``min_r2``; or else when the low-band R²
    (:func:`lowband_r2`) reaches it, the 95 % interval of ``b0`` is within ±25 % of ``b0``, and
    the fit reports no structured residual. The verdict is stored in ``ident.extra`` as
    ``fit_r2_lowband`` and ``lowband_hz``.
    """
    if _unexcited(data):
        # The fit would rest on the input changes it estimated itself (a yaw held still fitted a
        # double integrator with L 0.4 s to a phantom 0.07 V step at R² 0.83).
        return FitVerdict(False, float(ident.fit_r2), float("nan"), float("nan"),
                          "nothing excited the axis: its set-point never moved and no disturbance is recorded")
    low = lowband_r2(data, ident, cutoff_hz=cutoff_hz, u_limit=u_limit)
    ident.extra["fit_r2_lowband"] = low
    ident.extra["lowband_hz"] = cutoff_hz
    b0 = float(ident.model.b0)
    half = float(ident.b0_ci[1] - ident.b0_ci[0]) / 2.0 / abs(b0) if b0 else np.inf
    structured = any(w.startswith("structured residual") for w in ident.warnings)
    full = float(ident.fit_r2)
    if full >= min_r2:
        return FitVerdict(True, full, low, half, f"fit R² {full:.3f}")
    if low >= min_r2 and half <= _MAX_B0_HALF_WIDTH and not structured:
        return FitVerdict(True, full, low, half,
                          f"judged below {cutoff_hz:g} Hz: R² {low:.3f} there (full band {full:.3f}: the rest is "
                          f"sensor noise, residual std {ident.residual_std:.3g}); b0 ±{100 * half:.0f} %")
    why = []
    if low < min_r2:
        why.append(f"R² below {cutoff_hz:g} Hz {low:.3f} (full band {full:.3f}) under {min_r2:g}")
    if half > _MAX_B0_HALF_WIDTH:
        why.append(f"b0 interval ±{100 * half:.0f} % wider than ±{100 * _MAX_B0_HALF_WIDTH:.0f} %")
    if structured:
        why.append("structured residual")
    return FitVerdict(False, full, low, half, "; ".join(why))
