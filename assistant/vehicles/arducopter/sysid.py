"""IAE_d from ArduCopter's SYSID mixer chirp: the disturbance test a real vehicle can fly.

The SYSID mode adds a chirp ``d(t)`` to the mixer input of one axis, where the rate
controller's output ``u`` goes: the plant's input is ``u + d``, a real torque input, in the
same normalized units as the ``SIM_ENGINE_MUL`` step's equivalent ``d``. From the record:

1. **The injection.** Its shape is the firmware's chirp (the ``SID_*`` values; :func:`chirp`),
   from the mode's start text (stamped with the ``ATTITUDE`` before it) plus the firmware's 1 s
   delay. The plant-equation estimate ``d_est = (ω' + a0 ω)/b0 - u(t - L)`` of the step test's
   rate plant (the equation the torque step's ``d`` comes from) against ``SID_MAGNITUDE`` checks
   the injection's size (``magnitude_ratio``, 0.98-1.00 on the SITL).
2. **The disturbance response.** ``T_d(jω) = angle/d`` from the cross and auto spectra
   (``scipy.signal.csd``/``welch``) over the sweep, where the coherence is high.
3. **Its IAE_d.** ``T_d = P/(1 + L) e^{-jωτ}`` with the firmware's controller at the gains flown
   (:func:`~assistant.ardupilot_model.ap_loop_response`) and the angle plant ``b0/(s(s + a0)) e^{-Ls}``:
   ``b0`` and the telemetry's timing shift ``τ`` (the start text's stamp, within a telemetry period)
   are fitted to the measured complex ``T_d`` (``scipy.optimize.least_squares`` on its log); ``a0``
   and ``L`` are the step's (``a0`` acts below the sweep; ``L`` and ``τ`` are one phase slope).
   Gain alone leaves ``b0`` loose (fitted with ``L``, the two traded 2x). The gyro low-pass
   (``INS_GYRO_FILTER``) is modelled rather than left in the step's ``L``
   (:func:`~assistant.ardupilot_model.with_gyro_filter`): as a pure delay it made the loop of the
   default gains ring in the model 10 % of ``b0`` above the step's, which the firmware does not. The IAE_d of a unit torque step held ``duration`` s is then
   the 400 Hz simulation of that loop (:func:`~assistant.ardupilot_model.simulate_ap`), per unit
   of output: rad·s per unit, the same index as the torque step's. A step's IAE_d is mostly
   set below the sweep (the integral's slow return), where the measurement cannot reach; the
   fitted model carries the sweep's evidence there through the known controller. For a
   well-damped loop the IAE is the integral of the error, ``1/K_i`` of the controller from the
   angle to the output whatever the plant, so the figure then equals the prediction; what the
   sweep measures is whether the loop is as damped as modelled (the fitted ``b0``, ``fit_rms``):
   a loop that rings has an IAE above that integral, and one the model cannot explain gets none.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import optimize, signal

from assistant.ardupilot_model import AtcAxis, ap_loop_response, simulate_ap, with_gyro_filter
from assistant.vehicles.arducopter.flight import SYSID_DELAY_S, SysidPlan, SysidRecord
from tuning.cascade import RatePlant
from tuning.performance import window_indices

__all__ = ["SysidError", "SysidResult", "chirp", "estimate", "iae_d_of"]

_FS = 50.0  # Hz: the telemetry rate the record is resampled to
_MIN_COHERENCE = 0.8
_MAX_FIT_RMS = 0.35  # the model must explain the response (seen 0.05-0.13 on the SITL): else no IAE_d


class SysidError(ValueError):
    """The SYSID record cannot give a disturbance response (too short, stopped early, incoherent)."""


def chirp(t: Any, plan: SysidPlan) -> np.ndarray:
    """The SYSID mode's mixer chirp at ``t`` s after the sweep began, mixer units.

    Two cycles at ``f_start_hz``, then an exponential sweep to ``f_stop_hz`` at ``t_rec``; raised-cosine
    fades in and out (ArduPilot's ``Chirp``, AP_Math; a dwell when the two frequencies are equal).
    """
    t = np.asarray(t, dtype=float)
    w0, w1 = 2 * math.pi * plan.f_start_hz, 2 * math.pi * plan.f_stop_hz
    rec, tc = plan.t_rec, 2.0 / plan.f_start_hz
    window = np.where(t <= 0, 0.0, 1.0)
    if plan.t_fade_in > 0:
        window = np.where((t > 0) & (t <= plan.t_fade_in), 0.5 - 0.5 * np.cos(math.pi * t / plan.t_fade_in), window)
    if plan.t_fade_out > 0:
        fade = (t > rec - plan.t_fade_out) & (t <= rec)
        window = np.where(fade, 0.5 - 0.5 * np.cos(math.pi * (t - (rec - plan.t_fade_out)) / plan.t_fade_out + math.pi),
                          window)
    window = np.where(t > rec, 0.0, window)
    if w0 == w1:
        phase = w0 * t
    else:
        b = math.log(w1 / w0)
        phase = np.where(t <= tc, w0 * t - w0 * tc, (w0 * (rec - tc) / b) * (np.exp(b * (t - tc) / (rec - tc)) - 1.0))
    return window * plan.magnitude * np.sin(phase)


@dataclass(frozen=True)
class SysidResult:
    """What one SYSID run measured.

    Attributes
    ----------
    IAE_d : float
        IAE of the angle after a unit torque step held ``duration_s``, rad·s per unit output.
    duration_s : float
        The step's length, s (the torque step's, to compare).
    b0, a0, L : float
        The angle plant fitted to the disturbance response (rad/s² per unit, 1/s, s).
    b0_step, L_step : float
        The step test's rate plant, for comparison.
    gyro_filter_hz : float
        The gyro low-pass modelled, Hz (0: folded into ``L``; else ``L`` excludes its delay).
    tau_s : float
        Fitted timing shift of the response against the chirp timed by the mode's start text, s.
    magnitude_ratio : float
        Amplitude of the plant-equation estimate of the injection over ``SID_MAGNITUDE``.
    band_hz : tuple of float
        Frequencies used (coherence >= 0.8), Hz.
    fit_rms : float
        RMS of the fit's complex log residual over the band (0.1 is ~10 % in gain, ~6 deg in phase).
    points : int
        Frequencies in the band.
    """

    IAE_d: float
    duration_s: float
    b0: float
    a0: float
    L: float
    b0_step: float
    L_step: float
    gyro_filter_hz: float
    tau_s: float
    magnitude_ratio: float
    band_hz: tuple[float, float]
    fit_rms: float
    points: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _uniform(rec: SysidRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(rec.t[0], rec.t[-1], 1.0 / _FS)
    return t, np.interp(t, rec.t, rec.angle), np.interp(t, rec.t, rec.rate), np.interp(t, rec.t, rec.u)


def iae_d_of(rate_plant: Mapping[str, float], g: AtcAxis, duration: float = 1.5) -> float:
    """IAE of the angle after a unit torque step at the plant input held ``duration`` s, rad·s per unit.

    Simulated at 400 Hz with a 0.02 step (the loop stays linear: the output clips at ±1), divided by it.
    """
    if not duration > 0:
        raise ValueError(f"duration must be > 0 s, got {duration}")
    dist, t_dist = 0.02, 0.05
    sim = simulate_ap(rate_plant, g, t_end=t_dist + duration, dist=dist, t_dist=t_dist, t_off=t_dist + duration)
    sel = sim["t"] >= t_dist
    return float(window_indices(sim["t"][sel], -sim["y"][sel], sim["u"][sel], t0=t_dist, scale=dist).IAE)


def estimate(rec: SysidRecord, rate_plant: Mapping[str, float], g: AtcAxis, *, duration: float = 1.5,
             gyro_filter_hz: float = 0.0) -> SysidResult:
    """The disturbance response and IAE_d of ``rec`` (see module doc).

    Parameters
    ----------
    rec : SysidRecord
        The SYSID run (telemetry at 50 Hz or so).
    rate_plant : mapping
        The step test's rate plant ``b0`` (rad/s² per unit), ``a0`` (1/s), ``L`` (s).
    g : AtcAxis
        The firmware's controller with the gains flown.
    duration : float, optional
        Length of the unit torque step whose IAE_d is given, s. Default 1.5 (the torque step's).
    gyro_filter_hz : float, optional
        The vehicle's ``INS_GYRO_FILTER``, Hz, modelled in the plant (the step's ``L`` less its delay).
        Default 0: folded into ``L``, pessimistic above the filter's cutoff.

    Raises
    ------
    SysidError
        The run was stopped early, its telemetry has gaps, no band is coherent, or the fitted model
        leaves a log residual above 0.35 rms (then the keep decision has no IAE_d from it and uses
        the step's IAE).
    """
    if rec.stopped:
        raise SysidError(f"{rec.axis}: the firmware stopped the chirp ({rec.stopped})")
    plan = rec.plan
    if rec.t.size < 10 or rec.t[-1] - rec.t_start < SYSID_DELAY_S + plan.t_rec or rec.max_gap > 0.2:
        raise SysidError(f"{rec.axis}: SYSID record too short or with gaps (max gap {rec.max_gap:.3f} s)")
    b0, a0, L_step = float(rate_plant["b0"]), float(rate_plant["a0"]), float(rate_plant["L"])
    plant_f = with_gyro_filter(rate_plant, gyro_filter_hz)
    L, f_hz = float(plant_f["L"]), float(plant_f.get("filter_hz", 0.0))
    t, angle, rate, u = _uniform(rec)
    d = chirp(t - rec.t_start - SYSID_DELAY_S, plan)
    # the plant equation's view of the injection: its amplitude checks b0 (the torque step's d comes from it)
    d_est = (np.gradient(rate, t) + a0 * rate) / b0 - np.interp(t - L_step, t, u)
    on = np.abs(d) > 0.5 * plan.magnitude
    ratio = float(np.sqrt(np.mean(d_est[on] ** 2) / np.mean(d[on] ** 2)))
    nperseg = int(_FS * 2.0 / plan.f_start_hz)  # two cycles of the lowest frequency per segment
    f, pdd = signal.welch(d, fs=_FS, nperseg=nperseg)
    _, pdy = signal.csd(d, angle - np.mean(angle), fs=_FS, nperseg=nperseg)
    _, coh = signal.coherence(d, angle, fs=_FS, nperseg=nperseg)
    sel = (f >= plan.f_start_hz) & (f <= plan.f_stop_hz) & (coh >= _MIN_COHERENCE) & (pdd > 0)
    if sel.sum() < 3:
        raise SysidError(f"{rec.axis}: fewer than 3 coherent frequencies (coherence >= {_MIN_COHERENCE:g}) in the sweep")
    w, h = 2 * math.pi * f[sel], pdy[sel] / pdd[sel]

    def model(p: np.ndarray) -> np.ndarray:  # p: log b0 scale, timing shift tau (s)
        plant = {"b0": b0 * math.exp(p[0]), "a0": a0, "L": L, "filter_hz": f_hz}
        s = 1j * w
        p_ang = RatePlant.of(plant).response(s) / s
        return p_ang / (1.0 + ap_loop_response(plant, g, w)) * np.exp(-s * p[1])

    def residual(p: np.ndarray) -> np.ndarray:  # complex log: gain and phase alike
        r = np.log(model(p) / h)
        return np.concatenate([r.real, np.angle(model(p) / h)])

    fit = optimize.least_squares(residual, x0=[0.0, 0.0], bounds=([-0.7, -0.1], [0.7, 0.1]))
    fitted = {"b0": b0 * math.exp(fit.x[0]), "a0": a0, "L": L, "filter_hz": f_hz}
    rms = float(np.sqrt(np.mean(fit.fun ** 2)))
    if rms > _MAX_FIT_RMS:
        raise SysidError(f"{rec.axis}: the cascade's model does not explain the measured disturbance response "
                         f"(fit rms {rms:.2f} > {_MAX_FIT_RMS:g}): no IAE_d from this run")
    return SysidResult(IAE_d=iae_d_of(fitted, g, duration), duration_s=float(duration), b0=fitted["b0"], a0=a0,
                       L=L, b0_step=b0, L_step=L_step, gyro_filter_hz=f_hz, tau_s=float(fit.x[1]),
                       magnitude_ratio=ratio,
                       band_hz=(float(f[sel][0]), float(f[sel][-1])), fit_rms=rms, points=int(sel.sum()))
