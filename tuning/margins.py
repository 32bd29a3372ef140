"""Robustness margins of the loop ``L(jw) = PID_y(jw) F(jw) G(jw) e^{-jwL}`` with the true delay.

The rational part's frequency response comes from python-control; the delay enters
exactly as ``e^{-jwL}`` (no Padé). Crossover frequencies are bracketed on a dense
grid and refined with ``scipy.optimize.brentq``.

Gain margins (see docs/tuning.md): at each phase crossover ``w_k`` (L(jw_k) real
and negative) the loop gain may be scaled by ``k = 1/|L(jw_k)|`` before a closed-loop
pole crosses the axis. ``gm_lower`` is the largest such k below 1 (how far the gain
may be *reduced*, the binding one for open-loop unstable and double-integrating
plants), ``gm_upper`` the smallest above 1 (how far it may be *raised*). ``gm_paper``
is the paper's GM column: ``1/|L|`` at the lowest-frequency phase crossover.
Closed-loop stability is decided by the Nyquist criterion on the delayed loop.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import asdict, dataclass

import numpy as np

from identification.models import PlantModel
from tuning.pid import PID2DOF

__all__ = ["Margins", "loop_margins", "loop_stability", "loop_ms", "loop_frequency_response", "DEFAULT_QUANTIZATION_DEG"]

#: Encoder resolution of the paper's hover rig (Section VI), deg.
DEFAULT_QUANTIZATION_DEG = 0.04
_GRID_POINTS = 5000


@dataclass(frozen=True)
class Margins:
    """Margins and noise figures of one loop (all with the true delay).

    Attributes
    ----------
    stable : bool
        Closed loop stable (Nyquist criterion, delay included).
    rhp_closed_loop_poles : int
        Closed-loop poles in the right half-plane (Nyquist count).
    gm_lower, gm_upper : float
        Gain reduction / increase factors to instability (``gm_lower`` 0 when the
        loop tolerates any reduction, ``gm_upper`` inf when any increase).
    gm_paper : float
        ``1/|L|`` at the lowest phase crossover (the paper's GM column), nan if none.
    pm_deg : float
        Smallest phase margin over the gain crossovers, deg (inf if |L| never crosses 1).
    wc : float
        Gain crossover of the smallest phase margin, rad/s.
    dm_s : float
        Delay margin ``min PM_i/w_i`` in s (0 if a PM is negative).
    ms : float
        Maximum sensitivity ``max |1/(1 + L)|``.
    noise_gain : float
        ``max |C_y S|``: measurement noise to control effort (V/rad on the rig).
    hf_gain : float
        High-frequency gain of ``C_y = PID_y F`` (V/rad): the jump in u per jump in y.
    effort_noise_V : float
        ``hf_gain`` times one quantization step of the sensor (V).
    quantization_deg : float
        The quantization step used, deg.
    mt : float
        Maximum complementary sensitivity ``max |L/(1 + L)|``.
    """

    stable: bool
    rhp_closed_loop_poles: int
    gm_lower: float
    gm_upper: float
    gm_paper: float
    pm_deg: float
    wc: float
    dm_s: float
    ms: float
    noise_gain: float
    hf_gain: float
    effort_noise_V: float
    quantization_deg: float
    mt: float = math.nan

    @property
    def gm_lower_db(self) -> float:
        """Lower gain margin in dB (negative: a reduction; -inf when any reduction is tolerated)."""
        return 20.0 * math.log10(self.gm_lower) if self.gm_lower > 0 else -math.inf

    @property
    def gm_upper_db(self) -> float:
        """Upper gain margin in dB (inf when any increase is tolerated)."""
        return 20.0 * math.log10(self.gm_upper) if math.isfinite(self.gm_upper) else math.inf

    def to_dict(self) -> dict:
        return asdict(self)


def _loop_parts(model: PlantModel, pid: PID2DOF):
    import control

    # Transfer functions evaluate vectorised (Horner) on the whole grid at once.
    K = control.tf(pid.feedback_ss())
    return K, control.series(K, control.tf(model.num, model.den))


def _characteristic_band(Lr, model: PlantModel, poles=None) -> tuple[float, float]:
    poles = Lr.poles() if poles is None else poles
    freqs = [abs(p) for p in np.concatenate([poles, Lr.zeros()]) if abs(p) > 1e-12]
    if model.L > 0:
        freqs.append(1.0 / model.L)
    if not freqs:
        freqs = [1.0]
    return min(freqs), max(freqs)


def loop_frequency_response(model: PlantModel, pid: PID2DOF, omega=None):
    """``(omega, L(j omega))`` of the loop with the true delay; default grid spans the loop's band.

    Parameters
    ----------
    model : PlantModel
    pid : PID2DOF
    omega : array_like or None, optional
        Frequencies in rad/s. Default: 500 log-spaced points, two decades around the band.

    Returns
    -------
    (ndarray, ndarray)
    """
    _, Lr = _loop_parts(model, pid)
    if omega is None:
        w_min, w_max = _characteristic_band(Lr, model)
        omega = np.logspace(math.log10(w_min) - 2.0, math.log10(w_max) + 1.0, 500)
    omega = np.asarray(omega, dtype=float)
    return omega, np.asarray(Lr(1j * omega)).ravel() * np.exp(-1j * omega * model.L)


def _loop_on_grid(model: PlantModel, pid: PID2DOF):
    """The loop's parts and ``L(jw)`` on the margins' grid (the band +- 4 decades, 5000 points)."""
    K, Lr = _loop_parts(model, pid)
    poles = Lr.poles()  # python-control's common-denominator roots: computed once, used twice
    w_min, w_max = _characteristic_band(Lr, model, poles)
    omega = np.logspace(math.log10(w_min) - 4.0, math.log10(w_max) + 4.0, _GRID_POINTS)
    Lrj = np.asarray(Lr(1j * omega)).ravel()
    return K, Lr, poles, w_min, omega, Lrj * np.exp(-1j * omega * model.L)


def loop_stability(model: PlantModel, pid: PID2DOF) -> tuple[bool, float]:
    """``(stable, Ms)`` exactly as :func:`loop_margins` gives them, without the crossover refinements.

    For screening many candidate controllers (the ude-opt seeds): about half the cost.
    """
    _, Lr, poles, w_min, _, Lj = _loop_on_grid(model, pid)
    return _nyquist_rhp_count(Lr, model.L, w_min, poles) == 0, float(np.max(np.abs(1.0 / (1.0 + Lj))))


def loop_ms(model: PlantModel, pid: PID2DOF) -> float:
    """Ms exactly as :func:`loop_margins` gives it, without the Nyquist count (a quarter of the cost)."""
    Lj = _loop_on_grid(model, pid)[-1]
    return float(np.max(np.abs(1.0 / (1.0 + Lj))))


def loop_margins(model: PlantModel, pid: PID2DOF, *, quantization_deg: float = DEFAULT_QUANTIZATION_DEG) -> Margins:
    """Margins of the 2-DOF PID ``pid`` on ``model`` with the true delay.

    Parameters
    ----------
    model : PlantModel
        The plant ``G(s) e^{-Ls}``.
    pid : PID2DOF
        Must be proper (``alpha > 0`` needs ``tau > 0``).
    quantization_deg : float, optional
        Sensor quantization step in deg for ``effort_noise_V``. Default 0.04 (the paper's encoders).

    Returns
    -------
    Margins
    """
    from scipy.optimize import brentq

    K, Lr, poles, w_min, omega, Lj = _loop_on_grid(model, pid)
    L = model.L
    Kj = np.asarray(K(1j * omega)).ravel()

    num, den = [float(c) for c in Lr.num[0][0]], [float(c) for c in Lr.den[0][0]]

    def loop(w: float) -> complex:
        s = 1j * w
        return _horner(num, s) / _horner(den, s) * cmath.exp(-s * L)

    # Gain crossovers |L| = 1.
    logmag = np.log(np.abs(Lj))
    pms, dms, wcs = [], [], []
    for i in np.nonzero(np.sign(logmag[:-1]) != np.sign(logmag[1:]))[0]:
        w = brentq(lambda x: math.log(abs(loop(x))), omega[i], omega[i + 1], xtol=1e-12, rtol=1e-10)
        pm = math.degrees(np.angle(-loop(w)))
        pms.append(pm)
        wcs.append(w)
        dms.append(math.radians(pm) / w if pm > 0 else 0.0)
    if pms:
        k = int(np.argmin(pms))
        pm_deg, wc, dm_s = pms[k], wcs[k], min(dms)
    else:
        pm_deg, wc, dm_s = math.inf, math.nan, math.inf

    # Phase crossovers: Im L = 0 with Re L < 0. Only those that can set a margin are refined:
    # every one with |L| >= 1 (candidates for gm_lower), the two largest |L| < 1 (gm_upper)
    # and the lowest-frequency one (the paper's GM); the delay makes the rest dense and moot.
    # (With the delay there are thousands of brackets: selected with numpy, not a Python loop.)
    im = Lj.imag
    idx = np.nonzero(np.sign(im[:-1]) != np.sign(im[1:]))[0]
    brackets = idx[(Lj.real[idx] < 0) | (Lj.real[idx + 1] < 0)]
    mag = np.abs(Lj[brackets])
    below_one = brackets[mag < 1.0]
    small = below_one[np.argsort(-mag[mag < 1.0], kind="stable")[:2]]
    chosen = sorted(set(brackets[mag >= 1.0].tolist() + small.tolist() + brackets[:1].tolist()))
    gains = []
    for i in chosen:
        w = brentq(lambda x: loop(x).imag, omega[i], omega[i + 1], xtol=1e-12, rtol=1e-10)
        val = loop(w)
        if val.real < 0:
            gains.append(1.0 / abs(val))
    below = [g for g in gains if g < 1.0]
    above = [g for g in gains if g > 1.0]
    gm_lower = max(below) if below else 0.0
    gm_upper = min(above) if above else math.inf
    gm_paper = gains[0] if gains else math.nan

    S = 1.0 / (1.0 + Lj)
    hf = pid.hf_gain
    q_rad = math.radians(quantization_deg)
    z = _nyquist_rhp_count(Lr, L, w_min, poles)
    return Margins(
        stable=z == 0,
        rhp_closed_loop_poles=z,
        gm_lower=float(gm_lower),
        gm_upper=float(gm_upper),
        gm_paper=float(gm_paper),
        pm_deg=pm_deg,
        wc=wc,
        dm_s=dm_s,
        ms=float(np.max(np.abs(S))),
        noise_gain=float(np.max(np.abs(Kj * S))),
        hf_gain=hf,
        effort_noise_V=hf * q_rad,
        quantization_deg=quantization_deg,
        mt=float(np.max(np.abs(Lj * S))),
    )


def _horner(coeffs: list, s: complex) -> complex:
    """``numpy.polyval(coeffs, s)`` at one point, in Python complex arithmetic.

    brentq evaluates the loop ~150 times per :func:`loop_margins`; numpy's per-call array set-up
    cost ten times the arithmetic there.
    """
    y = 0j
    for c in coeffs:
        y = y * s + c
    return y


def _nyquist_rhp_count(Lr, L: float, w_min: float, poles=None) -> int:
    """Closed-loop RHP poles Z = P - winding of 1 + L(s) along the indented imaginary axis.

    The contour runs up the imaginary axis with a small half-circle into the right
    half-plane around poles at the origin (so they count as stable), closed by a large
    arc on which the strictly proper loop vanishes. Poles on the imaginary axis other
    than at the origin are not handled (none of Table 1's plants has them with a PID).
    """
    poles = Lr.poles() if poles is None else poles
    P = int(np.sum(poles.real > 1e-9 * max(1.0, np.max(np.abs(poles)))))
    eps = w_min * 1e-4
    # Large enough radius: the loop must be small there (the first candidate where it is, else the last).
    w_his = np.array([10.0 ** (math.log10(max(w_min, 1e-12)) + decades + 4) for decades in range(4, 14)])
    small = np.nonzero(np.abs(np.asarray(Lr(1j * w_his)).ravel()) < 1e-3)[0]
    w_hi = float(w_his[small[0] if len(small) else -1])
    axis = 1j * np.logspace(math.log10(eps), math.log10(w_hi), 12000)
    theta = np.linspace(-math.pi / 2, math.pi / 2, 1001)
    arc = eps * np.exp(1j * theta[1:-1])
    f_up = 1.0 + np.asarray(Lr(axis)).ravel() * np.exp(-axis * L)
    f_arc = 1.0 + np.asarray(Lr(arc)).ravel() * np.exp(-arc * L)
    # The loop has real coefficients: 1 + L(-jw) is the conjugate of 1 + L(jw) (half the evaluations).
    f = np.concatenate([np.conj(f_up[::-1]), f_arc, f_up])
    phase = np.unwrap(np.angle(f))
    winding = (phase[-1] - phase[0]) / (2 * math.pi)
    return int(round(P - winding))
