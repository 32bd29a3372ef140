"""A firmware's attitude cascade (angle P -> rate PID) as numerics: responses, margins, simulation, mapping.

One generic cascade per axis, parameterised by the firmware's PID form, filters and loop
rate (:class:`CascadeForm`); the firmware's settings in generic units (:class:`CascadeGains`)::

    angle loop   ω_sp = A(θ_t − θ)                  A: ang_p·e, or ArduPilot's sqrt controller
    target       ω_tf = F_t ω_sp                    F_t: target low-pass (ArduPilot FLTT)
    measurement  ω_m  = F_g ω                       F_g: gyro low-pass, 2nd order (PX4 IMU_GYRO_CUTOFF)
    error        e    = F_e (ω_tf − ω_m)            F_e: error low-pass (ArduPilot FLTE)
    output       u    = K [P e + I ∫e + D F_d d/dt(e or −ω_m)] + FF ω_tf

``D`` acts on the error (ArduPilot AC_PID) or on the measurement (PX4 rate_control: no
set-point kick); ``K`` multiplies P, I and D, not FF (PX4; ArduPilot has none: K = 1). The
derivative is a backward difference at the loop rate: half a period of delay on the D term.
The rate plant is ``b0/((s + a0)(lag s + 1)) e^{-Ls}`` (rad/s² per unit output; ``lag`` the
motor's time constant, 0 for the FOPTD ``b0/(s + a0) e^{-Ls}``), the angle its integral.

- :func:`controller_response`: angle to ``-u`` (linear region), :func:`loop_response`: the loop
  broken at the plant input (continuous filters, the derivative's half period);
  :func:`discrete_loop_response`: the same loop as :func:`simulate` runs it (z-domain, every
  sample of delay);
- :func:`margins`: GM, PM, DM, Ms on a frequency grid (cached per gain set);
- :func:`simulate`: the loop at the loop rate with its nonlinearities (sqrt controller, input
  shaper, output and integrator limits); :func:`settles`;
- :func:`map_design`: a 2-DOF PID design's feedback controller ``C_y`` fitted onto the form's
  gains (bounded linear least squares per angle gain on a grid).

Units: angles rad, rates rad/s, frequencies of filters Hz (0 = off), output normalized (-1..1).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from typing import Any, Literal

import numpy as np

from tuning.errors import SpecError, TuningError

__all__ = [
    "ARDUPILOT",
    "ARDUPILOT_YAW",
    "PX4",
    "CascadeForm",
    "CascadeGains",
    "CascadeMapping",
    "CascadeMargins",
    "CascadeResponse",
    "LoopDivergedError",
    "RefineLimits",
    "Refined",
    "TestShape",
    "RatePlant",
    "controller_response",
    "discrete_loop_response",
    "gyro_filter",
    "linear_band",
    "loop_response",
    "lowpass1",
    "map_design",
    "margins",
    "noise_gain",
    "refine",
    "settles",
    "simulate",
]


class LoopDivergedError(TuningError):
    """The simulated loop diverged (unstable with these settings)."""


@dataclass(frozen=True)
class CascadeForm:
    """How a firmware runs its angle-P -> rate-PID cascade on one axis.

    Parameters
    ----------
    name : str
        For messages.
    loop_hz : float
        Rate-loop rate, Hz (the attitude loop runs at the same rate here).
    d_on_measurement : bool
        ``True``: ``-D dω_m/dt`` (PX4); ``False``: ``D de/dt`` on the filtered error (ArduPilot).
    angle_loop : {"sqrt", "p"}
        ``"sqrt"``: ArduPilot's sqrt controller (linear below ``accel/ang_p²``) fed by its input
        shaper (``input_tc``, ``accel_max``) with the shaper's rate as feed-forward;
        ``"p"``: ``ω_sp = ang_p e`` limited to ``rate_max``, the command applied as a step (PX4).
    sqrt_accel_clamp : (float, float), optional
        Clamp of the sqrt controller's acceleration ``accel_max/2``, rad/s². Default (0, inf).
    integrate_first : bool, optional
        The integrator is updated before the output is formed (ArduPilot AC_PID) or after
        (PX4 rate_control). Default True.
    integral_rate_scale : float, optional
        PX4's integral weight ``max(0, 1 - (e/scale)²)``, rad/s; inf = none. Default inf.
    tunable : tuple of str, optional
        :class:`CascadeGains` filter fields :func:`map_design` may set per axis (the others are
        kept: PX4's gyro and D-term filters are shared by all axes). Default ().
    """

    name: str
    loop_hz: float
    d_on_measurement: bool
    angle_loop: Literal["sqrt", "p"]
    sqrt_accel_clamp: tuple[float, float] = (0.0, math.inf)
    integrate_first: bool = True
    integral_rate_scale: float = math.inf
    tunable: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.loop_hz) and self.loop_hz > 0):
            raise SpecError(f"loop_hz must be a rate > 0 Hz, got {self.loop_hz!r}")
        if self.angle_loop not in ("sqrt", "p"):
            raise SpecError(f"angle_loop must be 'sqrt' or 'p', got {self.angle_loop!r}")
        bad = [f for f in self.tunable if f not in ("filt_target_hz", "filt_error_hz", "filt_d_hz", "filt_gyro_hz")]
        if bad:
            raise SpecError(f"tunable names no filter field: {bad}")

    @property
    def dt(self) -> float:
        """Loop period, s."""
        return 1.0 / self.loop_hz

    def at_rate(self, loop_hz: float) -> "CascadeForm":
        """The same form at another loop rate."""
        return replace(self, loop_hz=loop_hz)


#: ArduCopter roll/pitch (AC_AttitudeControl + AC_PID, 400 Hz main loop; sqrt accel clamped to 40-720 deg/s²).
ARDUPILOT = CascadeForm(name="ardupilot", loop_hz=400.0, d_on_measurement=False, angle_loop="sqrt",
                        sqrt_accel_clamp=(math.radians(40.0), math.radians(720.0)),
                        tunable=("filt_error_hz", "filt_d_hz"))
#: ArduCopter yaw: the same form with the yaw sqrt accel clamp (10-120 deg/s²).
ARDUPILOT_YAW = replace(ARDUPILOT, name="ardupilot-yaw", sqrt_accel_clamp=(math.radians(10.0), math.radians(120.0)))
#: PX4 mc_rate_control + mc_att_control, 250 Hz as in SIH (K on P/I/D, D on the measurement, integral weight 400 deg/s).
PX4 = CascadeForm(name="px4", loop_hz=250.0, d_on_measurement=True, angle_loop="p", integrate_first=False,
                  integral_rate_scale=math.radians(400.0))


@dataclass(frozen=True)
class CascadeGains:
    """One axis's cascade settings in generic units (hashable: margins are cached per gain set).

    Parameters
    ----------
    ang_p : float
        Angle P, 1/s.
    P, I, D, FF : float
        Rate PID: output per rad/s, per rad, per rad/s², per rad/s.
    K : float, optional
        Multiplies P, I and D (PX4 ``MC_*RATE_K``). Default 1.
    filt_target_hz, filt_error_hz, filt_d_hz, filt_gyro_hz : float, optional
        Low-pass cut-offs, Hz, 0 = off: target (1st order), error (1st order), derivative
        (1st order), gyro on the rate measurement (2nd-order Butterworth). Default 0.
    imax : float, optional
        Integrator limit, output units. Default inf.
    rate_max : float, optional
        Rate set-point limit of the ``"p"`` angle loop, rad/s. Default inf.
    accel_max : float, optional
        ``"sqrt"`` angle loop: the shaper's acceleration limit, rad/s² (its half, clamped by the
        form, is the sqrt controller's); 0 = none (the angle loop is linear). Default 0.
    input_tc : float, optional
        ``"sqrt"`` angle loop: the input shaper's time constant, s; 0 = the command is the target. Default 0.
    """

    ang_p: float
    P: float
    I: float  # noqa: E741 - the firmware's name
    D: float
    FF: float = 0.0
    K: float = 1.0
    filt_target_hz: float = 0.0
    filt_error_hz: float = 0.0
    filt_d_hz: float = 0.0
    filt_gyro_hz: float = 0.0
    imax: float = math.inf
    rate_max: float = math.inf
    accel_max: float = 0.0
    input_tc: float = 0.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, (int, float)) or math.isnan(value):
                raise SpecError(f"{name} must be a number, got {value!r}")
        for name in ("filt_target_hz", "filt_error_hz", "filt_d_hz", "filt_gyro_hz", "imax", "rate_max",
                     "accel_max", "input_tc"):
            if getattr(self, name) < 0:
                raise SpecError(f"{name} must be >= 0, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class RatePlant:
    """The rate plant ``b0/((s + a0)(lag s + 1)) F(s) e^{-Ls}``: ``b0`` rad/s² per unit output, ``a0`` 1/s, ``L`` s,
    ``lag`` the actuator's (motor's) first-order time constant, s (0: none, the FOPTD ``b0/(s + a0) e^{-Ls}``),
    ``filter_hz`` a 2nd-order Butterworth low-pass ``F`` in the measured rate (and the angle integrated from
    it), Hz: a known gyro filter that a step fit would take as dead time (0: none)."""

    b0: float
    a0: float
    L: float
    lag: float = 0.0
    filter_hz: float = 0.0

    @classmethod
    def of(cls, plant: "RatePlant | Mapping[str, float]") -> "RatePlant":
        """From a mapping with ``b0``, ``a0``, ``L`` and optionally ``lag`` (or a RatePlant)."""
        if isinstance(plant, RatePlant):
            return plant
        try:
            out = cls(float(plant["b0"]), float(plant["a0"]), float(plant["L"]), float(plant.get("lag", 0.0)),
                      float(plant.get("filter_hz", 0.0)))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise SpecError(f"rate_plant must give b0, a0, L (and lag) as numbers, got {plant!r}") from None
        if (not all(math.isfinite(v) for v in (out.b0, out.a0, out.L, out.lag, out.filter_hz)) or out.L < 0
                or out.lag < 0 or out.filter_hz < 0):
            raise SpecError(f"rate_plant needs finite b0, a0, L >= 0, lag >= 0 and filter_hz >= 0, got {plant!r}")
        return out

    def response(self, s: np.ndarray) -> np.ndarray:
        """The body rate per unit output at ``s`` (complex, 1/s): ``b0/((s + a0)(lag s + 1)) F(s) e^{-Ls}``."""
        return self.b0 / (s + self.a0) * np.exp(-s * self.L) / (self.lag * s + 1.0) * gyro_filter(self.filter_hz, s)

    def lag_alpha(self, dt: float) -> float:
        """The lag as the loop's sampled filter ``x += α (u - x)``: ``α = 1 - e^{-dt/lag}`` (1: no lag)."""
        return 1.0 - math.exp(-dt / self.lag) if self.lag > 0 else 1.0


