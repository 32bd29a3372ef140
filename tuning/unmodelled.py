"""What a model leaves out: an unmodelled-dynamics bound the design holds its Ms and margins over.

A low-order model of a higher-order process (a half-rule reduction, an FOPTD fit of a
step test) misses lags. Two forms of the bound, either of which the identification or the
user can give (``mavtune design --unmodelled-lag TAU``):

- ``lag_s``: the true process is at worst ``model / (lag_s s + 1)``; the design holds every
  constraint on that process as well as on the model (one more corner per corner of the
  (b0, L) box, :func:`perturbed`);
- ``weight``: a multiplicative uncertainty ``P_true = P (1 + Delta)``, ``|Delta(jw)| <= |W(jw)|``
  with ``W = num/den``; the design holds the worst case ``|S| / (1 - |W T|) <= Ms_max``
  and ``|C S| / (1 - |W T|)`` within the noise bound at every frequency (robust stability:
  ``|W T| < 1``). With ``gain_max`` as well (``|P_true / P| <= gain_max`` at every frequency: what the model
  leaves out never amplifies by more than that, e.g. 1 for lags it dropped), the set is the lens
  ``{z = 1 + Delta: |z - 1| <= |W|, |z| <= gain_max}`` and the worst case is ``1 / min |1 + L z|`` over it
  (:func:`worst_return`), at most the disk's.

With ``reference`` (a richer fit, or the process itself) the constraints hold on that plant as well; with
``reference_is_process`` the reference *is* the process, and the Ms and noise bounds are held on it alone (the
model and the weight's set keep stability and the margin floors): a bound held over a set holds every point of
it, and the process is one of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tuning.errors import SpecError

__all__ = ["Unmodelled", "LaggedPlant", "perturbed", "worst_case", "worst_return"]


@dataclass(frozen=True)
class Unmodelled:
    """An unmodelled-dynamics bound (module doc).

    Parameters
    ----------
    lag_s : float or None, optional
        Time constant of the worst extra lag, s (> 0); ``None``: none. Default ``None``.
    weight : ((float, ...), (float, ...)) or None, optional
        Multiplicative uncertainty weight ``W(s)`` as (num, den), highest power first, proper and
        stable; ``None``: none. Default ``None``.
    source : str, optional
        Where the bound comes from (reported). Default ``"user"``.
    weight_table : ((float, ...), (float, ...)) or None, optional
        A multiplicative weight given by samples ``(omega, |W|)`` (rad/s, increasing; magnitudes >= 0),
        e.g. from a residual spectrum or the gap to a higher-order fit: interpolated linearly in
        log-log, held constant beyond the ends. Default ``None``.
    lag_in_delay : bool, optional
        The lag is part of the model's delay (a reduction moved it there: Skogestad's half rule,
        an FOPTD fit of a higher-order step response): the perturbed process is
        ``model e^{lag s} / (lag s + 1)``, the delay less ``lag``. Default False (the lag comes on top).
    gain_max : float or None, optional
        With a weight: ``|P_true(jw) / P(jw)| <= gain_max`` at every frequency (> 0; 1 when what the model
        leaves out are lags, which only attenuate). The weight's disk is then cut to the lens of module doc.
        Default ``None``: no such bound (the whole disk).
    phase_lag_max : float or None, optional
        With a weight: ``arg(P_true/P) >= -phase_lag_max`` (rad, in [0, pi/2)) at every frequency: the
        process has at most that much more phase lag than the model (0 where a reduction moved lags into the
        delay: ``e^{-tau s}`` lags more than ``1/(tau s + 1)``). Cuts the set by the half-plane
        ``Im(z e^{j phase_lag_max}) >= 0``. Default ``None``: no such bound.
    reference : ((float, ...), (float, ...), float) or None, optional
        A richer fit of the same data, ``(num, den, L)`` (highest power first; delay in s >= 0), e.g. the
        identification's reference of the bound (the model with one or two more lags, ``extra["unmodelled"]``):
        the design holds every constraint on it as well (one more corner, ``"reference"``: a multi-model
        constraint, not only the disk around the model). Default ``None``.
    reference_is_process : bool, optional
        The ``reference`` is the process itself, not one more estimate of it (e.g. the higher-order process a
        model was reduced from, whose figures the user's bounds are). The Ms and noise bounds are then held on
        the reference alone, where the loop will run; on the model, the box's corners, the lag's and over the
        weight's set (taken about the model: the reference is not widened by it) the design holds stability
        (their Ms, over the set its worst case ``1 / min |1 + L z|``, below ``tuning.optimize.STABILITY_MS``)
        and the PM/DM/GM floors, not those bounds: they would hold the model to a bound meant for the process,
        and every point of the set to it where the process is one point. The objective stays the IAE_d on the
        model. Needs ``reference``. Default False (the bounds hold at every corner and over the whole set).
    """

    lag_s: float | None = None
    weight: tuple | None = None
    source: str = "user"
    lag_in_delay: bool = False
    weight_table: tuple | None = None
    gain_max: float | None = None
    phase_lag_max: float | None = None
    reference: tuple | None = None
    reference_is_process: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.reference_is_process, bool):
            raise SpecError(f"reference_is_process must be True or False, got {self.reference_is_process!r}")
        if self.reference_is_process and self.reference is None:
            raise SpecError("reference_is_process needs the reference (num, den, L) it declares the process")
        if self.reference is not None:
            try:
                num, den, L = self.reference
                num = tuple(float(c) for c in num)
                den = tuple(float(c) for c in den)
                L = float(L)
            except (TypeError, ValueError):
                raise SpecError(f"reference must be (num, den, L) of a richer fit, got {self.reference!r}") from None
            if (not num or not den or not all(math.isfinite(c) for c in num + den) or all(c == 0 for c in den)
                    or not math.isfinite(L) or L < 0):
                raise SpecError(f"reference must have finite coefficients, a non-zero denominator and a delay >= 0 s, "
                                f"got {self.reference!r}")
            object.__setattr__(self, "reference", (num, den, L))
        if self.phase_lag_max is not None:
            ph = self.phase_lag_max
            if isinstance(ph, bool) or not isinstance(ph, (int, float)) or not 0.0 <= ph < math.pi / 2:
                raise SpecError(f"phase_lag_max (rad, the most phase lag P_true has beyond P) must be in [0, pi/2), got {ph!r}")
            object.__setattr__(self, "phase_lag_max", float(ph))
        if self.gain_max is not None:
            g = self.gain_max
            if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g) or g <= 0:
                raise SpecError(f"gain_max (the bound of |P_true/P|) must be a number > 0, got {g!r}")
            object.__setattr__(self, "gain_max", float(g))
        if self.lag_s is not None:
            v = self.lag_s
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise SpecError(f"lag_s (the unmodelled lag) must be a time > 0 s, got {v!r}")
            object.__setattr__(self, "lag_s", float(v))
        if not isinstance(self.lag_in_delay, bool):
            raise SpecError(f"lag_in_delay must be True or False, got {self.lag_in_delay!r}")
        if self.weight is not None:
            try:
                num, den = self.weight
                num = tuple(float(c) for c in num)
                den = tuple(float(c) for c in den)
            except (TypeError, ValueError):
                raise SpecError(f"weight must be (num, den) coefficient lists, got {self.weight!r}") from None
            if not num or not den or not all(math.isfinite(c) for c in num + den) or all(c == 0 for c in den):
                raise SpecError(f"weight must have finite coefficients and a non-zero denominator, got {self.weight!r}")
            if len(np.trim_zeros(np.array(num), "f")) > len(np.trim_zeros(np.array(den), "f")):
                raise SpecError("weight must be proper (numerator order <= denominator order)")
            poles = np.roots(np.trim_zeros(np.array(den), "f"))
            if np.any(poles.real >= 0):
                raise SpecError("weight must be stable (denominator roots in the left half-plane)")
            object.__setattr__(self, "weight", (num, den))

        if self.weight_table is not None:
            try:
                wt, mag = (tuple(float(v) for v in a) for a in self.weight_table)
            except (TypeError, ValueError):
                raise SpecError(f"weight_table must be (omega, |W|) sequences, got {self.weight_table!r}") from None
            ok = len(wt) == len(mag) >= 2 and all(math.isfinite(v) for v in wt + mag)
            if not ok or min(wt) <= 0 or min(mag) < 0 or any(b <= a for a, b in zip(wt, wt[1:])):
                raise SpecError("weight_table must hold >= 2 increasing frequencies > 0 and magnitudes >= 0, all finite")
            object.__setattr__(self, "weight_table", (wt, mag))

    @property
    def active(self) -> bool:
        return (self.lag_s is not None or self.weight is not None or self.weight_table is not None
                or self.reference is not None)

    def reference_plant(self) -> "LaggedPlant | None":
        """The richer fit as a plant the margins and the solver read, or None."""
        if self.reference is None:
            return None
        num, den, L = self.reference
        return LaggedPlant(num, den, L, "reference")

    @classmethod
    def from_identification(cls, bound: dict, model: Any, *, source: str = "identification",
                            reference: bool = True) -> "Unmodelled":
        """The bound an identified axis reports (``extra["unmodelled"]``, identification/lagbound.py) for ``model``.

        The weight (with ``gain_max`` and ``phase_lag_max``) or the lag as reported; with ``reference`` (default),
        the richer fit itself as well when it is significant: ``k model e^{-(L_ref - L) s} / (tau s + 1)^m`` from
        ``gain_ratio``, ``reference_lag``, ``reference_lags`` and ``reference_L`` (times ``1 - beta s`` with
        ``reference_zero`` ``beta`` > 0, an inverse response's richer fit).

        Parameters
        ----------
        bound : dict
            The identification's ``unmodelled`` field.
        model : PlantModel
            The fitted model the bound belongs to.
        source : str, optional
            Reported. Default ``"identification"``.
        reference : bool, optional
            Hold the constraints on the richer fit too. Default True.

        Returns
        -------
        Unmodelled
        """
        if not isinstance(bound, dict):
            raise SpecError(f"bound must be the identification's unmodelled dict, got {type(bound).__name__}")
        w = bound.get("weight") is not None
        ref = None
        raw = [bound.get(k) for k in ("reference_lag", "reference_lags", "reference_L")]
        nums = [float(v) for v in raw if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if reference and bound.get("significant") and len(nums) == 3 and nums[0] > 0 and nums[1] >= 1:
            tau, lags, L_ref = nums
            k = float(bound.get("gain_ratio") or 1.0)
            den = np.polymul(np.asarray(model.den, dtype=float), np.poly(np.full(int(lags), -1.0 / tau)) * tau ** int(lags))
            beta = bound.get("reference_zero")
            num = np.asarray(model.num, dtype=float)
            if isinstance(beta, (int, float)) and not isinstance(beta, bool) and beta > 0:
                num = np.polymul(num, [-float(beta), 1.0])  # the richer fit's right-half-plane zero, 1 - beta s
            ref = (tuple(k * float(c) for c in num), tuple(float(c) for c in den), max(float(L_ref), 0.0))
        return cls(lag_s=bound.get("lag_s"), weight=bound.get("weight"), source=source,
                   gain_max=bound.get("gain_max") if w else None, phase_lag_max=bound.get("phase_lag_max") if w else None,
                   reference=ref)

    @property
    def has_weight(self) -> bool:
        return self.weight is not None or self.weight_table is not None

    def weight_mag(self, w: np.ndarray) -> np.ndarray | None:
        """``|W(jw)|`` on ``w`` (rad/s), or None without a weight (the larger of the two when both are given)."""
        w = np.asarray(w, dtype=float)
        out = None
        if self.weight is not None:
            num, den = self.weight
            s = 1j * w
            out = np.abs(np.polyval(num, s) / np.polyval(den, s))
        if self.weight_table is not None:
            wt, mag = (np.asarray(a) for a in self.weight_table)
            tab = np.exp(np.interp(np.log(w), np.log(wt), np.log(np.maximum(mag, 1e-300))))
            out = tab if out is None else np.maximum(out, tab)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"lag_s": self.lag_s, "weight": None if self.weight is None else [list(self.weight[0]), list(self.weight[1])],
                "weight_table": None if self.weight_table is None else [list(self.weight_table[0]),
                                                                        list(self.weight_table[1])],
                "lag_in_delay": self.lag_in_delay, "gain_max": self.gain_max,
                "phase_lag_max": self.phase_lag_max, "source": self.source,
                "reference": None if self.reference is None else [list(self.reference[0]), list(self.reference[1]),
                                                                  self.reference[2]],
                "reference_is_process": self.reference_is_process}


@dataclass(frozen=True)
class LaggedPlant:
    """``num/den e^{-Ls}`` of any order: a model times an unmodelled lag (what margins and the solver read)."""

    num: tuple
    den: tuple
    L: float
    name: str = ""

    def describe(self) -> str:
        return f"{self.name or 'plant'}: num {list(self.num)}, den {list(self.den)}, delay {self.L:g} s"


def perturbed(model: Any, lag_s: float, name: str = "", *, lag_in_delay: bool = False) -> LaggedPlant:
    """``model / (lag_s s + 1)`` with the model's delay (``lag_in_delay``: the delay less ``lag_s``, not below 0)."""
    den = np.polymul(np.asarray(model.den, dtype=float), [lag_s, 1.0])
    L = max(float(model.L) - lag_s, 0.0) if lag_in_delay else float(model.L)
    return LaggedPlant(tuple(float(c) for c in model.num), tuple(float(c) for c in den), L, name)


def worst_return(Lj: np.ndarray, W: np.ndarray, gain_max: float | None = None,
                 phase_lag_max: float | None = None) -> np.ndarray:
    """``min |1 + L z|`` over the uncertainty set at each frequency: the worst return difference.

    ``z = P_true / P`` lies in the disk ``|z - 1| <= W``; with ``gain_max`` also in ``|z| <= gain_max``, with
    ``phase_lag_max`` (``phi``) also in the half-plane ``Im(z e^{j phi}) >= 0`` (``arg z >= -phi``).
    ``|1 + L z| = |L| |z - p|`` with ``p = -1/L``: the distance from ``p`` to the set, a convex intersection, so
    the nearest point is ``p`` itself (inside: 0), its projection onto one of the sets lying in the others, or a
    corner where two boundaries cross lying in the third. Without either bound it is ``|1 + L| - W |L|``
    (clipped at 0).

    Parameters
    ----------
    Lj : ndarray of complex
        The nominal loop ``L(jw)``.
    W : ndarray
        ``|W(jw)|`` on the same frequencies.
    gain_max : float or None, optional
        Bound of ``|z|``; None: none.
    phase_lag_max : float or None, optional
        Bound of ``-arg z`` (rad); None: none.

    Returns
    -------
    ndarray
        ``min |1 + L z|`` per frequency (>= 0).
    """
    Lj = np.asarray(Lj, dtype=complex)
    W = np.broadcast_to(np.asarray(W, dtype=float), Lj.shape)
    aL = np.abs(Lj)
    if gain_max is None and phase_lag_max is None:
        return np.maximum(np.abs(1.0 + Lj) - W * aL, 0.0)
    g = math.inf if gain_max is None else float(gain_max)
    rot = None if phase_lag_max is None else complex(math.cos(phase_lag_max), math.sin(phase_lag_max))
    tol = 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        p = -1.0 / np.where(aL > 0, Lj, 1e-300)

    def in_a(z):
        return np.abs(z - 1.0) <= W * (1.0 + tol) + tol

    def in_b(z):
        return np.abs(z) <= g * (1.0 + tol) + tol

    def in_h(z):
        return np.ones(z.shape, dtype=bool) if rot is None else (z * rot).imag >= -tol * np.maximum(1.0, np.abs(z))

    def cand(z, ok):
        return np.where(ok, np.abs(p - z), np.inf)

    a_d = np.abs(p - 1.0)
    proj_a = np.where(a_d <= W, p, 1.0 + W * (p - 1.0) / np.where(a_d > 0, a_d, 1.0))
    best = cand(proj_a, in_b(proj_a) & in_h(proj_a))
    if math.isfinite(g):
        b_d = np.abs(p)
        proj_b = np.where(b_d <= g, p, g * p / np.where(b_d > 0, b_d, 1.0))
        best = np.minimum(best, cand(proj_b, in_a(proj_b) & in_h(proj_b)))
        x = (1.0 + g * g - W * W) / 2.0  # the circles' crossings x +- jh (centres 0 and 1)
        h2 = g * g - x * x
        h = np.sqrt(np.maximum(h2, 0.0))
        for c in (x + 1j * h, x - 1j * h):
            best = np.minimum(best, cand(c, (h2 >= 0.0) & in_h(c)))
    if rot is not None:
        u = np.conj(rot)  # the boundary line: z = t u, t real (u = e^{-j phi})
        t_p = (p * np.conj(u)).real
        proj_h = np.where((p * rot).imag >= 0.0, p, t_p * u)
        best = np.minimum(best, cand(proj_h, in_a(proj_h) & in_b(proj_h)))
        # the line crosses circle A (|t u - 1| = W): t^2 - 2 t Re(u) + 1 - W^2 = 0
        disc = u.real ** 2 - (1.0 - W * W)
        sq = np.sqrt(np.maximum(disc, 0.0))
        for t in (u.real + sq, u.real - sq):
            c = t * u
            best = np.minimum(best, cand(c, (disc >= 0.0) & in_b(c)))
        if math.isfinite(g):
            for t in (g, -g):
                c = np.full(p.shape, t * u)
                best = np.minimum(best, cand(c, in_a(c)))
    inside = in_a(p) & in_b(p) & in_h(p)
    best = np.where(inside, 0.0, best)
    if np.any(~np.isfinite(best)):  # an empty intersection (bounds that contradict each other): the disk alone
        best = np.where(np.isfinite(best), best, np.maximum(a_d - W, 0.0))
    return np.where(np.isfinite(aL), aL * best, np.inf)


def worst_case(model: Any, pid: Any, unmodelled: Unmodelled, *, points: int = 5000) -> dict[str, float]:
    """Worst case of Ms and the noise gain over the weight's set ``P (1 + Delta)``, ``|Delta| <= |W|``.

    ``Ms_wc = max |S| / (1 - |W T|)``, ``noise_gain_wc = max |C S| / (1 - |W T|)`` on a log grid of
    ``points`` frequencies four decades each side of the loop's band (:func:`tuning.margins.loop_frequency_response`),
    and ``WT_max = max |W T|`` (robust stability needs it < 1; beyond, both are ``inf``).
    """
    from tuning.margins import loop_frequency_response

    w0, _ = loop_frequency_response(model, pid)  # the default grid spans the band (two decades below, one above)
    omega = np.logspace(math.log10(w0[0]) - 2.0, math.log10(w0[-1]) + 3.0, points)
    omega, Lj = loop_frequency_response(model, pid, omega)
    s = 1j * omega
    P = np.polyval(model.num, s) / np.polyval(model.den, s) * np.exp(-s * model.L)
    S = 1.0 / (1.0 + Lj)
    W = unmodelled.weight_mag(omega)
    wt = np.zeros_like(omega) if W is None else W * np.abs(Lj * S)
    wt_max = float(np.max(wt))
    if W is not None and (unmodelled.gain_max is not None or unmodelled.phase_lag_max is not None):
        D = worst_return(Lj, W, unmodelled.gain_max, unmodelled.phase_lag_max)
        if not np.all(D > 0.0):
            return {"Ms_wc": math.inf, "noise_gain_wc": math.inf, "WT_max": wt_max}
        return {"Ms_wc": float(np.max(1.0 / D)), "noise_gain_wc": float(np.max(np.abs(Lj / P) / D)), "WT_max": wt_max}
    if wt_max >= 1.0:
        return {"Ms_wc": math.inf, "noise_gain_wc": math.inf, "WT_max": wt_max}
    return {"Ms_wc": float(np.max(np.abs(S) / (1.0 - wt))), "noise_gain_wc": float(np.max(np.abs(Lj / P * S) / (1.0 - wt))),
            "WT_max": wt_max}
