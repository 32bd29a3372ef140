"""ArduCopter's attitude controller as the firmware runs it, and how a 2-DOF PID design maps onto it.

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
from typing import Any

import numpy as np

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

LOOP_HZ = 400.0
AXIS_PREFIX = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW"}
_ACCEL = {"roll": "ATC_ACCEL_R_MAX", "pitch": "ATC_ACCEL_P_MAX", "yaw": "ATC_ACCEL_Y_MAX"}
_ACCEL_CLAMP_RADSS = (math.radians(40.0), math.radians(720.0))  # sqrt controller accel, roll/pitch
_ACCEL_CLAMP_YAW_RADSS = (math.radians(10.0), math.radians(120.0))  # and yaw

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


@dataclass(frozen=True)
class AtcAxis:
    """One axis's attitude-controller settings as the firmware stores them.

    ``ang_p`` 1/s; ``P`` s/rad; ``I`` 1/rad; ``D`` s²/rad; ``FF`` s/rad; ``D_FF`` s²/rad;
    filters in Hz (``FLTE`` 0 = off); ``IMAX`` normalized; ``accel_max`` cdeg/s²
    (0 = no limit); ``input_tc`` s.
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
    def accel_clamp(self) -> tuple[float, float]:
        return _ACCEL_CLAMP_YAW_RADSS if self.yaw else _ACCEL_CLAMP_RADSS

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @property
    def linear_band_rad(self) -> float:
        """Angle error below which the sqrt controller is linear, rad."""
        if self.accel_max <= 0:
            return math.inf
        lo, hi = self.accel_clamp
        a = min(max(math.radians(self.accel_max / 100.0) / 2.0, lo), hi)
        return a / self.ang_p**2


def axis_from_params(axis: str, params: Mapping[str, float]) -> AtcAxis:
    """Read an :class:`AtcAxis` from parameter values named as :func:`param_names`."""
    p = AXIS_PREFIX[axis]
    return AtcAxis(ang_p=float(params[f"ATC_ANG_{p}_P"]),
                   **{f: float(params[f"ATC_RAT_{p}_{f}"]) for f in _FIELDS},
                   accel_max=float(params[_ACCEL[axis]]), input_tc=float(params["ATC_INPUT_TC"]), yaw=axis == "yaw")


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


def _cy(pid: Any, s: np.ndarray) -> np.ndarray:
    """The design's feedback controller ``C_y(s) = Kp(1 + 1/(Ti s) + Td s/(N Td s + 1)) F(s)``."""
    kp, ti, td, n, alpha, tau = pid["Kp"], pid["Ti"], pid["Td"], pid["N"], pid["alpha"], pid["tau"]
    d = td * s / (n * td * s + 1.0) if td > 0 else 0.0
    return kp * (1.0 + 1.0 / (ti * s) + d) * (alpha * s + 1.0) / (tau * s + 1.0)