# --- frequency responses ---------------------------------------------------------------------------
def lowpass1(f_hz: float, s: np.ndarray) -> np.ndarray | float:
    """First-order low-pass ``1/(1 + s/(2π f))`` at ``s`` (1 when ``f_hz`` is 0: off)."""
    return 1.0 if f_hz <= 0 else 1.0 / (1.0 + s / (2 * math.pi * f_hz))


def gyro_filter(f_hz: float, s: np.ndarray) -> np.ndarray | float:
    """Second-order Butterworth low-pass at ``s`` (1 when ``f_hz`` is 0: off)."""
    if f_hz <= 0:
        return 1.0
    x = s / (2 * math.pi * f_hz)
    return 1.0 / (1.0 + math.sqrt(2.0) * x + x * x)


def _basis(g: CascadeGains, form: CascadeForm, s: np.ndarray, *, angle: bool = True):
    """``(cP, cI, cD, cFF)`` with ``-u = (P cP + I cI + D cD + FF cFF) ω`` (rate return, linear region)."""
    ft, fe, fg = lowpass1(g.filt_target_hz, s), lowpass1(g.filt_error_hz, s), gyro_filter(g.filt_gyro_hz, s)
    outer = g.ang_p * ft / s if angle else 0.0  # the angle loop's share of the rate target, per ω
    dterm = s * np.exp(-s * form.dt / 2) * lowpass1(g.filt_d_hz, s)
    cp = g.K * fe * (outer + fg)
    cd = g.K * dterm * fg if form.d_on_measurement else g.K * dterm * fe * (outer + fg)
    return cp, cp / s, cd, outer


def _rate_return(g: CascadeGains, form: CascadeForm, s: np.ndarray, *, angle: bool = True) -> np.ndarray:
    cp, ci, cd, cff = _basis(g, form, s, angle=angle)
    return g.P * cp + g.I * ci + g.D * cd + g.FF * cff


def controller_response(g: CascadeGains, form: CascadeForm, omega: np.ndarray) -> np.ndarray:
    """``C(jω)``: the firmware's controller from the angle to ``-u`` (linear region, filters included).

    Parameters
    ----------
    g : CascadeGains
    form : CascadeForm
    omega : array_like
        Frequencies, rad/s (> 0).
    """
    s = 1j * np.asarray(omega, dtype=float)
    return s * _rate_return(g, form, s)


