"""ArduCopter's attitude controller: its ``ATC_*`` parameters, ranges, and the cascade form they set.

The numerics (frequency responses, margins, the 400 Hz simulation, the mapping of a design)
are :mod:`tuning.cascade`'s, with the form :data:`tuning.cascade.ARDUPILOT`; this module
converts ``ATC_*`` values to and from :class:`AtcAxis` and :class:`AtcAxis` to
:class:`tuning.cascade.CascadeGains`, and keeps the names the rest of mavtune calls.

What the firmware runs per roll/pitch axis (AC_AttitudeControl + AC_PID, 400 Hz main loop)::

    command --ATC_INPUT_TC shaping--> angle target θt, rate feed-forward θ̇t  (ATC_RATE_FF_ENAB=1)
    ω_t  = sqrt_controller(θt - θ; ATC_ANG_P, clamp(ATC_ACCEL_MAX/2, 40, 720 deg/s²)) + θ̇t
    ω_tf = LPF_FLTT(ω_t)                           target filter, on the angle feedback too
    e    = LPF_FLTE(ω_tf - ω)                      (FLTE 0 = off)
    u    = P e + I ∫e (|.| <= IMAX) + D LPF_FLTD(ė) + FF ω_tf + D_FF ω̇_tf

For errors inside the sqrt controller's linear band ``|θt - θ| < a/ATC_ANG_P²`` the
feedback path is linear, and from the angle ``θ`` to ``-u`` it is the series PID

    C_ap(s) = (P + I/s + D s) (ATC_ANG_P + s)            (filters aside)
            = D s² + (P + D K) s + (P K + I) + I K / s,   K = ATC_ANG_P

against the paper's ``C_y(s) = Kp (1 + 1/(Ti s) + Td s) (α s + 1)`` on the angle plant
``b0/(s (s + a0)) e^{-Ls}`` (identified from the rate controller's output to the body
rate): the same four coefficients. The design is mapped by fitting ``(P, I, D)`` for each
``K`` on a grid inside the documented ranges (a bounded linear least-squares problem in
the frequency band around crossover) and keeping the best; the result is exact when the
cubic ``(αs+1)(Ti Td s² + Ti s + 1)`` has a real root ``-K`` in range and ``D`` fits.

What the cascade cannot express, and what is done instead:

- the set-point weights ``β``, ``γ`` and the 2-DOF prefilter ``C_r/C_y``: ArduPilot feeds
  the command through the input shaper, so ``C_r = C_y × shaper``; FF and D_FF act on a
  target that contains the angle feedback, so they are not set-point weights. mavtune keeps
  FF = D_FF = 0 and sets ``ATC_INPUT_TC`` (documented 0-1 s) to the reference model's
  time constant;
- ``ATC_ANG_P`` above 12 (documented range 3-12; ArduCopter's AUTOTUNE itself goes above);
- a gain ``K`` larger than the sqrt controller's linear band allows for the errors flown;
- the measurement lead ``α``: realised only through ``D`` and ``K`` (the cubic's root).

Units: angles rad, rates rad/s, output normalized (-1..1), gains as the firmware stores them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property
from typing import Any

import numpy as np

from tuning import cascade
from tuning.cascade import ARDUPILOT, ARDUPILOT_YAW, CascadeForm, CascadeGains

__all__ = [
    "AXIS_PREFIX",
    "LOOP_HZ",
    "RANGES",
    "AtcAxis",
    "MappingResult",
    "ap_controller_response",
    "ap_loop_response",
    "ap_margins",
    "axis_from_params",
    "axis_to_params",
    "check_ranges",
    "map_design",
    "param_names",
    "series_coefficients",
    "settles",
    "simulate_ap",
]

LOOP_HZ = ARDUPILOT.loop_hz
AXIS_PREFIX = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW"}
_ACCEL = {"roll": "ATC_ACCEL_R_MAX", "pitch": "ATC_ACCEL_P_MAX", "yaw": "ATC_ACCEL_Y_MAX"}

# Documented ranges (ArduPilot parameter reference, AC_AttitudeControl / _Multi), inclusive.
RANGES: dict[str, tuple[float, float]] = {
    "ANG_P": (3.0, 12.0),
    "RLL_P": (0.01, 0.5), "RLL_I": (0.01, 2.0), "RLL_D": (0.0, 0.05), "RLL_FF": (0.0, 0.5), "RLL_D_FF": (0.0, 0.02),
    "RLL_FLTT": (5.0, 100.0), "RLL_FLTE": (0.0, 100.0), "RLL_FLTD": (5.0, 100.0), "RLL_IMAX": (0.0, 1.0),
    "YAW_P": (0.10, 2.5), "YAW_I": (0.01, 1.0), "YAW_D": (0.0, 0.02), "YAW_FF": (0.0, 0.5), "YAW_D_FF": (0.0, 0.02),
    "YAW_FLTT": (1.0, 50.0), "YAW_FLTE": (0.0, 20.0), "YAW_FLTD": (5.0, 50.0), "YAW_IMAX": (0.0, 1.0),
    "INPUT_TC": (0.0, 1.0), "ACCEL_MAX": (0.0, 180000.0),
}
_FIELDS = ("P", "I", "D", "FF", "D_FF", "FLTT", "FLTE", "FLTD", "IMAX")
_FORCED_ANG_P = (3.0, 40.0)  # --force: ATC_ANG_P up to 40 (AUTOTUNE itself goes to 36)


def _range_key(name: str) -> str:
    """``ATC_RAT_PIT_P`` -> ``RLL_P`` (pitch shares roll's ranges), ``ATC_ANG_RLL_P`` -> ``ANG_P``."""
    if name.startswith("ATC_ANG_"):
        return "ANG_P"
    if name == "ATC_INPUT_TC":
        return "INPUT_TC"
    if name.startswith("ATC_ACCEL_"):
        return "ACCEL_MAX"
    rest = name[len("ATC_RAT_"):]
    prefix, suffix = rest.split("_", 1)
    return ("YAW" if prefix == "YAW" else "RLL") + "_" + suffix


def param_names(axis: str) -> list[str]:
    """The ArduCopter parameters of one axis that mavtune reads and may change."""
    p = AXIS_PREFIX[axis]
    return [f"ATC_ANG_{p}_P", *[f"ATC_RAT_{p}_{f}" for f in _FIELDS], _ACCEL[axis], "ATC_INPUT_TC"]


def _cdeg_to_rad(accel_cdeg: float) -> float:
    return math.radians(accel_cdeg / 100.0) if accel_cdeg > 0 else 0.0


@dataclass(frozen=True)
class AtcAxis:
    """One axis's attitude-controller settings as the firmware stores them.

    ``ang_p`` 1/s; ``P`` s/rad; ``I`` 1/rad; ``D`` s²/rad; ``FF`` s/rad; ``D_FF`` s²/rad;
    filters in Hz (``FLTE`` 0 = off); ``IMAX`` normalized; ``accel_max`` cdeg/s²
    (0 = no limit); ``input_tc`` s. ``D_FF`` is not modelled (mavtune keeps it 0).
    """

    ang_p: float
    P: float
    I: float  # noqa: E741 - the firmware's name
    D: float
    FF: float = 0.0
    D_FF: float = 0.0
    FLTT: float = 20.0
    FLTE: float = 0.0
    FLTD: float = 20.0
    IMAX: float = 0.5
    accel_max: float = 110000.0
    input_tc: float = 0.15
    yaw: bool = False  # the yaw axis: its own ranges and sqrt-controller clamp

    @property
    def family(self) -> str:
        """``YAW`` or ``RLL`` (pitch shares roll's documented ranges)."""
        return "YAW" if self.yaw else "RLL"

    @property
    def form(self) -> CascadeForm:
        """The cascade form this axis runs (yaw: its own sqrt-controller clamp)."""
        return ARDUPILOT_YAW if self.yaw else ARDUPILOT

    @property
    def accel_clamp(self) -> tuple[float, float]:
        return self.form.sqrt_accel_clamp

    @cached_property
    def cascade(self) -> CascadeGains:
        """The settings as :class:`tuning.cascade.CascadeGains` (rad/s² for the accel limit)."""
        return CascadeGains(ang_p=self.ang_p, P=self.P, I=self.I, D=self.D, FF=self.FF, filt_target_hz=self.FLTT,
                            filt_error_hz=self.FLTE, filt_d_hz=self.FLTD, imax=self.IMAX,
                            accel_max=_cdeg_to_rad(self.accel_max), input_tc=self.input_tc)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @property
    def linear_band_rad(self) -> float:
        """Angle error below which the sqrt controller is linear, rad."""
        return cascade.linear_band(self.cascade, self.form)


def axis_from_params(axis: str, params: Mapping[str, float]) -> AtcAxis:
    """Read an :class:`AtcAxis` from parameter values named as :func:`param_names`."""
    p = AXIS_PREFIX[axis]
    return AtcAxis(ang_p=float(params[f"ATC_ANG_{p}_P"]),
                   **{f: float(params[f"ATC_RAT_{p}_{f}"]) for f in _FIELDS},
                   accel_max=float(params[_ACCEL[axis]]), input_tc=float(params["ATC_INPUT_TC"]), yaw=axis == "yaw")


def gyro_filter_delay(f_hz: float) -> float:
    """Low-frequency delay of the 2nd-order Butterworth gyro low-pass at ``f_hz``, s: ``√2/(2π f)`` (0: off)."""
    return math.sqrt(2.0) / (2 * math.pi * f_hz) if f_hz > 0 else 0.0


def with_gyro_filter(rate_plant: Mapping[str, float], f_hz: float) -> dict[str, float]:
    """The rate plant with the gyro low-pass ``INS_GYRO_FILTER`` = ``f_hz`` modelled instead of folded into ``L``.

    A step fit of the telemetry's (filtered) body rate takes the filter as dead time in ``L``: right
    below its cutoff, pessimistic above it (a delay does not attenuate), where the default ``D`` sets
    the gain margin. The plant keeps ``b0`` and ``a0``, gets the filter (``filter_hz``, see
    :class:`tuning.cascade.RatePlant`) and ``L`` less its delay (:func:`gyro_filter_delay`). When the
    fitted ``L`` is below that delay (the data do not show the filter) it is returned unchanged.
    """
    tau = gyro_filter_delay(f_hz)
    if not f_hz > 0 or float(rate_plant["L"]) < tau:
        return dict(rate_plant)
    return {**rate_plant, "L": float(rate_plant["L"]) - tau, "filter_hz": float(f_hz)}


def axis_to_params(axis: str, gains: AtcAxis) -> dict[str, float]:
    p = AXIS_PREFIX[axis]
    out = {f"ATC_ANG_{p}_P": gains.ang_p}
    out.update({f"ATC_RAT_{p}_{f}": float(getattr(gains, f)) for f in _FIELDS})
    out[_ACCEL[axis]] = gains.accel_max
    out["ATC_INPUT_TC"] = gains.input_tc
    return out


def check_ranges(params: Mapping[str, float]) -> list[str]:
    """Parameters outside the documented ranges (empty: all inside and finite)."""
    problems = []
    for name, value in params.items():
        lo, hi = RANGES[_range_key(name)]
        if not math.isfinite(value):
            problems.append(f"{name}={value!r} is not finite")
        elif not lo - 1e-9 <= value <= hi + 1e-9:
            problems.append(f"{name}={value:.6g} outside the documented range [{lo:g}, {hi:g}]")
    return problems


def series_coefficients(g: AtcAxis) -> tuple[float, float, float, float]:
    """``(c2, c1, c0, c_1)`` of ``C_ap(s) = c2 s² + c1 s + c0 + c_1/s`` (filters aside)."""
    K = g.ang_p
    return g.D, g.P + g.D * K, g.P * K + g.I, g.I * K


@dataclass
class MappingResult:
    """A design mapped onto the firmware: the settings, how well they match, and why not better."""

    gains: AtcAxis
    fit_error: float  # max relative |C_ap - C_y|/|C_y| over the matched band
    band: tuple[float, float]  # rad/s
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # documented ranges broken (with force only)

    def to_dict(self) -> dict[str, Any]:
        return {"gains": self.gains.to_dict(), "fit_error": self.fit_error, "band": list(self.band),
                "notes": list(self.notes), "problems": list(self.problems)}


def map_design(pid: Mapping[str, float], current: AtcAxis, *, wc: float, input_tc: float | None = None,
               force: bool = False, ang_p_grid: int = 91, envelope_rad: float | None = None,
               target: Callable[[np.ndarray], np.ndarray] | None = None) -> MappingResult:
    """Map the paper's ``C_y`` (angle loop) onto ``ATC_ANG_P`` and ``ATC_RAT_P/I/D`` (:func:`tuning.cascade.map_design`).

    Parameters
    ----------
    pid : mapping
        PID2DOF fields of the design on the angle plant (Kp in normalized output per rad).
    current : AtcAxis
        The settings now on the vehicle (filters, IMAX, accel limit are kept from it).
    wc : float
        The design's gain crossover, rad/s: the fit covers ``[wc/10, 3 wc]``.
    input_tc : float or None, optional
        ``ATC_INPUT_TC`` to set (s); ``None`` keeps the current one.
    force : bool, optional
        Fit over a wider grid of ``ATC_ANG_P`` (up to 40) and the rate gains with
        no documented bounds; the result lists what is outside them. Default False.
    envelope_rad : float or None, optional
        Largest angle error expected; when given, ``ATC_ACCEL_*_MAX`` is raised (within
        its range) so the sqrt controller stays linear there, and a note says if it cannot.
    target : callable or None, optional
        ``target(omega)``: the controller's frequency response to match (angle to -u); ``None``
        takes the design's ``C_y`` from ``pid``. Default ``None``.
    """
    fam = current.family
    unbounded = (0.0, math.inf)
    bounds = {"ang_p": _FORCED_ANG_P if force else RANGES["ANG_P"],
              **{k: unbounded if force else RANGES[f"{fam}_{k}"] for k in ("P", "I", "D")},
              "filt_d_hz": RANGES[f"{fam}_FLTD"], "filt_error_hz": RANGES[f"{fam}_FLTE"],
              "accel_max": (0.0, _cdeg_to_rad(RANGES["ACCEL_MAX"][1]))}
    m = cascade.map_design(pid, current.cascade, current.form, wc=wc, bounds=bounds, ang_p_grid=ang_p_grid,
                           envelope_rad=envelope_rad, target=target,
                           names={"filt_error_hz": f"ATC_RAT_{fam}_FLTE", "ang_p": "ATC_ANG_P"})
    g = m.gains
    accel = current.accel_max if g.accel_max == current.cascade.accel_max else math.degrees(g.accel_max) * 100.0
    gains = replace(current, ang_p=g.ang_p, P=g.P, I=g.I, D=g.D, FF=0.0, D_FF=0.0, FLTD=g.filt_d_hz,
                    FLTE=g.filt_error_hz, accel_max=float(accel),
                    input_tc=current.input_tc if input_tc is None else float(np.clip(input_tc, *RANGES["INPUT_TC"])))
    notes = [*m.notes, "set-point weights beta/gamma not expressible: FF = D_FF = 0, ATC_INPUT_TC shapes the command"]
    problems = check_ranges(axis_to_params("yaw" if current.yaw else "roll", gains))
    return MappingResult(gains=gains, fit_error=m.fit_error, band=m.band, notes=notes, problems=problems)


def ap_controller_response(g: AtcAxis, omega: np.ndarray) -> np.ndarray:
    """``C_ap(jω)``: the firmware's controller from the angle to ``-u`` (linear region, filters included)."""
    return cascade.controller_response(g.cascade, g.form, omega)


def ap_loop_response(rate_plant: Mapping[str, float], g: AtcAxis, omega: np.ndarray, *, angle: bool = True) -> np.ndarray:
    """``L(jω)`` of the loop the firmware runs, broken at the plant input (linear region).

    ``rate_plant``: ``b0`` (rad/s² per unit output), ``a0`` (1/s), ``L`` (s) of
    ``b0/(s + a0) e^{-Ls}``. The discrete derivative adds half a 400 Hz period.
    ``angle=False``: the rate loop alone (yaw: the angle P is outside the rate loop's test).
    """
    return cascade.loop_response(rate_plant, g.cascade, g.form, omega, angle=angle)


def ap_margins(rate_plant: Mapping[str, float], g: AtcAxis, *, angle: bool = True) -> dict[str, float]:
    """Gain/phase/delay margins and Ms of :func:`ap_loop_response` (:func:`tuning.cascade.margins`, cached).

    Stability is taken from the discrete simulation (:func:`simulate_ap` stays bounded) by the caller.
    """
    return cascade.margins(rate_plant, g.cascade, g.form, angle=angle).to_dict()


def simulate_ap(rate_plant: Mapping[str, float], g: AtcAxis, *, t_end: float, amplitude: float = 0.0,
                t_step: float = 0.0, t_back: float | None = None, dist: float = 0.0, t_dist: float | None = None,
                t_off: float | None = None, axis: str = "roll") -> dict[str, np.ndarray]:
    """The firmware's loop at 400 Hz on the identified rate plant (:func:`tuning.cascade.simulate`).

    The input shaper is ArduPilot's first-order angle shaping (``ATC_INPUT_TC``) with
    the rate change limited by ``ATC_ACCEL_MAX``; ``dist`` is added to the plant input
    (normalized output units) from ``t_dist`` to ``t_off``. Returns ``t, r, y, u, rate``
    (``y`` the angle, ``r`` the raw command), sampled at 400 Hz. ``axis`` is not used (the
    yaw form comes from ``g.yaw``).
    """
    return cascade.simulate(rate_plant, g.cascade, g.form, t_end=t_end, amplitude=amplitude, t_step=t_step,
                            t_back=t_back, dist=dist, t_dist=t_dist, t_off=t_off).as_dict()


def settles(rate_plant: Mapping[str, float], g: AtcAxis, *, t_end: float = 4.0) -> bool:
    """Whether the firmware's loop comes to rest after a 3 deg step and a small torque step (400 Hz simulation).

    An unstable loop does not always diverge here: the output clips at ±1 into a limit cycle.
    Resting means |rate| < 0.5 deg/s and |angle| < 0.1 deg over the last second.
    """
    return cascade.settles(rate_plant, g.cascade, g.form, t_end=t_end)