def map_design(pid: Mapping[str, float], current: AtcAxis, *, wc: float, input_tc: float | None = None,
               force: bool = False, ang_p_grid: int = 91, envelope_rad: float | None = None,
               target: Callable[[np.ndarray], np.ndarray] | None = None) -> MappingResult:
    """Map the paper's ``C_y`` (angle loop) onto ``ATC_ANG_P`` and ``ATC_RAT_P/I/D``.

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
    from scipy.optimize import lsq_linear

    if not (math.isfinite(wc) and wc > 0):
        raise ValueError(f"wc must be a crossover frequency > 0 rad/s, got {wc!r}")
    w = np.logspace(math.log10(wc / 10.0), math.log10(3.0 * wc), 120)
    s = 1j * w
    want = _cy(pid, s) if target is None else np.asarray(target(w))
    weight = 1.0 / np.abs(want)
    fam = current.family
    lo_k, hi_k = (3.0, 40.0) if force else RANGES["ANG_P"]
    bounds = ([0.0, 0.0, 0.0], [np.inf, np.inf, np.inf]) if force else (
        [RANGES[f"{fam}_P"][0], RANGES[f"{fam}_I"][0], RANGES[f"{fam}_D"][0]],
        [RANGES[f"{fam}_P"][1], RANGES[f"{fam}_I"][1], RANGES[f"{fam}_D"][1]])
    fltd = current.FLTD
    if pid["Td"] > 0:  # the design's derivative filter N*Td, as a cut-off in Hz
        fltd = float(np.clip(1.0 / (2 * math.pi * pid["N"] * pid["Td"]), *RANGES[f"{fam}_FLTD"]))
    flte = current.FLTE
    flte_min = 3.0 * wc / (2 * math.pi)  # an error filter below 3x the crossover costs the phase the design needs
    if 0 < flte < flte_min:
        flte = float(min(flte_min, RANGES[f"{fam}_FLTE"][1]))
    # the firmware's filters as they will be: error (FLTE), target on the angle path (FLTT), derivative
    fe, ft = _lpf(flte, s), _lpf(current.FLTT, s)
    dterm = s * np.exp(-s / (2 * LOOP_HZ)) * _lpf(fltd, s)
    best = None
    for K in np.linspace(lo_k, hi_k, ang_p_grid):
        # C_ap(jw) = (P + I/(jw) + D jw Fd) Fe (K Ft + jw), linear in (P, I, D)
        outer = fe * (K * ft + s)
        cols = np.stack([outer, outer / s, dterm * outer], axis=1) * weight[:, None]
        A = np.vstack([cols.real, cols.imag])
        b = np.concatenate([(want * weight).real, (want * weight).imag])
        sol = lsq_linear(A, b, bounds=bounds, method="bvls")
        if best is None or sol.cost < best[0] - 1e-15:  # the K whose bounded least-squares fit is best
            best = (float(sol.cost), float(K), sol.x, cols)
    assert best is not None
    _, K, x, cols = best
    P, I, D = np.clip(x, bounds[0], bounds[1])  # noqa: E741 - the firmware's names  # bvls may land a rounding error outside a bound
    err = float(np.max(np.abs(cols @ np.array([P, I, D]) - want * weight)))  # worst relative error in the band
    notes = []
    if flte != current.FLTE:
        notes.append(f"ATC_RAT_{fam}_FLTE raised from {current.FLTE:g} to {flte:.3g} Hz (below 3x the crossover "
                     f"{wc:.3g} rad/s it costs the phase the design needs)")
    gains = replace(current, ang_p=K, P=float(P), I=float(I), D=float(D), FF=0.0, D_FF=0.0, FLTD=fltd, FLTE=flte,
                    input_tc=current.input_tc if input_tc is None else float(np.clip(input_tc, *RANGES["INPUT_TC"])))
    if envelope_rad is not None and gains.linear_band_rad < envelope_rad:
        need = envelope_rad * K**2 * 2.0  # rad/s² before the /2 of the sqrt controller
        accel = min(math.degrees(need) * 100.0, RANGES["ACCEL_MAX"][1])
        gains = replace(gains, accel_max=float(max(accel, current.accel_max)))
        if gains.linear_band_rad < envelope_rad:
            notes.append(f"sqrt controller linear only for angle errors below {math.degrees(gains.linear_band_rad):.2f} deg "
                         f"(ATC_ANG_P {K:.3g}, accel clamp {math.degrees(gains.accel_clamp[1]):.0f} deg/s²): "
                         "larger errors see a lower gain")
    if err > 0.05:
        notes.append(f"the cascade matches C_y only within {err:.0%} over {w[0]:.3g}-{w[-1]:.3g} rad/s")
    notes.append("set-point weights beta/gamma not expressible: FF = D_FF = 0, ATC_INPUT_TC shapes the command")
    problems = check_ranges(axis_to_params("yaw" if current.yaw else "roll", gains))
    return MappingResult(gains=gains, fit_error=err, band=(float(w[0]), float(w[-1])), notes=notes, problems=problems)


def _lpf(f_hz: float, s: np.ndarray) -> np.ndarray | float:
    return 1.0 if f_hz <= 0 else 1.0 / (1.0 + s / (2 * math.pi * f_hz))


def ap_controller_response(g: AtcAxis, omega: np.ndarray) -> np.ndarray:
    """``C_ap(jω)``: the firmware's controller from the angle to ``-u`` (linear region, filters included)."""
    s = 1j * np.asarray(omega, dtype=float)
    pid = g.P + g.I / s + g.D * s * np.exp(-s / (2 * LOOP_HZ)) * _lpf(g.FLTD, s)
    ft, fe = _lpf(g.FLTT, s), _lpf(g.FLTE, s)
    return pid * fe * (g.ang_p * ft + s) + g.FF * g.ang_p * ft