def loop_response(rate_plant: RatePlant | Mapping[str, float], g: CascadeGains, form: CascadeForm,
                  omega: np.ndarray, *, angle: bool = True) -> np.ndarray:
    """``L(jω)`` of the cascade broken at the plant input (continuous filters, linear region).

    Parameters
    ----------
    rate_plant : RatePlant or mapping
        ``b0``, ``a0``, ``L`` of ``b0/(s + a0) e^{-Ls}``.
    g : CascadeGains
    form : CascadeForm
    omega : array_like
        Frequencies, rad/s (> 0).
    angle : bool, optional
        ``False``: the rate loop alone (the angle P outside). Default True.
    """
    p = RatePlant.of(rate_plant)
    s = 1j * np.asarray(omega, dtype=float)
    return _rate_return(g, form, s, angle=angle) * p.response(s)


def _discrete_lpf1(f_hz: float, dt: float, zi: np.ndarray) -> np.ndarray | float:
    """The firmware's first-order filter ``y += α (x - y)``, ``α = dt/(dt + 1/(2π f))``, at ``z^-1 = zi``."""
    if f_hz <= 0:
        return 1.0
    a = dt / (dt + 1.0 / (2 * math.pi * f_hz))
    return a / (1.0 - (1.0 - a) * zi)


def _biquad(f_hz: float, loop_hz: float, name: str = "filt_gyro_hz") -> tuple[np.ndarray, np.ndarray] | None:
    """The gyro filter as the loop runs it: 2nd-order Butterworth by the bilinear transform (PX4 LowPassFilter2p)."""
    from scipy.signal import butter

    if f_hz <= 0:
        return None
    if f_hz >= loop_hz / 2:
        raise SpecError(f"{name} {f_hz:g} Hz must be below the Nyquist rate {loop_hz / 2:g} Hz")
    b, a = butter(2, f_hz, fs=loop_hz)
    return np.asarray(b, dtype=float), np.asarray(a, dtype=float)


def _biquad_at(f_hz: float, loop_hz: float, zi: np.ndarray, name: str = "filt_gyro_hz") -> np.ndarray | float:
    """:func:`_biquad`'s response at ``z^-1 = zi`` (1 when ``f_hz`` is 0: off)."""
    bq = _biquad(f_hz, loop_hz, name)
    return 1.0 if bq is None else (bq[0][0] + bq[0][1] * zi + bq[0][2] * zi**2) / (1.0 + bq[1][1] * zi + bq[1][2] * zi**2)


def discrete_loop_response(rate_plant: RatePlant | Mapping[str, float], g: CascadeGains, form: CascadeForm,
                           omega: np.ndarray, *, angle: bool = True) -> np.ndarray:
    """``L(e^{jωT})`` of the loop :func:`simulate` runs (linear region), broken at the plant input.

    Every sample counts: the plant held and discretised (ZOH; its lag as the sampled filter of
    :meth:`RatePlant.lag_alpha`), ``round(L/T) + 1`` periods of output delay, the measurement of the previous period, the filters and the backward
    difference as the loop computes them. Parameters as :func:`loop_response`; ``omega`` below
    the Nyquist rate ``π loop_hz``.
    """
    p = RatePlant.of(rate_plant)
    dt = form.dt
    w = np.asarray(omega, dtype=float)
    zi = np.exp(-1j * w * dt)  # z^-1
    nd = max(0, round(p.L / dt))
    ad = math.exp(-p.a0 * dt)
    bd = p.b0 * (1 - ad) / p.a0 if p.a0 != 0 else p.b0 * dt
    # ω seen by the controller (the previous period's) per unit output: delay, ZOH plant, one period
    al = p.lag_alpha(dt)
    om = bd * zi ** (nd + 1) / (1.0 - ad * zi) * zi * (al / (1.0 - (1.0 - al) * zi)) * _biquad_at(p.filter_hz, form.loop_hz, zi, "filter_hz")
    th = om * dt / (1.0 - zi)  # θ_k = θ_{k-1} + ω_k dt, seen one period later like ω
    ft = _discrete_lpf1(g.filt_target_hz, dt, zi)
    fe = _discrete_lpf1(g.filt_error_hz, dt, zi)
    fd = _discrete_lpf1(g.filt_d_hz, dt, zi)
    fg = _biquad_at(g.filt_gyro_hz, form.loop_hz, zi)
    diff = (1.0 - zi) / dt
    integ = g.I * dt / (1.0 - zi) * (1.0 if form.integrate_first else zi)
    target = (g.ang_p * th if angle else 0.0) * ft  # -ω_tf per unit output
    meas = fg * om
    if form.d_on_measurement:
        return g.K * ((g.P + integ) * fe * (target + meas) + g.D * fd * diff * meas) + g.FF * target
    return g.K * (g.P + integ + g.D * fd * diff) * fe * (target + meas) + g.FF * target


# --- margins ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CascadeMargins:
    """Margins of one loop as python-control's ``stability_margins`` gives them for frequency data.

    ``GM`` gain margin (the one closest to 1 of all phase crossovers, inf if none), ``PM_deg``
    phase margin, deg (the smallest |PM| of the gain crossovers, inf if none), ``wc`` and
    ``w180`` their frequencies, rad/s, ``DM_s`` delay margin ``PM/wc``, s, ``Ms`` the largest
    ``|1/(1 + L)|`` on the grid.
    """

    GM: float
    PM_deg: float
    wc: float
    w180: float
    DM_s: float
    Ms: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def _default_grid(form: CascadeForm) -> np.ndarray:
    return np.logspace(-1, math.log10(math.pi * form.loop_hz), 4000)


def _stability_margins(f: Callable[[np.ndarray], np.ndarray], omega: np.ndarray) -> CascadeMargins:
    """python-control's frequency-data margins (``stability_margins`` of an FRD), on the exact response.

    The same brackets on the same grid and the same brentq refinement and selection as
    ``control.stability_margins(control.frd(f(omega), omega))``, but at each iterate the loop
    itself instead of the FRD's spline of the grid, which python-control evaluates point by
    point in Python (0.3-1.7 s per call on a loaded 2-core machine, against ~2 ms here; the
    figures agree to 1e-9, tests/test_tuning_cascade.py). The stability margin ``sm`` is not
    computed (no caller uses it).
    """
    from scipy.optimize import brentq

    resp = f(omega)

    def at(w: float) -> complex:
        return complex(f(np.array([w]))[0])

    arg = np.angle(-resp)
    widx = np.nonzero(np.diff(np.sign(arg)))[0]
    widx = widx[np.real(resp[widx]) <= 0]
    w180 = np.array([brentq(lambda w: float(np.angle(-at(w))), omega[i], omega[i + 1]) for i in widx])
    r180 = f(w180) if len(w180) else np.zeros(0, dtype=complex)
    widx = np.nonzero(np.diff(np.sign(np.abs(resp) - 1.0)))[0]
    wcs = np.array([brentq(lambda w: abs(at(w)) - 1.0, omega[i], omega[i + 1]) for i in widx])
    rc = f(wcs) if len(wcs) else np.zeros(0, dtype=complex)
    with np.errstate(all="ignore"):  # |L| = 0 is fine: infinite GM
        gms = 1.0 / np.abs(r180)
    pms = np.remainder(np.angle(rc, deg=True), 360.0) - 180.0
    gm, wpc = math.inf, math.nan
    if gms.shape[0] and not np.isinf(gms).all():
        with np.errstate(all="ignore"):
            k = int(np.nonzero(np.abs(np.log(gms)) == np.min(np.abs(np.log(gms))))[0][0])
        gm, wpc = float(gms[k]), float(w180[k])
    pm, wgc = math.inf, math.nan
    if pms.shape[0]:
        k = int(np.nonzero(np.abs(pms) == np.amin(np.abs(pms)))[0][0])
        pm, wgc = float(pms[k]), float(wcs[k])
    ms = float(np.max(1.0 / np.abs(1.0 + resp)))
    dm = math.radians(pm) / wgc if wgc and math.isfinite(wgc) and wgc > 0 else math.inf
    return CascadeMargins(GM=gm, PM_deg=pm, wc=wgc, w180=wpc, DM_s=float(dm), Ms=ms)


