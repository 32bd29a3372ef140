"""``ude-opt``: the UDE 2-DOF PID with its free choices optimized for load disturbances.

Minimizes the load-disturbance ``IAE_d`` of the loop **with the true delay** over the
free parameters (MIGO-style, Åström–Hägglund; Garpinger, Hägglund & Åström 2014),
subject to (docs/tuning.md, "ude-opt"):

- ``Ms = max|S| <= ms_max`` (frequency response on a log grid, the peak refined by a
  parabola in log frequency); Mt is reported;
- the noise gain ``max|C_y S|`` times the sensor step ``q`` at most ``noise_max_V``;
- ``PM >= pm_min``, ``DM >= dm_min`` (at the gain crossovers of the grid) and both gain
  margins (the Nyquist curve keeps off the real segment ``[-gm_min, -1/gm_min]``);
- all of them at every corner of a ``(b0, L)`` box when one is given (robust mode).

Two parameterizations, in turn: the **Table 1 row** (T and the reference-model
coefficients that shape the feedback, N, and the lead F's alpha and tau where the row
has one), then **free feedback gains** (Kp, Ti, Td, N, alpha, tau) in the same 2-DOF
structure starting from the first optimum; the better is kept and named. The set-point
weights beta, gamma are then fitted so that the set-point response follows the user's
reference model (delayed by L), with the peak effort of the commanded step bounded.
Solver: ``scipy.optimize.minimize(method="SLSQP")`` on log-parameters; IAE_d comes from
the loop discretised at a step dividing L (ZOH plant, Tustin controller, exact delay),
filtered by ``scipy.signal.lfilter``. Every claim is re-checked afterwards with
:func:`tuning.margins.loop_margins` (5000-point grid, Nyquist stability); if the check
finds a constraint exceeded, the bound is tightened by the excess and the solve repeated.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from identification.models import PlantModel
from tuning.errors import SpecError
from tuning.pid import PID2DOF
from tuning.reference import ReferenceModel

__all__ = ["OptimizeResult", "optimize_feedback", "fit_setpoint", "box_corners", "RELAXATION_ORDER"]

#: Relaxation ladder when nothing meets the constraints: (noise cap factor, Ms bound).
#: The noise cap is relaxed first, then Ms up to 2.0 (docs/tuning.md).
RELAXATION_ORDER = ((1.0, None), (2.0, None), (4.0, None), (10.0, None), (10.0, 1.6), (10.0, 1.8), (10.0, 2.0),
                    (math.inf, 2.0))
_GRID = 240
_SLACK = 1e-3  # relative tolerance of a constraint at the optimum
#: Finite-difference step in log-parameters: above the grid-refinement noise of the peaks (~1e-7).
_FD_STEP = 1e-5
#: Multi-start: SLSQP iterations from every seed, then the best this many run to convergence.
_SCREEN_ITER = 4
_FINALISTS = 2


def single_threaded_blas(fn):
    """Run ``fn`` with BLAS limited to one thread (``threadpoolctl``).

    SLSQP's subproblems are tall and thin (thousands of sampled constraints by a few parameters):
    BLAS threads only contend for the two cores, and a threaded reduction rounds differently, so
    the solver's path (and the design) would depend on the machine's core count.
    """
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper


def box_corners(model: PlantModel, box, unmodelled=None) -> list[tuple[str, Any]]:
    """The nominal model and the four corners of a ``((b0_lo, b0_hi), (L_lo, L_hi))`` box.

    With an :class:`tuning.unmodelled.Unmodelled` bound that has a lag, each of them also divided
    by ``(lag s + 1)`` (named ``"<corner>+lag"``): the worst process the bound admits there. With its
    ``reference`` (a richer fit), that plant too (``"reference"``).
    """
    out: list[tuple[str, Any]] = [("nominal", model)]
    if box is not None:
        (b_lo, b_hi), (l_lo, l_hi) = box
        for bn, b in (("b0_lo", b_lo), ("b0_hi", b_hi)):
            for ln, L in (("L_lo", l_lo), ("L_hi", l_hi)):
                out.append((f"{bn},{ln}", replace(model, b0=float(b), L=max(float(L), 0.0))))
    if unmodelled is not None and unmodelled.lag_s is not None:
        from tuning.unmodelled import perturbed

        out += [(f"{name}+lag", perturbed(m, unmodelled.lag_s, f"{name}+lag", lag_in_delay=unmodelled.lag_in_delay))
                for name, m in list(out)]
    if unmodelled is not None and unmodelled.reference is not None:
        out.append(("reference", unmodelled.reference_plant()))
    return out


def _controller_poly(p: PID2DOF) -> tuple[np.ndarray, np.ndarray]:
    """``PID_y F`` as (num, den), highest power first."""
    Kp, Ti, Td = p.Kp, p.Ti, p.Td
    if Td > 0:
        Tf = p.N * Td
        num = Kp * np.array([Ti * (Tf + Td), Ti + Tf, 1.0])
        den = np.array([Ti * Tf, Ti, 0.0])
    else:
        num, den = Kp * np.array([Ti, 1.0]), np.array([Ti, 0.0])
    if p.tau > 0 or p.alpha > 0:
        num, den = np.convolve(num, [p.alpha, 1.0]), np.convolve(den, [p.tau, 1.0])
    return num, den


def controller_response(p: PID2DOF, w: np.ndarray) -> np.ndarray:
    """``PID_y(jw) F(jw)`` of eq. (17) with the filter of eq. (38)."""
    s = 1j * w
    c = p.Kp * (1.0 + 1.0 / (p.Ti * s))
    if p.Td > 0:
        c = c + p.Kp * p.Td * s / (p.N * p.Td * s + 1.0)
    if p.tau > 0 or p.alpha > 0:
        c = c * (p.alpha * s + 1.0) / (p.tau * s + 1.0)
    return c


def refined_peaks(mag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``mag`` (rows, grid; uniform log w): the grid maximum refined, and the grid index it is at.

    Every local maximum is refined, not only the largest grid value: past a delay's first crossover ``|S|`` and
    ``|C S|`` have narrow peaks (``|1 + L|`` passing close to 0) that the grid can straddle below a broad one.
    The parabola through a maximum and its neighbours is fitted to ``1/mag^2`` (``|1 + L|^2``, smooth at its
    minimum), which is exact to 0.1 % where one through ``mag`` itself misses a narrow peak by several %.
    """
    best, k = mag.max(axis=1), np.argmax(mag, axis=1)
    if mag.shape[1] < 3:
        return k, best
    y = 1.0 / np.maximum(mag, 1e-150) ** 2
    y0, y1, y2 = y[:, :-2], y[:, 1:-1], y[:, 2:]
    curv = y2 - 2.0 * y1 + y0
    loc = (mag[:, 1:-1] >= mag[:, :-2]) & (mag[:, 1:-1] >= mag[:, 2:]) & (curv > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        # (floored: the parabola through 0 is |1 + L| ~ 0 between grid points)
        v = np.where(loc, np.maximum(y1 - (y2 - y0) ** 2 / (8.0 * curv), 1e-12 * y1), np.inf)
    j = np.argmin(v, axis=1)
    refined = 1.0 / np.sqrt(v[np.arange(v.shape[0]), j])
    better = refined > best
    return np.where(better, j + 1, k), np.where(better, refined, best)


def _peak_at(mag: np.ndarray) -> tuple[int, float]:
    """:func:`refined_peaks` of one response: ``(grid index, peak)``."""
    k, v = refined_peaks(mag[None, :])
    return int(k[0]), float(v[0])


def _peak(w: np.ndarray, mag: np.ndarray) -> float:
    """Grid maximum of ``mag`` refined at every local maximum (:func:`refined_peaks`)."""
    return _peak_at(mag)[1]


def _peaks(mag: np.ndarray) -> np.ndarray:
    """The refined peak of each row of ``mag`` (corners, grid) at once (the solver's hot path)."""
    return refined_peaks(mag)[1]


def plant_response(model: PlantModel, w: np.ndarray) -> np.ndarray:
    """``P(jw) e^{-jwL}`` of ``model`` on ``w`` (rad/s): Horner on the coefficients (a python-control TF call costs
    ~150 us each time)."""
    s = 1j * np.asarray(w, dtype=float)
    return np.polyval(model.num, s) / np.polyval(model.den, s) * np.exp(-s * model.L)


@dataclass
class _Corner:
    name: str
    model: PlantModel
    w: np.ndarray
    P: np.ndarray  # P(jw) e^{-jwL}
    tf: object = None  # python-control TransferFunction of the rational part
    band: object = None  # grid indices where the pointwise constraints are imposed

    @functools.cached_property
    def nyquist_constants(self):
        """The plant's part of :func:`nyquist_stable` (see :func:`_nyquist_constants`), computed once."""
        return _nyquist_constants(self.model)

    def response(self, w: np.ndarray) -> np.ndarray:
        """P(jw) e^{-jwL} off the grid (:func:`plant_response`)."""
        return plant_response(self.model, w)


@dataclass
class _CornerSet:
    """The corners stacked for the solver's hot path: one shared grid, ``P`` of shape (corners, grid)."""

    w: np.ndarray
    P: np.ndarray
    band: np.ndarray

    logw: list = field(default_factory=list)
    W: np.ndarray | None = None  # |W(jw)| of a multiplicative unmodelled-dynamics weight on the grid, or None
    gain_max: float | None = None  # with W: |P_true/P| <= gain_max (the lens of tuning.unmodelled), or None
    phase_lag_max: float | None = None  # with W: arg(P_true/P) >= -phase_lag_max, or None
    dc_noise: np.ndarray = field(default_factory=lambda: np.zeros(1))  # per corner 1/|P(0)|: |C S(w -> 0)| with integral action
    # per corner (column vectors, shape (corners, 1)): its Ms and noise bounds over the nominal's (1: the same bound;
    # inf: none, the corners other than the process when the reference is the process)
    ms_scale: np.ndarray = field(default_factory=lambda: np.ones((1, 1)))
    noise_scale: np.ndarray = field(default_factory=lambda: np.ones((1, 1)))
    # per corner (shape (corners, 1)): the weight's set is taken about it (False: the reference that is the process)
    weighted: np.ndarray = field(default_factory=lambda: np.ones((1, 1), dtype=bool))

    @classmethod
    def of(cls, corners: list, unmodelled=None, scales: dict | None = None) -> "_CornerSet":
        w, band = corners[0].w, corners[0].band
        if np.array_equal(band, np.arange(len(w))):
            band = slice(None)  # the whole grid: views, not fancy-index copies
        W = None if unmodelled is None else unmodelled.weight_mag(w)
        dc = np.array([abs(float(c.model.den[-1]) / float(c.model.num[-1])) if c.model.num[-1] != 0 else 0.0
                       for c in corners])
        g = None if unmodelled is None or W is None else unmodelled.gain_max
        ph = None if unmodelled is None or W is None else unmodelled.phase_lag_max
        sc = scales or {}
        ms_scale = np.array([[sc.get(c.name, (1.0, 1.0))[0]] for c in corners], dtype=float)
        noise_scale = np.array([[sc.get(c.name, (1.0, 1.0))[1]] for c in corners], dtype=float)
        weighted = np.ones((len(corners), 1), dtype=bool)
        if process_index(corners, unmodelled):
            # The reference is the process: the Ms and noise bounds are on it alone (module doc of
            # tuning.unmodelled), and the weight's set is about the model, not the process.
            others = np.array([[c.name != "reference"] for c in corners])
            ms_scale = np.where(others, np.inf, ms_scale)
            noise_scale = np.where(others, np.inf, noise_scale)
            weighted = others
        return cls(w, np.stack([c.P for c in corners]), band, [math.log(v) for v in w], W, g, ph, dc, ms_scale,
                   noise_scale, weighted)

    def return_difference(self, Lj: np.ndarray) -> np.ndarray:
        """The worst ``|1 + L z|`` over the weight's lens per corner on the band (``|1 + L|`` at an unweighted
        corner; needs ``W`` and ``gain_max`` or ``phase_lag_max``)."""
        from tuning.unmodelled import worst_return

        if self.W is None:
            raise ValueError("return_difference needs the weight W")
        Lb = Lj[:, self.band]
        D = worst_return(Lb, self.W[self.band], self.gain_max, self.phase_lag_max)
        return D if self.weighted.all() else np.where(self.weighted, D, np.abs(1.0 + Lb))


#: The Ms (and worst case over the weight's set) a corner without an Ms bound of its own is held below: its
#: stability with a guard band (``|1 + L z| >= 0.01``) that the sampled grid and the solver's steps keep.
STABILITY_MS = 100.0


def process_index(corners: list, unmodelled) -> int:
    """Index in ``corners`` (``(name, plant)`` pairs or :class:`_Corner`) of the plant the Ms and noise bounds and
    the objective are on: the ``"reference"`` when the unmodelled bound declares it the process
    (``Unmodelled.reference_is_process``), else 0 (the model)."""
    if unmodelled is None or not getattr(unmodelled, "reference_is_process", False):
        return 0
    names = [c.name if isinstance(c, _Corner) else c[0] for c in corners]
    return names.index("reference")


_REFINE = 16


def _rhp_poles(model: PlantModel) -> int:
    """Open-loop RHP poles of the plant (the PID adds none)."""
    poles = np.roots(np.trim_zeros(np.asarray(model.den, dtype=float), "f"))
    return int(np.sum(poles.real > 1e-9 * max(1.0, float(np.max(np.abs(poles), initial=0.0)))))


def _wrap(x: float) -> float:
    return float((x + math.pi) % (2.0 * math.pi) - math.pi)


def nyquist_stable(p: PID2DOF, c: "_Corner", Lj: np.ndarray | None = None) -> bool | None:
    """Closed-loop stability of ``p`` on corner ``c`` by the Nyquist count on the corner's grid.

    ``Z = P - N`` with ``N`` the winding of ``1 + L`` along the imaginary axis (indented into
    the right half-plane around the origin), as :func:`tuning.margins.loop_margins` counts it
    on its dense contour; here the grid covers the band, the low-frequency end is the
    asymptote ``c0 / s^m`` (the PID's integrator and the plant's) and above the grid
    ``|L| < 1`` is required, so a whole evaluation costs one pass over the grid. The pointwise
    constraints keep the curve off ``-1`` only at the points evaluated; an optimizer step can
    jump across it (an unstable plant then loses its one encirclement), which this catches.
    Returns None when the grid's end is not yet small enough to decide.
    """
    if Lj is None:
        Lj = controller_response(p, c.w) * c.P
    return _nyquist_rows(p, [c], Lj[None, :])[0]


def _nyquist_constants(model: PlantModel):
    """``(P, m, num0, den0)`` of the Nyquist count: open-loop RHP poles, poles at the origin (PID's
    integrator included) and the lowest non-zero coefficients; None with a zero at the origin."""
    den = np.trim_zeros(np.asarray(model.den, dtype=float), "f")
    num = np.trim_zeros(np.asarray(model.num, dtype=float), "f")
    m_plant = len(den) - len(np.trim_zeros(den, "b"))
    den_nz = np.trim_zeros(den, "b")
    if num.size == 0 or num[-1] == 0.0:
        return None  # a zero at the origin: the asymptote below is not the plant's
    return _rhp_poles(model), 1 + m_plant, num[-1], den_nz[-1]


def _nyquist_rows(p: PID2DOF, corners: list, Lj: np.ndarray) -> list:
    """:func:`nyquist_stable` for each row of ``Lj`` (one corner each): one unwrap for all of them.

    The plant's constants are computed once per corner (they cost more than the count itself).
    """
    ph = np.unwrap(np.angle(1.0 + Lj), axis=-1)
    out: list[bool | None] = []
    for j, c in enumerate(corners):
        k = c.nyquist_constants
        if abs(Lj[j, -1]) > 0.5 or k is None:
            out.append(None)
            continue
        rhp, m, num0, den0 = k
        c0 = (p.Kp / p.Ti) * num0 / den0
        theta0 = math.atan2(0.0, c0) - m * math.pi / 2.0
        d_pos = _wrap(float(ph[j, 0]) - theta0) + float(ph[j, -1] - ph[j, 0]) - float(np.angle(1.0 + Lj[j, -1]))
        winding = (2.0 * d_pos - m * math.pi) / (2.0 * math.pi)
        out.append(abs(rhp - winding) < 0.25)
    return out


def _refined_peak(p: PID2DOF, c: _Corner, mag: np.ndarray, kind: str) -> float:
    """Peak of |S| (``"S"``) or |C S| (``"CS"``) refined on a fine grid between the grid neighbours."""
    k, est = _peak_at(mag)
    if not 0 < k < len(mag) - 1:
        return est
    w = np.geomspace(c.w[k - 1], c.w[k + 1], _REFINE)
    C = controller_response(p, w)
    S = 1.0 / (1.0 + C * c.response(w))
    fine = np.abs(S) if kind == "S" else np.abs(C * S)
    return float(max(mag[k], _peak(w, fine)))  # (the fine grid's own parabola refines it further)


@dataclass(frozen=True)
class Limits:
    """The numeric bounds the solver enforces (after relaxation)."""

    ms_max: float
    noise_max_V: float  # inf: no cap
    pm_min_deg: float
    dm_min_s: float
    gm_min: float
    q_rad: float
    gm_margin: float = 0.01  # distance the Nyquist curve keeps from the GM segment on the grid


def _crossing_margins(w: np.ndarray, Lj: np.ndarray, lm: np.ndarray) -> tuple[float, float]:
    """Smallest PM (deg) and DM (s) over the gain crossovers of one corner's grid (interpolated in log w)."""
    pm, dm = _crossings([math.log(v) for v in w], Lj[None, :], lm[None, :])
    return pm[0], dm[0]


def _crossings(logw: list, Lj: np.ndarray, lm: np.ndarray) -> tuple[list, list]:
    """:func:`_crossing_margins` for each row of ``Lj`` (``lm = log|Lj|``), the crossovers found for all rows at once.

    Scalar arithmetic per crossover (``math.atan2`` is what ``np.angle`` computes, bit for bit).
    """
    sg = np.sign(lm)
    rows, cols = np.nonzero(sg[:, :-1] != sg[:, 1:])
    n = Lj.shape[0]
    pm, dm = [math.inf] * n, [math.inf] * n
    if len(rows) == 0:
        return pm, dm
    re, im = Lj.real, Lj.imag
    for j, i in zip(rows.tolist(), cols.tolist()):
        a, b = float(lm[j, i]), float(lm[j, i + 1])
        f = a / (a - b)
        wc = math.exp(logw[i] + f * (logw[i + 1] - logw[i]))
        ph0 = math.atan2(-float(im[j, i]), -float(re[j, i]))
        ph1 = math.atan2(-float(im[j, i + 1]), -float(re[j, i + 1]))
        if abs(ph1 - ph0) > math.pi:
            ph1 += -2 * math.pi * math.copysign(1.0, ph1 - ph0)
        ph = ph0 + f * (ph1 - ph0)
        pm[j] = min(pm[j], math.degrees(ph))
        dm[j] = min(dm[j], ph / wc if ph > 0 else ph)
    return pm, dm


def _gm_distance(Lj: np.ndarray, lim: Limits) -> np.ndarray:
    """Distance of the Nyquist points from the real segment ``[-gm_min, -1/gm_min]``."""
    lo, hi = -lim.gm_min, -1.0 / lim.gm_min
    x, y = Lj.real, Lj.imag
    dx = np.where(x < lo, lo - x, np.where(x > hi, x - hi, 0.0))
    return np.hypot(dx, y)


def _figures(p: PID2DOF, c: _Corner, lim: Limits) -> dict:
    """Ms, Mt, noise gain, PM, DM and the distance to the GM segment on the corner's grid (peaks refined)."""
    C = controller_response(p, c.w)
    Lj = C * c.P
    S = 1.0 / (1.0 + Lj)
    ms = _refined_peak(p, c, np.abs(S), "S")
    mt = _peak(c.w, np.abs(Lj * S))
    noise = max(_refined_peak(p, c, np.abs(C * S), "CS"), _hf(p))
    pm, dm = _crossing_margins(c.w, Lj, np.log(np.abs(Lj)))
    return {"Ms": ms, "Mt": mt, "noise_gain": noise, "PM_deg": pm, "DM_s": dm,
            "gm_segment": float(np.min(_gm_distance(Lj, lim)))}


def _constraints(p: PID2DOF, cs: "_CornerSet", lim: Limits) -> tuple[np.ndarray, np.ndarray]:
    """The solver's constraint vector (>= 0 when met), all corners at once, and the loop ``L(jw)`` per corner.

    Per corner, in order: the Ms, noise and GM-segment bounds at every grid point of the band
    (a semi-infinite constraint sampled, which is smooth where ``max`` over frequency is not),
    the high-frequency noise gain, then PM and DM. The refined peaks of :func:`_figures` are not
    needed here (the pointwise bounds replace them), so the hot path evaluates the controller
    once on the shared grid and broadcasts it over the corners' precomputed plant responses.
    """
    C = controller_response(p, cs.w)
    Lj = C * cs.P  # (corners, grid)
    S = 1.0 / (1.0 + Lj)
    aS = np.abs(S)
    aCS = np.abs(C * S)
    hf = _hf(p)
    lm = np.log(np.abs(Lj))
    band = cs.band
    nc = Lj.shape[0]
    ms_lim = np.minimum(lim.ms_max * cs.ms_scale, STABILITY_MS)  # (corners, 1): each corner's bounds
    noise_lim = lim.noise_max_V * cs.noise_scale
    # A multiplicative weight W: the worst case over |Delta| <= |W| is |S|/(1 - |W T|) (and |C S| likewise).
    if cs.W is not None and (cs.gain_max is not None or cs.phase_lag_max is not None):
        # the lens: 1 - |S| (1/Ms + ...) - ... with |1 + L| - |W L| replaced by the worst return difference D,
        # i.e. |S| (D - 1/Ms) >= 0 (the disk's form exactly when D = |1 + L| - |W L|)
        aSb = aS[:, band]
        D = cs.return_difference(Lj)
        parts = [aSb * D - aSb / ms_lim]
        if math.isfinite(lim.noise_max_V):
            parts.append(aSb * D - aCS[:, band] * lim.q_rad / noise_lim)
    else:
        wt = 0.0 if cs.W is None else (cs.W * np.abs(Lj * S) * cs.weighted)[:, band]
        parts = [1.0 - aS[:, band] / ms_lim - wt]
        if math.isfinite(lim.noise_max_V):
            parts.append(1.0 - aCS[:, band] * lim.q_rad / noise_lim - wt)
    if math.isfinite(lim.noise_max_V):
        parts.append(1.0 - hf * lim.q_rad / noise_lim)
        dc = 1.0 - cs.dc_noise * lim.q_rad / noise_lim[:, 0]
        if np.any(dc < -_SLACK * 0.1):
            # Below the grid: the integral action's |C S(0)| = 1/|P(0)| exceeds the cap whatever the gains
            # (a loop slowed under the grid would hide it); within the tolerance it is met, not a row.
            parts.append(dc[:, None])
    parts.append(np.minimum(_gm_distance(Lj[:, band], lim) - lim.gm_margin, 1.0))
    scal = np.empty((nc, 2 if lim.dm_min_s > 0 else 1))
    pms, dms = _crossings(cs.logw, Lj, lm)
    for j, (pm, dm) in enumerate(zip(pms, dms)):
        scal[j, 0] = (pm - lim.pm_min_deg) / 90.0 if math.isfinite(pm) else 1.0
        if lim.dm_min_s > 0:
            scal[j, 1] = min(dm / lim.dm_min_s - 1.0, 1.0) if math.isfinite(dm) else 1.0
    parts.append(scal)
    # The peaks between grid points (a parabola through the maximum and its neighbours, as _figures
    # refines them): a narrow |S| or |C S| peak then does not slip between the sampled bounds.
    peaks = np.empty((nc, 2))
    peaks[:, 0] = 1.0 - _peaks(aS) / ms_lim[:, 0]
    peaks[:, 1] = 1.0 - _peaks(aCS) * lim.q_rad / noise_lim[:, 0] if math.isfinite(lim.noise_max_V) else 1.0
    parts.append(peaks)
    return np.concatenate(parts, axis=1).ravel(), Lj


def corner_peaks(p: PID2DOF, cs: "_CornerSet") -> tuple[np.ndarray, np.ndarray]:
    """Per corner, ``p``'s Ms and noise gain as the solver's constraints measure them: the worst case over the
    unmodelled weight's set where there is one (``1/D``, ``|C|/D`` with ``D`` the worst return difference, or
    ``|S|/(1 - |W T|)``), on the band of the shared grid, and at least the nominal peak (refined between grid points).

    Returns
    -------
    (ndarray, ndarray)
        Ms and the noise gain ``max|C S|`` per corner (``inf`` where the worst case reaches -1).
    """
    C = controller_response(p, cs.w)
    Lj = C * cs.P
    S = 1.0 / (1.0 + Lj)
    aS, aCS = np.abs(S), np.abs(C * S)
    band = cs.band
    with np.errstate(divide="ignore", invalid="ignore"):
        if cs.W is not None and (cs.gain_max is not None or cs.phase_lag_max is not None):
            D = cs.return_difference(Lj)
            ms_wc = np.where(D > 0, 1.0 / D, np.inf)
            ng_wc = np.where(D > 0, np.abs(C[band]) / D, np.inf)
        elif cs.W is not None:
            wt = (cs.W * np.abs(Lj * S) * cs.weighted)[:, band]
            ms_wc = np.where(wt < 1, aS[:, band] / (1.0 - wt), np.inf)
            ng_wc = np.where(wt < 1, aCS[:, band] / (1.0 - wt), np.inf)
        else:
            ms_wc, ng_wc = aS[:, band], aCS[:, band]
    ms = np.maximum(np.max(ms_wc, axis=1), _peaks(aS))
    ng = np.maximum(np.maximum(np.max(ng_wc, axis=1), _peaks(aCS)), _hf(p))
    return ms, ng


def _hf(p: PID2DOF) -> float:
    d = (1.0 + 1.0 / p.N) if p.Td > 0 else 1.0
    lead = p.alpha / p.tau if p.tau > 0 else 1.0
    return abs(p.Kp) * d * lead


def _slack(fig: dict, lim: Limits) -> float:
    """Smallest relative slack of the summary figures (< 0: a bound exceeded)."""
    out = [1.0 - fig["Ms"] / lim.ms_max, (fig["PM_deg"] - lim.pm_min_deg) / 90.0 if math.isfinite(fig["PM_deg"]) else 1.0,
           fig["gm_segment"] - lim.gm_margin]
    if math.isfinite(lim.noise_max_V):
        out.append(1.0 - fig["noise_gain"] * lim.q_rad / lim.noise_max_V)
    if lim.dm_min_s > 0 and math.isfinite(fig["DM_s"]):
        out.append(fig["DM_s"] / lim.dm_min_s - 1.0)
    return min(out)


# --- IAE_d of the sampled loop -----------------------------------------------------------------

class _DisturbanceSim:
    """Unit input-disturbance step on the nominal model, sampled at ``dt`` (divides L), via lfilter."""

    def __init__(self, model: PlantModel, dt: float, t_end: float):
        from scipy.signal import cont2discrete

        self.k = int(round(model.L / dt)) if model.L > 0 else 0
        self.dt = dt
        self.n = int(math.ceil(t_end / dt)) + 1
        numd, dend, _ = cont2discrete((np.asarray(model.num, float), np.asarray(model.den, float)), dt, method="zoh")
        self.Bp = np.trim_zeros(np.atleast_1d(np.squeeze(numd)), "b")
        self.Ap = np.asarray(dend, float)
        self.Bp = np.concatenate([np.zeros(len(self.Ap) - len(self.Bp)), self.Bp]) if len(self.Bp) < len(self.Ap) else self.Bp
        self.d = np.ones(self.n)
        self._tustin_basis: dict = {}

    def tustin(self, p: PID2DOF) -> tuple[np.ndarray, np.ndarray]:
        """``PID_y F`` discretised by Tustin's rule, as (b, a) in ascending powers of z^-1."""
        num, den = _controller_poly(p)
        n = len(den) - 1
        num = np.concatenate([np.zeros(n + 1 - len(num)), num])
        M = self._tustin_basis.get(n)
        if M is None:
            M = self._tustin_basis[n] = _tustin_matrix(n, self.dt)
        b, a = num[::-1] @ M, den[::-1] @ M
        return b / a[0], a / a[0]

    def response(self, p: PID2DOF) -> np.ndarray:
        Bc, Ac = self.tustin(p)
        return _path(self, Bc, Ac, self.d)

    def iae(self, p: PID2DOF) -> float:
        y = self.response(p)
        if not np.isfinite(y).all() or np.max(np.abs(y)) > 1e12:
            return math.inf
        a = np.abs(y)
        tail = a[-max(3, self.n // 20):]
        # A response still moving at the end is charged for what it leaves out.
        return float(np.sum(a) * self.dt + tail[-1] * self.n * self.dt)


def _tustin_matrix(n: int, dt: float) -> np.ndarray:
    """Row i: coefficients (ascending z^-1) of ``(2/dt)^i (1 - z^-1)^i (1 + z^-1)^(n-i)``.

    Tustin's substitution ``s = (2/dt)(1 - z^-1)/(1 + z^-1)`` of a degree-n polynomial
    ``sum c_i s^i``, times ``(1 + z^-1)^n``, is ``c @ M``: the same result as
    ``scipy.signal.bilinear``, which costs about 1 ms per call in the solver's loop.
    """
    M = np.zeros((n + 1, n + 1))
    for i in range(n + 1):
        row = np.array([1.0])
        for _ in range(i):
            row = np.convolve(row, [1.0, -1.0])
        for _ in range(n - i):
            row = np.convolve(row, [1.0, 1.0])
        M[i] = (2.0 / dt) ** i * row
    return M


# --- the parameterizations ------------------------------------------------------------------------

@dataclass
class _Param:
    """Map log-parameters x to a PID2DOF; ``bounds`` in x."""

    name: str
    names: tuple
    make: object
    bounds: list


def _table1_param(model: PlantModel, scale: float, lead: bool, deriv: bool) -> _Param:
    from tuning.table1 import table1_gains

    order = model.order

    def make(x):
        T = math.exp(x[0])
        a0m = math.exp(x[1])
        a1m = math.exp(x[2]) if order == 2 else None
        i = 3 if order == 2 else 2
        N = math.exp(x[i]) if deriv else 0.1
        pid = table1_gains(model, ReferenceModel(a0m, a1m), T, N=N, tau=0.0)
        if lead:
            alpha, ratio = math.exp(x[i + 1]), math.exp(x[i + 2])
            pid = replace(pid, alpha=alpha, tau=alpha / ratio)
        else:
            pid = replace(pid, alpha=0.0, tau=0.0)
        return pid

    w = 1.0 / scale
    b = [(math.log(scale * 1e-3), math.log(scale * 1e3)), (math.log(w * w * 1e-6 if order == 2 else w * 1e-4),
                                                            math.log(w * w * 1e4 if order == 2 else w * 1e3))]
    names = ["T", "a0m"]
    if order == 2:
        b.append((math.log(w * 1e-3), math.log(w * 1e3)))
        names.append("a1m")
    if deriv:
        b.append((math.log(0.02), math.log(2.0)))
        names.append("N")
    if lead:
        b += [(math.log(scale * 1e-2), math.log(min(5.0, scale * 20))), (0.0, math.log(10.0))]
        names += ["alpha", "lead_ratio"]
    return _Param("table1", tuple(names), make, b)


def _free_param(model: PlantModel, scale: float, sign: float, kp_ref: float, lead: bool) -> _Param:
    """Free feedback gains; the lead F only where the row has one (row 4: F = (alpha s + 1)/(tau s + 1))."""
    def make(x):
        Kp, Ti, Td, N = (math.exp(v) for v in x[:4])
        alpha, tau = 0.0, 0.0
        if lead:
            alpha = math.exp(x[4])
            tau = alpha / math.exp(x[5])
        return PID2DOF(Kp=sign * Kp, Ti=Ti, Td=Td, beta=1.0, gamma=0.0, N=N, alpha=alpha, tau=tau)

    b = [(math.log(kp_ref * 1e-3), math.log(kp_ref * 1e3)), (math.log(scale * 1e-2), math.log(scale * 1e3)),
         (math.log(scale * 1e-4), math.log(scale * 1e2)), (math.log(0.02), math.log(2.0))]
    names = ["Kp", "Ti", "Td", "N"]
    if lead:
        b += [(math.log(scale * 1e-2), math.log(min(5.0, scale * 20))), (0.0, math.log(10.0))]
        names += ["alpha", "lead_ratio"]
    return _Param("free", tuple(names), make, b)


def _pi_param(kp_ref: float, scale: float, sign: float) -> _Param:
    """Free PI gains (``Td = 0``): a rule's PI is a point of this family, not of the free PID's (``Td > 0``, where
    a derivative however small lifts the noise gain above the PI's at high frequency)."""
    def make(x):
        return PID2DOF(Kp=sign * math.exp(x[0]), Ti=math.exp(x[1]), Td=0.0, beta=1.0, gamma=0.0)

    b = [(math.log(kp_ref * 1e-3), math.log(kp_ref * 1e3)), (math.log(scale * 1e-2), math.log(scale * 1e3))]
    return _Param("pi", ("Kp", "Ti"), make, b)


def _x_of_free(p: PID2DOF, param: _Param) -> np.ndarray:
    td = p.Td if p.Td > 0 else math.exp(param.bounds[2][0]) * 10
    x = [abs(p.Kp), p.Ti, td, p.N]
    if len(param.bounds) > 4:
        alpha = p.alpha if p.alpha > 0 else math.exp(param.bounds[4][0]) * 10
        ratio = p.alpha / p.tau if (p.alpha > 0 and p.tau > 0) else 1.0
        x += [alpha, max(ratio, 1.0)]
    return np.clip(np.log(x), [b[0] for b in param.bounds], [b[1] for b in param.bounds])


@dataclass
class OptimizeResult:
    """Outcome of :func:`optimize_feedback`.

    Attributes
    ----------
    pid : PID2DOF
        Feedback part (beta = 1, gamma = 0 until :func:`fit_setpoint`).
    structure : str
        ``"table1"`` (the row's own parameters), ``"free"`` (free feedback gains), ``"pi"`` (free PI gains, from a
        PI seed) or ``"seed"`` (a feasible seed as given, where nothing optimized beat it).
    params : dict
        The optimized parameters of the kept parameterization.
    iae_d_surrogate : float
        IAE_d of the sampled loop the solver minimized (rad·s/V per unit disturbance).
    table1_iae_d, free_iae_d : float
        The optimum of each parameterization (``inf`` where none met the constraints).
    limits : Limits
        The bounds met (after relaxation).
    relaxed : list of str
        What was relaxed and by how much (empty: nothing).
    feasible : bool
        Every constraint met at every corner on the solver's grid.
    corners : dict
        Per corner: the solver-grid figures.
    binding_corner : str
    evaluations : int
    notes : list of str
    seed : str
        Name of the starting point the kept optimum came from.
    seeds : list of dict
        Every starting point at the bounds met: ``name, feasible, iae_d_sampled`` (and ``k``, a rule's detuning).
    """

    pid: PID2DOF
    structure: str
    params: dict
    iae_d_surrogate: float
    table1_iae_d: float
    free_iae_d: float
    limits: Limits
    relaxed: list
    feasible: bool
    corners: dict
    binding_corner: str
    evaluations: int
    notes: list = field(default_factory=list)
    seed: str = ""
    seeds: list = field(default_factory=list)


def crossover_scale(model: PlantModel) -> float:
    """A time scale of the loop (s): the delay, or the plant's own, for the grid and the bounds."""
    if model.L > 0:
        return model.L
    poles = np.roots(model.den)
    fast = [abs(p) for p in poles if abs(p) > 1e-9]
    return 1.0 / max(fast) if fast else 1.0 / math.sqrt(abs(model.b0))


@single_threaded_blas
def optimize_feedback(
    model: PlantModel,
    start,
    *,
    ms_max: float = 1.4,
    noise_max_V: float | None = 1.0,
    pm_min_deg: float = 30.0,
    dm_min_s: float = 0.0,
    gm_min: float = 2.0,
    quantization_deg: float = 0.04,
    box=None,
    free: bool = True,
    table1: bool = True,
    lead: bool | None = None,
    relax: bool = True,
    gm_margin: float = 0.01,
    max_iter: int = 30,
    unmodelled=None,
    families=None,
    global_stage: bool = True,
    finalists: int = _FINALISTS,
    as_robust_as: PID2DOF | None = None,
) -> OptimizeResult:
    """Minimize the IAE_d of ``model``'s loop with the true delay under the constraints (module doc).

    Parameters
    ----------
    model : PlantModel
        Nominal model; the IAE_d is minimized on it.
    start : PID2DOF, list of PID2DOF or of (name, PID2DOF)
        Starting controllers (e.g. a Table 1 design), named (unnamed ones are ``seed<i>``): the free
        gains start from each feasible one (or from each, phase 1 first, when none is feasible), the
        Table 1 row from the best free optimum.
    ms_max : float, optional
        Largest maximum sensitivity. Default 1.4.
    noise_max_V : float or None, optional
        Largest ``max|C_y S| * q``, V per sensor step; ``None`` for no cap. Default 1.
    pm_min_deg, dm_min_s, gm_min : float, optional
        Phase margin (deg), delay margin (s), gain margin factor both ways. Defaults 30, 0, 2.
    quantization_deg : float, optional
        Sensor step ``q``, deg. Default 0.04.
    box : ((float, float), (float, float)) or None, optional
        ``((b0_lo, b0_hi), (L_lo, L_hi))``: the constraints hold at its four corners too.
    free : bool, optional
        Optimize the free feedback gains. Default True.
    table1 : bool, optional
        Optimize the Table 1 row's parameters (needs a :class:`PlantModel`). Default True.
    lead : bool or None, optional
        Free gains with the lead F(s); ``None``: where the model's Table 1 row has one (row 4).
    relax : bool, optional
        Walk :data:`RELAXATION_ORDER` when nothing meets the bounds; ``False`` stops at the first
        rung (the result is then marked infeasible). Default True.
    max_iter : int, optional
        SLSQP iterations per solve. Default 30.
    unmodelled : tuning.unmodelled.Unmodelled or None, optional
        Unmodelled-dynamics bound held besides the box (its lag as extra corners, its weight as the
        worst case of Ms and noise). Default ``None``.
    families : dict or None, optional
        ``name -> (k -> PID2DOF)``: rules detuned along their family (:func:`tuning.seeds.rule_families`);
        each is matched to the bounds (:func:`tuning.seeds.match_family`) and, when feasible, seeds the
        solver. Default ``None``.
    global_stage : bool, optional
        Add the global stage's seeds (:func:`tuning.seeds.grid_seeds`). Default True.
    finalists : int, optional
        How many of the screened starts run to convergence (the best by the screening). Default 2.
    as_robust_as : PID2DOF or None, optional
        A controller (e.g. a rule's) whose own growth of Ms and noise gain from the nominal model to each
        corner (:func:`corner_peaks`) bounds the design's: corner ``j`` is held to ``ms_max K_j / K_nominal``
        (and the noise likewise), so that with ``ms_max`` and ``noise_max_V`` at its nominal figures the
        design is at least as robust as it on every corner. Default ``None``: the same bounds at every corner.

    Returns
    -------
    OptimizeResult
    """
    from scipy.optimize import minimize

    import control

    if not (isinstance(finalists, int) and finalists >= 1):
        raise SpecError(f"finalists must be an integer >= 1, got {finalists!r}")
    raw = list(start) if isinstance(start, list) else [start]
    named_in: list[tuple[str, PID2DOF]] = [s if isinstance(s, tuple) else (f"seed{i}", s) for i, s in enumerate(raw)]
    if not named_in:
        raise SpecError("optimize_feedback needs at least one starting controller")
    start = named_in[0][1]
    scale = crossover_scale(model)
    corners = []
    for name, m in box_corners(model, box, unmodelled):
        w = np.logspace(math.log10(1e-2 / scale), math.log10(1e2 / scale), _GRID)
        tf = control.tf(m.num, m.den)
        P = np.asarray(tf(1j * w)).ravel() * np.exp(-1j * w * m.L)
        band = np.nonzero((w >= 1e-2 / scale) & (w <= 1e2 / scale))[0]
        corners.append(_Corner(name, m, w, P, tf, band))
    cset = _CornerSet.of(corners, unmodelled)
    iproc = process_index(corners, unmodelled)
    if as_robust_as is not None:
        k_ms, k_ng = corner_peaks(as_robust_as, cset)
        if not (np.all(np.isfinite(k_ms)) and np.all(np.isfinite(k_ng)) and k_ng[iproc] > 0):
            raise SpecError("as_robust_as: the controller has no finite Ms or noise gain at every corner "
                            f"({', '.join(c.name for c in corners)})")
        cset = _CornerSet.of(corners, unmodelled, {c.name: (float(k_ms[j] / k_ms[iproc]), float(k_ng[j] / k_ng[iproc]))
                                                   for j, c in enumerate(corners)})
    q_rad = math.radians(quantization_deg)
    evals = 0
    # The sampled loop for IAE_d: a step dividing L, the horizon from the starting design.
    dt = scale / 8.0 if model.L > 0 else scale / 4.0
    t_end = max(12.0 * start.Ti, 60.0 * scale)
    dt = max(dt, t_end / 6000.0)
    if model.L > 0:
        dt = model.L / math.ceil(model.L / dt - 1e-9)
    sim = _DisturbanceSim(model, dt, t_end)

    def run(param: _Param, x0: np.ndarray, lim: Limits, iters: int | None = None):
        iters = max_iter if iters is None else iters
        nonlocal evals
        cache: dict = {}
        best_seen: list = [None, math.inf]  # the best feasible point evaluated (SLSQP may stop beside it)

        def evaluate_x(x):
            nonlocal evals
            key = tuple(np.round(x, 12))
            if key in cache:
                return cache[key]
            evals += 1
            try:
                pid = param.make(x)
            except SpecError:
                cache[key] = (None, 50.0, -np.ones(n_con))
                return cache[key]
            g, Lj = _constraints(pid, cset, lim)
            if any(s is False for s in _nyquist_rows(pid, corners, Lj)):
                g = np.minimum(g, -1.0)  # off the stable set: the step jumped across -1
            iae = sim.iae(pid)
            obj = math.log(iae) if math.isfinite(iae) and iae > 0 else 50.0
            cache[key] = (pid, obj, g)
            if len(g) and g.min() >= -_SLACK * 0.1 and (best_seen[0] is None or obj < best_seen[1]):
                best_seen[:] = [np.array(x, dtype=float), obj]
            return cache[key]

        n_con = len(_constraints(start, cset, lim)[0])
        if evaluate_x(x0)[2].min() < 0:
            # Phase 1: into the feasible set first (least squares of the violations), then optimize.
            def violation(x):
                g = np.minimum(np.asarray(evaluate_x(x)[2]), 0.0)
                return float(np.sum(g * g)) * 1e3

            r1 = minimize(violation, x0, method="SLSQP", bounds=param.bounds, options={"maxiter": iters, "ftol": 1e-12, "eps": _FD_STEP})
            x0 = r1.x
            if evaluate_x(x0)[2].min() < -_SLACK:
                pid, obj, g = evaluate_x(x0)
                return x0, pid, obj, float(g.min())
        res = minimize(lambda x: evaluate_x(x)[1], x0, method="SLSQP", bounds=param.bounds,
                       constraints=[{"type": "ineq", "fun": lambda x: np.asarray(evaluate_x(x)[2])}],
                       options={"maxiter": iters, "ftol": 1e-6, "eps": _FD_STEP})
        x = res.x
        pid, obj, g = evaluate_x(x)
        if best_seen[0] is not None and (g.min() < -_SLACK * 0.1 or best_seen[1] < obj):
            x = best_seen[0]
            pid, obj, g = evaluate_x(x)
        return x, pid, obj, float(g.min()) if len(g) else 0.0

    base_noise = math.inf if noise_max_V is None else float(noise_max_V)
    relaxed: list[str] = []
    best = None
    structure_iae = {"table1": math.inf, "free": math.inf}
    for noise_factor, ms_relaxed in (RELAXATION_ORDER if relax else RELAXATION_ORDER[:1]):
        lim = Limits(ms_max=max(ms_max, ms_relaxed or ms_max), noise_max_V=base_noise * noise_factor,
                     pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, q_rad=q_rad, gm_margin=gm_margin)
        candidates: list[tuple] = []  # (structure, param or None for a seed as given, x, pid, log IAE_d, seed name)
        sign = math.copysign(1.0, start.Kp)
        if lead is None:
            lead = model.structure.table1_row == 4
        pool = _seed_pool(named_in, families, global_stage, cset, corners, lim, scale, sign, abs(start.Kp), sim)
        seed_log = [{**{k: v for k, v in e.items() if k != "pid"}, "gains": e["pid"].to_dict()} for e in pool]
        if free:
            # Free gains first, from every given seed (phase 1 pulls an infeasible one in) and every matched
            # rule and grid point: the best also seeds the Table 1 row.
            # Multi-start in two stages: a few iterations from each, then the best `finalists` run to convergence.
            param2 = _free_param(model, scale, sign, abs(start.Kp), lead)
            short: list[tuple] = []
            for e in pool:
                x, pid, obj, gmin = run(param2, _x_of_free(e["pid"], param2), lim, _SCREEN_ITER)
                short.append((gmin < -_SLACK, obj, len(short), x, e["name"]))
            short.sort(key=lambda r: r[:3])
            for _, _, _, x0, name in short[:finalists]:
                x, pid, obj, gmin = run(param2, x0, lim)
                if pid is not None and gmin >= -_SLACK:
                    candidates.append(("free", param2, x, pid, obj, name))
                    structure_iae["free"] = min(structure_iae["free"], math.exp(obj))
            # A PI seed (a rule's PI) is optimized as a PI too: the free PID cannot reach Td = 0.
            for e in pool:
                if e["feasible"] and e["pid"].Td == 0.0 and e["pid"].Kp != 0.0 and not lead:
                    param_pi = _pi_param(abs(start.Kp), scale, sign)
                    x0 = np.clip(np.log([abs(e["pid"].Kp), e["pid"].Ti]), [b[0] for b in param_pi.bounds],
                                 [b[1] for b in param_pi.bounds])
                    x, pid, obj, gmin = run(param_pi, x0, lim)
                    if pid is not None and gmin >= -_SLACK:
                        candidates.append(("pi", param_pi, x, pid, obj, e["name"]))
                        structure_iae["free"] = min(structure_iae["free"], math.exp(obj))
        # Never worse than a feasible seed: each one as given is a candidate (a rule tuned onto a bound sits on it,
        # where a parameterization that cannot express it exactly may find nothing feasible).
        for e in pool:
            if e["feasible"] and e["iae_d_sampled"] is not None and math.isfinite(e["iae_d_sampled"]) \
                    and e["iae_d_sampled"] > 0:
                candidates.append(("seed", None, None, replace(e["pid"], beta=1.0, gamma=0.0),
                                   math.log(e["iae_d_sampled"]), e["name"]))
        row_seeds = sorted((c for c in candidates), key=lambda c: c[4])[:1]
        for seed, seed_name in ([(c[3], c[5]) for c in row_seeds] + ([] if row_seeds else [(start, named_in[0][0])])) \
                if table1 else []:
            t1 = _table1_x0(model, seed, scale)
            if t1 is None:
                continue
            param1, x1 = t1
            x, pid, obj, gmin = run(param1, x1, lim)
            if pid is not None and gmin >= -_SLACK:
                candidates.append(("table1", param1, x, pid, obj, seed_name))
                structure_iae["table1"] = min(structure_iae["table1"], math.exp(obj))
        if candidates:
            # Free gains are kept only when they beat the row by more than the 1 % surrogate accuracy.
            # A seed as given ranks with them, after any optimum of equal IAE_d (the sort is stable).
            candidates.sort(key=lambda c: c[4] + (math.log(1.01) if c[0] != "table1" else 0.0))
            best = (candidates[0], lim)
            break
        relaxed_now = []
        if noise_factor != RELAXATION_ORDER[0][0]:
            relaxed_now.append(f"noise cap x{noise_factor:g}")
        if ms_relaxed:
            relaxed_now.append(f"Ms <= {ms_relaxed:g}")
        relaxed = relaxed_now
    notes: list[str] = []
    if best is None:
        # Nothing met even the last rung: the start is returned, marked infeasible (the gate decides).
        lim = Limits(ms_max=2.0, noise_max_V=math.inf, pm_min_deg=pm_min_deg, dm_min_s=dm_min_s, gm_min=gm_min, q_rad=q_rad)
        figs = {c.name: _figures(start, c, lim) for c in corners}
        return OptimizeResult(pid=start, structure="start", params={}, iae_d_surrogate=sim.iae(start),
                              table1_iae_d=math.inf, free_iae_d=math.inf, limits=lim,
                              relaxed=["every rung of the relaxation order"], feasible=False, corners=figs,
                              binding_corner="nominal", evaluations=evals,
                              notes=["no parameter choice met the constraints even with the noise cap lifted and Ms <= 2"],
                              seed=named_in[0][0], seeds=seed_log)
    (structure, param, x, pid, obj, seed_name), lim = best
    if lim.noise_max_V != base_noise or lim.ms_max != ms_max:
        relaxed = []
        if lim.noise_max_V != base_noise:
            relaxed.append(f"noise cap {base_noise:g} -> {lim.noise_max_V:g} V per sensor step")
        if lim.ms_max != ms_max:
            relaxed.append(f"Ms {ms_max:g} -> {lim.ms_max:g}")
    else:
        relaxed = []
    figs = {c.name: _figures(pid, c, lim) for c in corners}
    slack = {name: _slack(f, lim) for name, f in figs.items()}
    binding = min(slack, key=slack.__getitem__)
    params = {} if param is None else {n: float(math.exp(v)) for n, v in zip(param.names, x)}
    return OptimizeResult(pid=pid, structure=structure, params=params, iae_d_surrogate=math.exp(obj),
                          table1_iae_d=structure_iae["table1"], free_iae_d=structure_iae["free"], limits=lim,
                          relaxed=relaxed, feasible=True, corners=figs, binding_corner=binding, evaluations=evals,
                          notes=notes, seed=seed_name, seeds=seed_log)


def _seed_pool(named, families, global_stage, cset, corners, lim, scale, sign, kp_ref, sim):
    """Every starting point at the bounds ``lim``: ``{name, pid, feasible, iae_d_sampled[, k]}``, the given ones first.

    A rule enters at the fastest member of its family that meets the bounds (``k`` reported); one
    with no such member is left out. The global stage adds its best grid points.
    """
    from tuning.seeds import grid_seeds, match_family

    def feasible(p: PID2DOF) -> bool:
        # The tolerance of the solver's own best feasible point: a rule tuned onto a bound is on it.
        g, Lj = _constraints(p, cset, lim)
        return bool(g.min() >= -_SLACK * 0.1) and not any(v is False for v in _nyquist_rows(p, corners, Lj))

    out = []
    for name, p in named:
        out.append({"name": name, "pid": p, "feasible": feasible(p)})
    for name, fam in (families or {}).items():
        m = match_family(lambda k, f=fam: f(k).realised(0.01), feasible)
        if m is not None:
            out.append({"name": name, "pid": m[1], "feasible": True, "k": m[0]})
    if global_stage:
        for i, p in enumerate(grid_seeds(cset, lim, scale, sign, kp_ref, feasible)):
            out.append({"name": f"grid{i + 1}", "pid": p, "feasible": True})
    for e in out:
        e["iae_d_sampled"] = sim.iae(e["pid"]) if e["feasible"] else None
    return out


def _table1_x0(model: PlantModel, start: PID2DOF, scale: float):
    """The Table 1 parameterization of ``model``'s row and the start point in it (None: no row params)."""
    row = model.structure.table1_row
    lead = row == 4
    deriv = row != 1
    param = _table1_param(model, scale, lead, deriv)
    # Invert Table 1 at the start: Ki = a0m/(b0 T), and for order 2 Kp, Kd give T and a1m.
    b0, a0 = model.b0, model.a0
    Kp, Ki, Kd = start.Kp, start.Kp / start.Ti, start.Kp * start.Td
    try:
        if model.order == 1:
            if row == 1:
                # Kp b0 = a0m - a0 + 1/T, Ki b0 = a0m/T
                # -> a0m = Ki b0 T, Kp b0 = Ki b0 T - a0 + 1/T: quadratic in T
                A, B, C = Ki * b0, -(Kp * b0 + a0), 1.0
            else:
                L = model.L
                # Kp b0 = a0m - a0 + (1 + L a0m)/T with a0m = Ki b0 T: Ki b0 T + Ki b0 L - a0 + 1/T
                A, B, C = Ki * b0, Ki * b0 * L - a0 - Kp * b0, 1.0
            disc = B * B - 4 * A * C
            T = (-B + math.sqrt(disc)) / (2 * A) if disc >= 0 and A > 0 else None
            if T is None or T <= 0:
                return None
            a0m = Ki * b0 * T
            x = [math.log(T), math.log(a0m)]
        else:
            assert model.a1 is not None  # second order
            a1 = float(model.a1)
            # Kp b0 = a0m - a0 + a1m/T, Kd b0 = a1m - a1 + 1/T, Ki b0 = a0m/T
            # -> Kp b0 = Ki b0 T - a0 + (Kd b0 + a1) - 1/T
            A, B, C = Ki * b0, -a0 + Kd * b0 + a1 - Kp * b0, -1.0
            disc = B * B - 4 * A * C
            if A <= 0 or disc < 0:
                return None
            T = (-B + math.sqrt(disc)) / (2 * A)
            a0m = Ki * b0 * T
            a1m = Kd * b0 + a1 - 1.0 / T
            if T <= 0 or a0m <= 0 or a1m <= 0:
                return None
            x = [math.log(T), math.log(a0m), math.log(a1m)]
    except (ValueError, ZeroDivisionError):
        return None
    if deriv:
        x.append(math.log(start.N))
    if lead:
        alpha = start.alpha if start.alpha > 0 else scale
        ratio = start.alpha / start.tau if start.tau > 0 and start.alpha > 0 else 1.0
        x += [math.log(alpha), math.log(max(1.0, ratio))]
    x = np.clip(np.asarray(x), [b[0] for b in param.bounds], [b[1] for b in param.bounds])
    return param, x


# --- the set-point part ---------------------------------------------------------------------------

def fit_setpoint(model: PlantModel, pid: PID2DOF, ref: ReferenceModel, *, r_step: float = 1.0,
                 u_max: float | None = None, t_end: float | None = None) -> tuple[PID2DOF, dict]:
    """beta, gamma so that the set-point response follows ``ref`` delayed by L (least squares).

    The response is linear in (beta, gamma): ``y = beta y_beta + y_I + gamma y_gamma``; the weights
    are fitted on a time grid, within the vehicle bounds [0, 5], and with ``u_max`` the peak effort
    of the step ``r_step`` is kept at most ``u_max`` (a linear constraint on the same grid).

    Returns
    -------
    (PID2DOF, dict)
        The controller with the fitted weights and ``{"fit_rms", "u_peak", "u_peak_bounded"}``.
    """
    from scipy.optimize import lsq_linear, minimize

    ts = ref.settling_estimate_s
    L = model.L
    t_end_given = t_end
    t_end = t_end or max(3.0 * ts, 10.0 * pid.Ti) + 2 * L
    dt = max(t_end / 3000.0, 1e-6)
    if L > 0:
        dt = min(dt, L / 4.0)
        dt = L / math.ceil(L / dt - 1e-9)
    sim = _DisturbanceSim(model, dt, t_end)
    n = sim.n
    t = np.arange(n) * dt
    # Closed-loop map from an input injected at u to y (the disturbance path) and to u itself.
    Bc, Ac = sim.tustin(pid)

    def parts(v):
        from scipy.signal import lfilter as lf

        y = _path(sim, Bc, Ac, v)
        u = v - lf(Bc, Ac, y)
        return y, u

    one = np.ones(n)
    v_beta = pid.Kp * one
    v_int = pid.Kp / pid.Ti * t
    v_gam = (pid.Kp / pid.N * np.exp(-t / (pid.N * pid.Td))) if pid.Td > 0 else np.zeros(n)
    yb, ub = parts(v_beta)
    yi, ui = parts(v_int)
    yg, ug = parts(v_gam)
    from scipy.signal import cont2discrete, lfilter

    ym = np.zeros(n)
    k = int(round(L / dt)) if L > 0 else 0
    # The reference model's step response at the samples: exact with a zero-order hold of the constant
    # step (python-control's step_response gives the same to rounding, but loops in Python over the samples).
    numd, dend, _ = cont2discrete(([ref.a0m], [1.0, ref.a0m] if ref.a1m is None else [1.0, ref.a1m, ref.a0m]), dt,
                                  method="zoh")
    ym[k:] = lfilter(np.atleast_1d(np.squeeze(numd)), dend, np.ones(n - k))
    A = np.stack([yb, yg], axis=1) if pid.Td > 0 else yb[:, None]
    rhs = ym - yi
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(rhs))):
        short = max(6.0 * ts, 50.0 * L) + 2 * L
        if t_end_given is None and short < t_end:
            # A slow integrator (10 Ti of an open-loop-unstable plant: 962 s) overflows the sampled loop's
            # rounding; the set-point part is matched over the reference's own horizon instead.
            return fit_setpoint(model, pid, ref, r_step=r_step, u_max=u_max, t_end=short)
        raise SpecError(f"the set-point fit diverged: the loop sampled at {dt:.3g} s over {t_end:.3g} s is not "
                        f"stable with Kp={pid.Kp:.4g}, Ti={pid.Ti:.4g}, Td={pid.Td:.4g}")
    res = lsq_linear(A, rhs, bounds=(0.0, 5.0))
    xw = res.x
    info = {}

    def upeak(xv):
        u = ui + xv[0] * ub + (xv[1] * ug if len(xv) > 1 else 0.0)
        return float(np.max(np.abs(u))) * abs(r_step)

    bounded = False
    if u_max is not None and upeak(xw) > u_max:
        sub = slice(None, None, max(1, n // 1500))
        Us = np.stack([ub, ug], axis=1)[sub] if pid.Td > 0 else ub[sub, None]
        lim = u_max / abs(r_step)
        cons = [{"type": "ineq", "fun": lambda x: lim - (ui[sub] + Us @ x)},
                {"type": "ineq", "fun": lambda x: lim + (ui[sub] + Us @ x)}]
        r2 = minimize(lambda x: float(np.sum((A @ x - rhs) ** 2)), np.zeros_like(xw), method="SLSQP",
                      bounds=[(0.0, 5.0)] * len(xw), constraints=cons, options={"maxiter": 100})
        xw = np.clip(r2.x, 0.0, 5.0)
        bounded = True
    info["u_peak"] = upeak(xw)
    info["u_peak_bounded"] = bounded
    info["fit_rms"] = float(np.sqrt(np.mean((A @ xw - rhs) ** 2)))
    beta = float(xw[0])
    gamma = float(xw[1]) if len(xw) > 1 else 0.0
    return replace(pid, beta=beta, gamma=gamma), info


def _path(sim: _DisturbanceSim, Bc, Ac, v):
    """Response to ``v`` of Y/V = z^-k Bp Ac / (Ap Ac + z^-k Bp Bc), coefficients in ascending powers of z^-1."""
    from scipy.signal import lfilter

    num_cl = np.concatenate([np.zeros(sim.k), np.convolve(sim.Bp, Ac)])
    a1 = np.convolve(sim.Ap, Ac)
    a2 = np.concatenate([np.zeros(sim.k), np.convolve(sim.Bp, Bc)])
    den_cl = np.zeros(max(len(a1), len(a2)))
    den_cl[:len(a1)] += a1
    den_cl[:len(a2)] += a2
    with np.errstate(over="ignore", invalid="ignore"):
        return lfilter(num_cl, den_cl, v)