def ap_loop_response(rate_plant: Mapping[str, float], g: AtcAxis, omega: np.ndarray, *, angle: bool = True) -> np.ndarray:
    """``L(jω)`` of the loop the firmware runs, broken at the plant input (linear region).

    ``rate_plant``: ``b0`` (rad/s² per unit output), ``a0`` (1/s), ``L`` (s) of
    ``b0/(s + a0) e^{-Ls}``. The discrete derivative adds half a 400 Hz period.
    ``angle=False``: the rate loop alone (yaw: the angle P is outside the rate loop's test).
    """
    s = 1j * np.asarray(omega, dtype=float)
    dt = 1.0 / LOOP_HZ
    G = rate_plant["b0"] / (s + rate_plant["a0"]) * np.exp(-s * rate_plant["L"])
    pid = g.P + g.I / s + g.D * s * np.exp(-s * dt / 2) * _lpf(g.FLTD, s)
    ft, fe = _lpf(g.FLTT, s), _lpf(g.FLTE, s)
    outer = g.ang_p * ft / s if angle else 0.0
    return (pid * fe * (1.0 + outer) + g.FF * outer) * G


def ap_margins(rate_plant: Mapping[str, float], g: AtcAxis, *, angle: bool = True) -> dict[str, float]:
    """Gain/phase/delay margins and Ms of :func:`ap_loop_response` (python-control on the frequency data).

    Stability is taken from the discrete simulation (:func:`simulate_ap` stays bounded) by the caller.
    """
    import control

    omega = np.logspace(-1, math.log10(math.pi * LOOP_HZ), 4000)
    resp = ap_loop_response(rate_plant, g, omega, angle=angle)
    frd = control.frd(resp, omega)
    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(frd)
    ms = float(np.max(1.0 / np.abs(1.0 + resp)))
    return {"GM": float(gm), "PM_deg": float(pm), "wc": float(wgc), "w180": float(wpc),
            "DM_s": float(math.radians(pm) / wgc) if wgc and math.isfinite(wgc) and wgc > 0 else math.inf, "Ms": ms}


def _sqrt_controller(error: float, p: float, accel: float, dt: float) -> float:
    """ArduPilot's sqrt_controller (AP_Math/control.cpp), as documented: linear, then sqrt."""
    if accel <= 0:
        out = error * p
    elif p == 0:
        out = math.copysign(math.sqrt(2 * accel * abs(error)), error)
    else:
        linear = accel / p**2
        out = error * p if abs(error) <= linear else math.copysign(math.sqrt(2 * accel * (abs(error) - linear / 2)), error)
    if dt > 0:  # never overshoot the error in one step
        out = max(min(out, abs(error) / dt), -abs(error) / dt)
    return out