@lru_cache(maxsize=4096)
def _margins_cached(p: RatePlant, g: CascadeGains, form: CascadeForm, angle: bool, discrete: bool) -> CascadeMargins:
    response = discrete_loop_response if discrete else loop_response
    omega = _default_grid(form)
    if discrete:
        omega = omega[omega < math.pi * form.loop_hz * (1 - 1e-9)]
    return _stability_margins(lambda w: response(p, g, form, w, angle=angle), omega)


def margins(rate_plant: RatePlant | Mapping[str, float], g: CascadeGains, form: CascadeForm, *, angle: bool = True,
            discrete: bool = False, method: Literal["exact", "frd"] = "exact") -> CascadeMargins:
    """Gain/phase/delay margins and Ms of the cascade on ``rate_plant``.

    On 4000 log-spaced frequencies from 0.1 rad/s to the Nyquist rate ``π loop_hz``.

    Parameters
    ----------
    rate_plant : RatePlant or mapping
        ``b0``, ``a0``, ``L``.
    g : CascadeGains
    form : CascadeForm
    angle : bool, optional
        ``False``: the rate loop alone. Default True.
    discrete : bool, optional
        Margins of :func:`discrete_loop_response` (the simulated loop, every sample of delay)
        instead of :func:`loop_response`. Default False.
    method : {"exact", "frd"}, optional
        ``"exact"`` (cached per gain set): python-control's frequency-data algorithm on the
        exact response; ``"frd"``: ``control.stability_margins(control.frd(...))`` itself
        (its spline; ~100x slower), kept as the reference. Default "exact".

    Returns
    -------
    CascadeMargins
        Stability is not decided here (no Nyquist count): the caller takes it from GM > 1,
        PM > 0 and :func:`settles`.
    """
    p = RatePlant.of(rate_plant)
    if method == "exact":
        return _margins_cached(p, g, form, bool(angle), bool(discrete))
    if method != "frd":
        raise SpecError(f"method must be 'exact' or 'frd', got {method!r}")
    import control

    omega = _default_grid(form)
    if discrete:
        omega = omega[omega < math.pi * form.loop_hz * (1 - 1e-9)]
    resp = (discrete_loop_response if discrete else loop_response)(p, g, form, omega, angle=angle)
    gm, pm, _sm, wpc, wgc, _wms = control.stability_margins(control.frd(resp, omega))
    ms = float(np.max(1.0 / np.abs(1.0 + resp)))
    dm = float(math.radians(pm) / wgc) if wgc and math.isfinite(wgc) and wgc > 0 else math.inf
    return CascadeMargins(GM=float(gm), PM_deg=float(pm), wc=float(wgc), w180=float(wpc), DM_s=dm, Ms=ms)


# --- simulation -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CascadeResponse:
    """A simulated test at the loop rate: time ``t`` s, raw command ``r`` rad, angle ``y`` rad,
    output ``u`` (normalized), body rate ``rate`` rad/s."""

    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    rate: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {"t": self.t, "r": self.r, "y": self.y, "u": self.u, "rate": self.rate}


