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
  ``|W T| < 1``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tuning.errors import SpecError

__all__ = ["Unmodelled", "LaggedPlant", "perturbed", "worst_case"]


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
    """

    lag_s: float | None = None
    weight: tuple | None = None
    source: str = "user"

    def __post_init__(self) -> None:
        if self.lag_s is not None:
            v = self.lag_s
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise SpecError(f"lag_s (the unmodelled lag) must be a time > 0 s, got {v!r}")
            object.__setattr__(self, "lag_s", float(v))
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

    @property
    def active(self) -> bool:
        return self.lag_s is not None or self.weight is not None

    def weight_mag(self, w: np.ndarray) -> np.ndarray | None:
        """``|W(jw)|`` on ``w`` (rad/s), or None without a weight."""
        if self.weight is None:
            return None
        num, den = self.weight
        s = 1j * np.asarray(w, dtype=float)
        return np.abs(np.polyval(num, s) / np.polyval(den, s))

    def to_dict(self) -> dict[str, Any]:
        return {"lag_s": self.lag_s, "weight": None if self.weight is None else [list(self.weight[0]), list(self.weight[1])],
                "source": self.source}


@dataclass(frozen=True)
class LaggedPlant:
    """``num/den e^{-Ls}`` of any order: a model times an unmodelled lag (what margins and the solver read)."""

    num: tuple
    den: tuple
    L: float
    name: str = ""

    def describe(self) -> str:
        return f"{self.name or 'plant'}: num {list(self.num)}, den {list(self.den)}, delay {self.L:g} s"


def perturbed(model: Any, lag_s: float, name: str = "") -> LaggedPlant:
    """``model / (lag_s s + 1)`` with the model's delay."""
    den = np.polymul(np.asarray(model.den, dtype=float), [lag_s, 1.0])
    return LaggedPlant(tuple(float(c) for c in model.num), tuple(float(c) for c in den), float(model.L), name)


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
    if wt_max >= 1.0:
        return {"Ms_wc": math.inf, "noise_gain_wc": math.inf, "WT_max": wt_max}
    return {"Ms_wc": float(np.max(np.abs(S) / (1.0 - wt))), "noise_gain_wc": float(np.max(np.abs(Lj / P * S) / (1.0 - wt))),
            "WT_max": wt_max}