def simulate_ap(rate_plant: Mapping[str, float], g: AtcAxis, *, t_end: float, amplitude: float = 0.0,
                t_step: float = 0.0, t_back: float | None = None, dist: float = 0.0, t_dist: float | None = None,
                t_off: float | None = None, axis: str = "roll") -> dict[str, np.ndarray]:
    """The firmware's loop at 400 Hz on the identified rate plant: angle command steps and a torque step.

    The input shaper is ArduPilot's first-order angle shaping (``ATC_INPUT_TC``) with
    the rate change limited by ``ATC_ACCEL_MAX``; ``dist`` is added to the plant input
    (normalized output units) from ``t_dist`` to ``t_off``. Returns ``t, r, y, u, rate``
    (``y`` the angle, ``r`` the raw command), sampled at 400 Hz.
    """
    dt = 1.0 / LOOP_HZ
    n = round(t_end / dt) + 1
    b0, a0, L = rate_plant["b0"], rate_plant["a0"], rate_plant["L"]
    nd = max(0, round(L / dt))
    ad = math.exp(-a0 * dt)
    bd = b0 * (1 - ad) / a0 if a0 > 0 else b0 * dt
    accel = math.radians(g.accel_max / 100.0) if g.accel_max > 0 else math.inf
    sq_accel = min(max(accel / 2.0, g.accel_clamp[0]), g.accel_clamp[1]) if g.accel_max > 0 else 0.0

    def alpha(f: float) -> float:
        return 1.0 if f <= 0 else dt / (dt + 1.0 / (2 * math.pi * f))

    at, ae, ad_ = alpha(g.FLTT), alpha(g.FLTE), alpha(g.FLTD)
    t = np.arange(n) * dt
    r = np.zeros(n)
    y = np.zeros(n)
    u = np.zeros(n)
    w = np.zeros(n)
    queue = [0.0] * (nd + 1)
    theta = omega = 0.0
    tgt = tgt_rate = 0.0
    ftgt = err = deriv = integ = 0.0
    for k in range(n):
        tk = t[k]
        cmd = amplitude if (amplitude and tk >= t_step and (t_back is None or tk < t_back)) else 0.0
        r[k] = cmd
        # input shaping: desired rate toward the command with time constant input_tc, accel-limited
        if g.input_tc > 0:
            want = _sqrt_controller(cmd - tgt, 1.0 / g.input_tc, accel, dt)
            step = accel * dt
            tgt_rate = min(max(want, tgt_rate - step), tgt_rate + step)
            tgt += tgt_rate * dt
        else:
            tgt, tgt_rate = cmd, 0.0
        rate_t = _sqrt_controller(tgt - theta, g.ang_p, sq_accel, dt) + tgt_rate
        ftgt += at * (rate_t - ftgt)
        err_last = err
        err += ae * ((ftgt - omega) - err)
        deriv += ad_ * ((err - err_last) / dt - deriv)
        integ = max(min(integ + g.I * err * dt, g.IMAX), -g.IMAX)
        out = g.P * err + integ + g.D * deriv + g.FF * ftgt
        out = max(min(out, 1.0), -1.0)
        u[k] = out
        d = dist if (t_dist is not None and tk >= t_dist and (t_off is None or tk < t_off)) else 0.0
        queue.append(out + d)
        u_del = queue.pop(0)
        omega = ad * omega + bd * u_del
        theta += omega * dt
        y[k] = theta
        w[k] = omega
        if not math.isfinite(theta) or abs(theta) > 10:
            raise ValueError("the loop diverges (unstable with these settings)")
    return {"t": t, "r": r, "y": y, "u": u, "rate": w}


def settles(rate_plant: Mapping[str, float], g: AtcAxis, *, t_end: float = 4.0) -> bool:
    """Whether the firmware's loop comes to rest after a 3 deg step and a small torque step (400 Hz simulation).

    An unstable loop does not always diverge here: the output clips at ±1 into a limit cycle.
    Resting means |rate| < 0.5 deg/s and |angle| < 0.1 deg over the last second.
    """
    try:
        sim = simulate_ap(rate_plant, g, t_end=t_end, amplitude=math.radians(3.0), t_step=0.1, t_back=1.0,
                          dist=0.02, t_dist=1.5, t_off=2.0)
    except ValueError:
        return False
    tail = sim["t"] > t_end - 1.0
    return bool(np.max(np.abs(sim["rate"][tail])) < math.radians(0.5) and np.max(np.abs(sim["y"][tail])) < math.radians(0.1))