@lru_cache(maxsize=64)
def _shaped_command(n: int, dt: float, amplitude: float, t_step: float, t_back: float | None, input_tc: float,
                    accel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ArduPilot's input shaper (open loop: the same for every gain set): command, target, target rate."""
    from tuning.cascade_loop import sqrt_controller  # numba: imported where a loop is run, not with the CLI

    r, tgt_a, rate_a = np.zeros(n), np.zeros(n), np.zeros(n)
    tgt = tgt_rate = 0.0
    for k in range(n):
        tk = k * dt
        cmd = amplitude if (amplitude and tk >= t_step and (t_back is None or tk < t_back)) else 0.0
        r[k] = cmd
        if input_tc > 0:  # desired rate toward the command with time constant input_tc, accel-limited
            want = sqrt_controller(cmd - tgt, 1.0 / input_tc, accel, dt)
            step = accel * dt
            tgt_rate = min(max(want, tgt_rate - step), tgt_rate + step)
            tgt += tgt_rate * dt
        else:
            tgt, tgt_rate = cmd, 0.0
        tgt_a[k], rate_a[k] = tgt, tgt_rate
    for a in (r, tgt_a, rate_a):
        a.setflags(write=False)
    return r, tgt_a, rate_a


def _alpha(f_hz: float, dt: float) -> float:
    return 1.0 if f_hz <= 0 else dt / (dt + 1.0 / (2 * math.pi * f_hz))


def simulate(rate_plant: RatePlant | Mapping[str, float], g: CascadeGains, form: CascadeForm, *, t_end: float,
             amplitude: float = 0.0, t_step: float = 0.0, t_back: float | None = None, dist: float = 0.0,
             t_dist: float | None = None, t_off: float | None = None) -> CascadeResponse:
    """The firmware's loop at its loop rate on the rate plant: an angle command step and a torque step.

    Parameters
    ----------
    rate_plant : RatePlant or mapping
        ``b0``, ``a0``, ``L``; the plant is held and discretised (ZOH), the delay rounded to periods.
    g : CascadeGains
    form : CascadeForm
    t_end : float
        Length, s (samples at ``0, T, ..., t_end``).
    amplitude : float, optional
        Angle command from ``t_step`` to ``t_back`` (s; ``None``: to the end), rad. Default 0.
    dist, t_dist, t_off : float, optional
        Torque step added to the plant input (output units) from ``t_dist`` to ``t_off``.

    Returns
    -------
    CascadeResponse

    Raises
    ------
    LoopDivergedError
        The angle leaves ±10 rad or is not finite.

    Notes
    -----
    A compact step-by-step loop: 4 ms of CPU for a 5 s test at 400 Hz (the input shaper, open
    loop, is computed once per test and cached). A linear path (impulse responses and FFT
    convolution where no limit acts) gave the same samples to 1e-15 at 3.6 ms and was dropped.
    """
    p = RatePlant.of(rate_plant)
    if not (math.isfinite(t_end) and t_end > 0):
        raise SpecError(f"t_end must be a duration > 0 s, got {t_end!r}")
    return _simulate_loop(p, g, form, t_end, amplitude, t_step, t_back, dist, t_dist, t_off)


def _simulate_loop(p: RatePlant, g: CascadeGains, form: CascadeForm, t_end: float, amplitude: float,
                   t_step: float, t_back: float | None, dist: float, t_dist: float | None,
                   t_off: float | None) -> CascadeResponse:
    """:func:`simulate` step by step (every nonlinearity of the firmware's loop)."""
    from tuning.cascade_loop import step_loop  # numba: imported where a loop is run, not with the CLI

    dt = form.dt
    n = round(t_end / dt) + 1
    nd = max(0, round(p.L / dt))
    ad = math.exp(-p.a0 * dt)
    bd = p.b0 * (1 - ad) / p.a0 if p.a0 != 0 else p.b0 * dt
    sqrt_loop = form.angle_loop == "sqrt"
    accel = g.accel_max if g.accel_max > 0 else math.inf
    lo, hi = form.sqrt_accel_clamp
    sq_accel = min(max(accel / 2.0, lo), hi) if g.accel_max > 0 else 0.0
    if sqrt_loop:
        r, tgt_a, tgt_rate_a = _shaped_command(n, dt, float(amplitude), float(t_step), t_back, float(g.input_tc),
                                               float(accel))
    else:  # the command applied as a step
        r, _, _ = _shaped_command(n, dt, float(amplitude), float(t_step), t_back, 0.0, math.inf)
        tgt_a, tgt_rate_a = r, np.zeros(n)
    at, ae, adf = _alpha(g.filt_target_hz, dt), _alpha(g.filt_error_hz, dt), _alpha(g.filt_d_hz, dt)
    bq = _biquad(g.filt_gyro_hz, form.loop_hz)
    b_0, b_1, b_2, a_1, a_2 = (bq[0][0], bq[0][1], bq[0][2], bq[1][1], bq[1][2]) if bq else (1.0, 0.0, 0.0, 0.0, 0.0)
    t = np.arange(n) * dt
    dmask = np.zeros(n)
    if t_dist is not None and dist:
        dmask[(t >= t_dist) & ((t < t_off) if t_off is not None else True)] = dist
    y, u, w = np.zeros(n), np.zeros(n), np.zeros(n)
    al = p.lag_alpha(dt)
    pq = _biquad(p.filter_hz, form.loop_hz, "filter_hz")  # the plant's measured-rate filter, on its input (LTI: same)
    gyro = np.array([b_0, b_1, b_2, a_1, a_2])
    plant_filter = np.array([pq[0][0], pq[0][1], pq[0][2], pq[1][1], pq[1][2]] if pq else [1.0, 0.0, 0.0, 0.0, 0.0])
    # K multiplies P, I and D (1.0 * x is exact: ArduPilot's sums are unchanged); D on the measurement is -D
    kd = (-1.0 if form.d_on_measurement else 1.0) * g.K * g.D
    # writable copies: the shaper's cached arrays are read-only, and numba compiles one signature
    diverged = step_loop(int(n), float(dt), int(nd), float(ad), float(bd), bool(sqrt_loop), float(sq_accel),
                         np.array(tgt_a, dtype=float), np.array(tgt_rate_a, dtype=float), dmask, float(at), float(ae),
                         float(adf), gyro, bq is not None, plant_filter, pq is not None, float(al), float(g.K * g.P),
                         float(g.K * g.I), float(kd), float(g.FF), float(g.imax), float(g.rate_max), float(g.ang_p),
                         bool(form.d_on_measurement), bool(form.integrate_first), float(form.integral_rate_scale),
                         y, u, w)
    if diverged >= 0:
        raise LoopDivergedError("the loop diverges (unstable with these settings)")
    return CascadeResponse(t=t, r=np.array(r), y=y, u=u, rate=w)


@lru_cache(maxsize=1024)
def _settles_cached(p: RatePlant, g: CascadeGains, form: CascadeForm, t_end: float) -> bool:
    try:
        sim = simulate(p, g, form, t_end=t_end, amplitude=math.radians(3.0), t_step=0.1, t_back=1.0,
                       dist=0.02, t_dist=1.5, t_off=2.0)
    except LoopDivergedError:
        return False
    tail = sim.t > t_end - 1.0
    return bool(np.max(np.abs(sim.rate[tail])) < math.radians(0.5) and np.max(np.abs(sim.y[tail])) < math.radians(0.1))


def settles(rate_plant: RatePlant | Mapping[str, float], g: CascadeGains, form: CascadeForm, *,
            t_end: float = 4.0) -> bool:
    """Whether the loop comes to rest after a 3 deg step (0.1-1 s) and a 0.02 torque step (1.5-2 s).

    An unstable loop does not always diverge in :func:`simulate`: the output clips at ±1 into
    a limit cycle. Resting means |rate| < 0.5 deg/s and |angle| < 0.1 deg over the last second
    of ``t_end`` (s, default 4). Cached per gain set.
    """
    return _settles_cached(RatePlant.of(rate_plant), g, form, float(t_end))


def linear_band(g: CascadeGains, form: CascadeForm) -> float:
    """Angle error below which the angle loop is linear, rad (sqrt controller or rate limit)."""
    if form.angle_loop == "sqrt":
        if g.accel_max <= 0:
            return math.inf
        lo, hi = form.sqrt_accel_clamp
        return min(max(g.accel_max / 2.0, lo), hi) / g.ang_p**2
    return g.rate_max / g.ang_p if g.ang_p > 0 else math.inf


# --- mapping a design onto the form -------------------------------------------------------------------
@dataclass
class CascadeMapping:
    """A design mapped onto a form: the gains, how well they match, and why not better."""

    gains: CascadeGains
    fit_error: float  # max relative |C - C_y|/|C_y| over the matched band
    band: tuple[float, float]  # rad/s
    notes: list[str] = field(default_factory=list)


def _cy(pid: Mapping[str, float], s: np.ndarray) -> np.ndarray:
    """The design's feedback controller ``C_y(s) = Kp(1 + 1/(Ti s) + Td s/(N Td s + 1)) F(s)``."""
    kp, ti, td, n, alpha, tau = pid["Kp"], pid["Ti"], pid["Td"], pid["N"], pid["alpha"], pid["tau"]
    d = td * s / (n * td * s + 1.0) if td > 0 else 0.0
    return kp * (1.0 + 1.0 / (ti * s) + d) * (alpha * s + 1.0) / (tau * s + 1.0)


def map_design(pid: Mapping[str, float], current: CascadeGains, form: CascadeForm, *, wc: float,
               bounds: Mapping[str, tuple[float, float]], ang_p_grid: int = 91, envelope_rad: float | None = None,
               target: Callable[[np.ndarray], np.ndarray] | None = None,
               names: Mapping[str, str] | None = None) -> CascadeMapping:
    """Map a 2-DOF PID design's ``C_y`` (angle loop) onto the form's angle P and rate P/I/D.

    For each angle P on a grid the controller is linear in the stored ``(P, I, D)`` (``K``
    and the filters fixed), so they are a bounded linear least-squares fit of ``C_y`` over
    ``[wc/10, 3 wc]`` with weight ``1/|C_y|``; the angle P with the smallest residual is kept.
    ``FF`` is set to 0 (set-point weights are not expressible on the feedback path).

    Parameters
    ----------
    pid : mapping
        PID2DOF fields of the design on the angle plant (``Kp`` in output per rad).
    current : CascadeGains
        The settings now on the vehicle (``K``, filters, limits kept unless said below).
    form : CascadeForm
    wc : float
        The design's gain crossover, rad/s.
    bounds : mapping
        ``(lo, hi)`` of ``ang_p``, ``P``, ``I``, ``D`` (required) and of the tunable filters
        (``filt_d_hz``, ``filt_error_hz``) and ``accel_max`` (rad/s²) where the form sets them.
    ang_p_grid : int, optional
        Points of the angle-P grid. Default 91.
    envelope_rad : float or None, optional
        Largest angle error expected. ``"sqrt"`` forms raise ``accel_max`` (up to its bound) so
        the sqrt controller stays linear there; a note says where the loop is not linear.
    target : callable or None, optional
        ``target(omega)``: the controller response to match instead of ``C_y``. Default None.
    names : mapping or None, optional
        Firmware parameter names of the fields, for the notes. Default the field names.

    Returns
    -------
    CascadeMapping
    """
    from scipy.optimize import lsq_linear

    if not (math.isfinite(wc) and wc > 0):
        raise SpecError(f"wc must be a crossover frequency > 0 rad/s, got {wc!r}")
    missing = [k for k in ("ang_p", "P", "I", "D") if k not in bounds]
    if missing:
        raise SpecError(f"bounds lack {missing}")
    if ang_p_grid < 1:
        raise SpecError(f"ang_p_grid must be >= 1, got {ang_p_grid!r}")
    label = dict(names or {})
    w = np.logspace(math.log10(wc / 10.0), math.log10(3.0 * wc), 120)
    s = 1j * w
    want = _cy(pid, s) if target is None else np.asarray(target(w))
    weight = 1.0 / np.abs(want)
    box = ([bounds["P"][0], bounds["I"][0], bounds["D"][0]], [bounds["P"][1], bounds["I"][1], bounds["D"][1]])
    notes: list[str] = []
    g0 = replace(current, FF=0.0)
    if "filt_d_hz" in form.tunable and pid["Td"] > 0:  # the design's derivative filter N*Td, as a cut-off
        lo, hi = bounds.get("filt_d_hz", (0.0, math.inf))
        g0 = replace(g0, filt_d_hz=float(np.clip(1.0 / (2 * math.pi * pid["N"] * pid["Td"]), lo, hi)))
    flte_min = 3.0 * wc / (2 * math.pi)  # an error filter below 3x the crossover costs the phase the design needs
    if "filt_error_hz" in form.tunable and 0 < current.filt_error_hz < flte_min:
        g0 = replace(g0, filt_error_hz=float(min(flte_min, bounds.get("filt_error_hz", (0.0, math.inf))[1])))
    if g0.filt_error_hz != current.filt_error_hz:
        notes.append(f"{label.get('filt_error_hz', 'filt_error_hz')} raised from {current.filt_error_hz:g} to "
                     f"{g0.filt_error_hz:.3g} Hz (below 3x the crossover {wc:.3g} rad/s it costs the phase the "
                     "design needs)")
    best = None
    for K in np.linspace(bounds["ang_p"][0], bounds["ang_p"][1], ang_p_grid):
        cp, ci, cd, _ = _basis(replace(g0, ang_p=float(K)), form, s)
        cols = np.stack([cp, ci, cd], axis=1) * (s * weight)[:, None]  # C = s × rate return
        A = np.vstack([cols.real, cols.imag])
        b = np.concatenate([(want * weight).real, (want * weight).imag])
        sol = lsq_linear(A, b, bounds=box, method="bvls")
        if best is None or sol.cost < best[0] - 1e-15:  # the angle P whose bounded fit is best
            best = (float(sol.cost), float(K), sol.x, cols)
    assert best is not None
    _, K, x, cols = best
    P, I, D = np.clip(x, box[0], box[1])  # noqa: E741 - bvls may land a rounding error outside a bound
    err = float(np.max(np.abs(cols @ np.array([P, I, D]) - want * weight)))  # worst relative error in the band
    gains = replace(g0, ang_p=K, P=float(P), I=float(I), D=float(D))
    if envelope_rad is not None and linear_band(gains, form) < envelope_rad:
        if form.angle_loop == "sqrt":
            need = envelope_rad * K**2 * 2.0  # before the /2 of the sqrt controller
            cap = bounds.get("accel_max", (0.0, math.inf))[1]
            gains = replace(gains, accel_max=float(max(min(need, cap), current.accel_max)))
        if linear_band(gains, form) < envelope_rad:
            band = math.degrees(linear_band(gains, form))
            why = (f"accel clamp {math.degrees(form.sqrt_accel_clamp[1]):.0f} deg/s²" if form.angle_loop == "sqrt"
                   else f"rate limit {math.degrees(gains.rate_max):.0f} deg/s")
            kind = "sqrt controller" if form.angle_loop == "sqrt" else "angle loop"
            notes.append(f"{kind} linear only for angle errors below {band:.2f} deg "
                         f"({label.get('ang_p', 'ang_p')} {K:.3g}, {why}): larger errors see a lower gain")
    if err > 0.05:
        notes.append(f"the cascade matches C_y only within {err:.0%} over {w[0]:.3g}-{w[-1]:.3g} rad/s")
    return CascadeMapping(gains=gains, fit_error=err, band=(float(w[0]), float(w[-1])), notes=notes)


# --- refining mapped gains on the firmware's own loop ----------------------------------------------------
@dataclass(frozen=True)
class RefineLimits:
    """The bounds :func:`refine` holds on the firmware's loop (discrete, at the loop rate).

    Parameters
    ----------
    ms_max : float
        Largest ``max|S|`` (> 1).
    pm_min_deg : float
        Smallest phase margin, deg.
    gm_min : float
        Smallest (upper) gain margin factor (>= 1).
    dm_min_s : float
        Smallest delay margin, s.
    noise_max : float or None
        Largest noise gain (:func:`noise_gain`, output per rad/s of gyro noise); ``None``: none.
    iae_max : float or None
        Largest set-point IAE of the simulated test (rad·s per rad); ``None``: none.
    overshoot_max : float or None
        Largest overshoot of the simulated test's step, percent of the step; ``None``: none.
    """

    ms_max: float
    pm_min_deg: float
    gm_min: float = 1.0
    dm_min_s: float = 0.0
    noise_max: float | None = None
    iae_max: float | None = None
    overshoot_max: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ms_max) and self.ms_max > 1):
            raise SpecError(f"ms_max must be a finite number > 1, got {self.ms_max!r}")
        if not (math.isfinite(self.pm_min_deg) and 0 <= self.pm_min_deg < 90):
            raise SpecError(f"pm_min_deg must be in [0, 90) deg, got {self.pm_min_deg!r}")
        if not (math.isfinite(self.gm_min) and self.gm_min >= 1):
            raise SpecError(f"gm_min must be a factor >= 1, got {self.gm_min!r}")
        if not (math.isfinite(self.dm_min_s) and self.dm_min_s >= 0):
            raise SpecError(f"dm_min_s must be >= 0 s, got {self.dm_min_s!r}")


@dataclass(frozen=True)
class TestShape:
    """The test :func:`refine` scores: a set-point step of ``amplitude`` rad held ``hold`` s, level ``back`` s, then
    a torque step of ``dist`` (output units) held ``disturb`` s; starts after ``lead`` s."""

    amplitude: float = math.radians(10.0)
    hold: float = 1.5
    back: float = 1.5
    dist: float = 0.05
    disturb: float = 2.5
    lead: float = 0.1

    @classmethod
    def of_plan(cls, plan: Any, dist: float | None = None) -> TestShape:
        """The shape of a vehicle's step plan: its ``amplitude``, ``hold``, ``back`` and ``disturb`` where it has
        them (else the defaults above), and ``|dist|`` when given and nonzero (else the default)."""
        shape = {k: float(getattr(plan, k)) for k in ("amplitude", "hold", "back", "disturb") if hasattr(plan, k)}
        if dist:
            shape["dist"] = abs(float(dist))
        return cls(**shape)

    def run(self, p: RatePlant, g: CascadeGains, form: CascadeForm) -> tuple[float, float, float]:
        """``(IAE, IAE_d, overshoot %)`` of the test on ``p``, as ``assistant.evaluation.measure`` defines them.

        IAE of ``r - y`` per rad of ``amplitude`` from the step to the torque step (up and back), IAE_d
        per output unit of ``dist`` from the torque step to its end, overshoot over the step part.
        """
        from tuning.performance import window_indices

        t_back = self.lead + self.hold
        t_dist = t_back + self.back
        t_off = t_dist + self.disturb
        sim = simulate(p, g, form, t_end=t_off, amplitude=self.amplitude, t_step=self.lead, t_back=t_back,
                       dist=self.dist, t_dist=t_dist, t_off=t_off)
        e = sim.r - sim.y
        sp = (sim.t >= self.lead) & (sim.t < t_dist)
        dd = (sim.t >= t_dist) & (sim.t < t_off)
        iae = window_indices(sim.t[sp], e[sp], sim.u[sp], t0=self.lead, scale=abs(self.amplitude)).IAE
        iae_d = window_indices(sim.t[dd], e[dd], sim.u[dd], t0=t_dist, scale=self.dist).IAE
        a = abs(self.amplitude)
        over = max(0.0, float(np.max(math.copysign(1.0, self.amplitude) * (sim.y[sp] - self.amplitude))) / a * 100.0)
        return float(iae), float(iae_d), over


def noise_gain(rate_plant: RatePlant | Mapping[str, float], g: CascadeGains, form: CascadeForm,
               omega: np.ndarray | None = None) -> float:
    """``max|C_ω S|``: the output per rad/s of gyro noise at its worst frequency (closed loop).

    ``C_ω`` is the controller from the measured rate to ``-u`` (rate P, I, the D term with its
    filter, the angle loop's share), ``S`` the sensitivity of :func:`discrete_loop_response`.
    On ``omega`` (rad/s; default a 600-point grid to the Nyquist rate).
    """
    p = RatePlant.of(rate_plant)
    w = _quick_grid(form) if omega is None else np.asarray(omega, dtype=float)
    s = 1j * w
    c = _rate_return(g, form, s)
    ell = discrete_loop_response(p, g, form, w)
    return float(np.max(np.abs(c / (1.0 + ell))))


@lru_cache(maxsize=8)
def _quick_grid_cached(loop_hz: float) -> np.ndarray:
    w = np.logspace(math.log10(0.3), math.log10(math.pi * loop_hz * 0.999), 600)
    w.setflags(write=False)
    return w


def _quick_grid(form: CascadeForm) -> np.ndarray:
    return _quick_grid_cached(float(form.loop_hz))


def _quick_margins(p: RatePlant, g: CascadeGains, form: CascadeForm) -> tuple[float, float, float, float]:
    """``(Ms, PM deg, GM, DM s)`` of the discrete loop on the 600-point grid, crossings interpolated (for search)."""
    w = _quick_grid(form)
    ell = discrete_loop_response(p, g, form, w)
    ms = float(np.max(1.0 / np.abs(1.0 + ell)))
    mag = np.abs(ell)
    pm = dm = math.inf
    cross = np.nonzero(np.diff(np.sign(mag - 1.0)))[0]
    for i in cross:
        f = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        z = ell[i] + f * (ell[i + 1] - ell[i])
        wc = w[i] + f * (w[i + 1] - w[i])
        pmi = float(np.remainder(np.angle(z, deg=True), 360.0) - 180.0)
        if abs(pmi) < abs(pm):
            pm, dm = pmi, math.radians(pmi) / wc
    gm = math.inf
    ph = np.angle(-ell)
    for i in np.nonzero(np.diff(np.sign(ph)))[0]:
        if np.real(ell[i]) > 0 or abs(ph[i] - ph[i + 1]) > math.pi:
            continue
        f = ph[i] / (ph[i] - ph[i + 1])
        gmi = 1.0 / abs(ell[i] + f * (ell[i + 1] - ell[i]))
        if abs(math.log(gmi)) < abs(math.log(gm)) if math.isfinite(gm) else True:
            gm = gmi
    return ms, pm, gm, dm


@dataclass
class Refined:
    """:func:`refine`'s result: the gains, their test figures on the nominal plant and the worst margins."""

    gains: CascadeGains
    IAE: float
    IAE_d: float
    overshoot_pct: float
    Ms: float
    PM_deg: float
    GM: float
    noise: float
    feasible: bool
    start: str
    evaluations: int

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in ("IAE", "IAE_d", "overshoot_pct", "Ms", "PM_deg", "GM", "noise",
                                          "feasible", "start", "evaluations")}
        d["gains"] = self.gains.to_dict()
        return d


def refine(rate_plant: RatePlant | Mapping[str, float], starts: Mapping[str, CascadeGains], form: CascadeForm, *,
           limits: RefineLimits, bounds: Mapping[str, tuple[float, float]], test: TestShape = TestShape(),
           plants: tuple[RatePlant | Mapping[str, float], ...] = (), reference: tuple[float, float] | None = None,
           max_evals: int = 300) -> Refined:
    """The angle P and rate P/I/D that do the firmware's own test best within ``limits``, from ``starts``.

    The design's controller is mapped onto the cascade only approximately (no set-point weights, a
    fit of ``C_y`` within some percent), so its predicted figures are not the cascade's. This
    searches the cascade itself: minimise ``IAE_d/IAE_d0 + IAE/IAE0`` of the simulated test
    (:class:`TestShape`, ``reference`` = ``(IAE0, IAE_d0)``, default the first start's) with Ms,
    PM, GM, DM and the noise gain held on the nominal plant and every one of ``plants`` (e.g. the
    corners of the identified box), and the set-point IAE at most ``limits.iae_max``. Nelder-Mead
    in the logarithms of ``(ang_p, P, I, D)`` inside ``bounds`` with a penalty, from each start;
    ``K``, filters and limits are the starts'.

    Parameters
    ----------
    rate_plant : RatePlant or mapping
        The identified rate plant.
    starts : mapping
        Name -> gains to start from (e.g. "mapped", "current").
    form : CascadeForm
    limits : RefineLimits
    bounds : mapping
        ``(lo, hi)`` of ``ang_p``, ``P``, ``I``, ``D``; a bound of 0 below is taken as 1e-6 (logs).
    test : TestShape, optional
    plants : tuple, optional
        Further rate plants the margins must hold on. Default ().
    reference : (float, float) or None, optional
        ``(IAE0, IAE_d0)`` the objective is normalised by. Default the first start's figures.
    max_evals : int, optional
        Function evaluations per start. Default 300.

    Returns
    -------
    Refined
        The best feasible point found (``feasible`` False: none met the limits; the least violating).
        Its Ms/PM/GM are :func:`margins` (the full grid) at the worst plant.
    """
    from scipy.optimize import minimize

    if not starts:
        raise SpecError("starts must name at least one gain set")
    missing = [k for k in ("ang_p", "P", "I", "D") if k not in bounds]
    if missing:
        raise SpecError(f"bounds lack {missing}")
    if max_evals < 1:
        raise SpecError(f"max_evals must be >= 1, got {max_evals!r}")
    p0 = RatePlant.of(rate_plant)
    every = (p0, *(RatePlant.of(q) for q in plants))
    keys = ("ang_p", "P", "I", "D")
    lo = np.log([max(bounds[k][0], 1e-6) for k in keys])
    hi = np.log([max(bounds[k][1], 1e-6) if math.isfinite(bounds[k][1]) else 1e6 for k in keys])
    first = next(iter(starts.values()))
    if reference is None:
        iae0, iaed0, _ = test.run(p0, first, form)
    else:
        iae0, iaed0 = reference
    evals = 0

    def gains_of(x: np.ndarray, base: CascadeGains) -> CascadeGains:
        v = np.exp(np.clip(x, lo, hi))
        return replace(base, ang_p=float(v[0]), P=float(v[1]), I=float(v[2]), D=float(v[3]))

    def score(g: CascadeGains) -> tuple[float, float, tuple[float, float, float]]:
        """(objective, violation, (IAE, IAE_d, overshoot))."""
        nonlocal evals
        evals += 1
        viol = 0.0
        for q in every:
            ms, pm, gm, dm = _quick_margins(q, g, form)
            if not (math.isfinite(ms) and pm > 0 and gm > 1):
                return math.inf, math.inf, (math.inf, math.inf, math.inf)
            viol += max(0.0, ms / limits.ms_max - 1.0) + max(0.0, (limits.pm_min_deg - pm) / 90.0)
            viol += max(0.0, 1.0 - gm / limits.gm_min) + max(0.0, (limits.dm_min_s - dm) / max(limits.dm_min_s, 1e-3))
        if limits.noise_max is not None:
            viol += max(0.0, noise_gain(p0, g, form, _quick_grid(form)) / limits.noise_max - 1.0)
        try:
            figs = test.run(p0, g, form)
        except LoopDivergedError:
            return math.inf, math.inf, (math.inf, math.inf, math.inf)
        if limits.iae_max is not None:
            viol += max(0.0, figs[0] / limits.iae_max - 1.0)
        if limits.overshoot_max is not None:
            viol += max(0.0, figs[2] - limits.overshoot_max) / 100.0
        return figs[1] / iaed0 + figs[0] / iae0, viol, figs

    best: tuple[float, float, CascadeGains, str, tuple[float, float, float]] | None = None
    for name, base in starts.items():
        x0 = np.clip(np.log([max(getattr(base, k), 1e-6) for k in keys]), lo, hi)

        def f(x: np.ndarray, base: CascadeGains = base) -> float:
            obj, viol, _ = score(gains_of(x, base))
            return obj + 100.0 * viol if math.isfinite(obj) else 1e9

        res = minimize(f, x0, method="Nelder-Mead",
                       options={"maxfev": max_evals, "xatol": 1e-3, "fatol": 1e-4, "initial_simplex": None})
        for x in (res.x, x0):
            g = gains_of(np.asarray(x), base)
            obj, viol, figs = score(g)
            cand = (viol, obj, g, name, figs)
            if best is None or (cand[0], cand[1]) < (best[0], best[1]):
                best = cand
    assert best is not None
    viol, _obj, g, name, figs = best
    worst = max((margins(q, g, form, discrete=True) for q in every), key=lambda m: m.Ms)
    pm = min(margins(q, g, form, discrete=True).PM_deg for q in every)
    gm = min(margins(q, g, form, discrete=True).GM for q in every)
    return Refined(gains=g, IAE=figs[0], IAE_d=figs[1], overshoot_pct=figs[2], Ms=float(worst.Ms), PM_deg=float(pm),
                   GM=float(gm), noise=noise_gain(p0, g, form), feasible=bool(viol <= 1e-9), start=name,
                   evaluations=evals)
