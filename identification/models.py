"""Plant model types shared by identification and tuning.

The four structures of the paper's Table 1 are all special cases of

    G(s) e^{-Ls} = (b1 s + b0) / (s^n + a_{n-1} s^{n-1} + ... + a0) e^{-Ls},  n in {1, 2}

and the attitude axes of a hover rig are the double integrator
``b0/s^2 e^{-Ls}`` (second order with ``a0 = a1 = b1 = 0``).

Coefficients follow python-control: ``num`` and ``den`` are highest power
first. Units are the caller's; for attitude axes the input is in V, the output
in rad and time in s, so ``b0`` is in rad/(V s^2) and ``L`` in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Mapping, Sequence

from identification.exceptions import ModelError

__all__ = ["Structure", "PlantModel", "IdentifiedAxis", "DisturbanceStep"]


class Structure(str, Enum):
    """Model structures: the four rows of Table 1 plus the hover special case."""

    FIRST = "first"  #: b0/(s + a0)
    FOPTD = "foptd"  #: b0/(s + a0) e^{-Ls}
    SECOND = "second"  #: (b1 s + b0)/(s^2 + a1 s + a0)
    SOPTD = "soptd"  #: (b1 s + b0)/(s^2 + a1 s + a0) e^{-Ls}
    DI = "di"  #: b0/s^2 e^{-Ls}, the SOPTD row with a0 = a1 = b1 = 0

    @property
    def table1_row(self) -> int:
        """Row (1-4) of the paper's Table 1 whose gain formulas apply."""
        return {"first": 1, "foptd": 2, "second": 3, "soptd": 4, "di": 4}[self.value]

    @property
    def order(self) -> int:
        """Order n of the rational part."""
        return 1 if self in (Structure.FIRST, Structure.FOPTD) else 2


def _finite(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ModelError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ModelError(f"{name} must be finite, got {value!r}")
    return out


@dataclass(frozen=True)
class PlantModel:
    """A first- or second-order plant with input delay, as in eq. (1).

    Parameters
    ----------
    b0 : float
        Numerator constant term; must be non-zero (Table 1 divides by it).
    a0 : float, optional
        Denominator constant term. Default 0.
    a1 : float or None, optional
        Denominator ``s`` coefficient of a second-order plant; ``None`` makes
        the plant first order. Default ``None``.
    b1 : float, optional
        Numerator ``s`` coefficient (second order only). Default 0.
    L : float, optional
        Input delay in s, ``L >= 0``. Default 0.
    """

    b0: float
    a0: float = 0.0
    a1: float | None = None
    b1: float = 0.0
    L: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "b0", _finite("b0", self.b0))
        object.__setattr__(self, "a0", _finite("a0", self.a0))
        object.__setattr__(self, "b1", _finite("b1", self.b1))
        object.__setattr__(self, "L", _finite("L", self.L))
        if self.a1 is not None:
            object.__setattr__(self, "a1", _finite("a1", self.a1))
        if self.b0 == 0.0:
            raise ModelError("b0 must be non-zero (the plant would have no static input gain term)")
        if self.L < 0.0:
            raise ModelError(f"L (delay) must be >= 0 s, got {self.L}")
        if self.a1 is None and self.b1 != 0.0:
            raise ModelError("b1 needs a second-order plant (give a1)")

    # --- constructors -----------------------------------------------------
    @classmethod
    def from_tf(cls, num: Sequence[float], den: Sequence[float], delay: float = 0.0) -> "PlantModel":
        """Build from python-control style coefficients, highest power first.

        ``den`` must be monic-izable of degree 1 or 2 and ``num`` of degree
        below ``den``'s (strictly proper), e.g. ``num=[0.1], den=[1, 0, 0]``.
        """
        try:
            num_f = [_finite("num", v) for v in num]
            den_f = [_finite("den", v) for v in den]
        except TypeError:
            raise ModelError("num and den must be sequences of numbers") from None
        while len(num_f) > 1 and num_f[0] == 0.0:
            num_f.pop(0)
        while len(den_f) > 1 and den_f[0] == 0.0:
            den_f.pop(0)
        if not num_f or not den_f:
            raise ModelError("num and den must not be empty")
        n = len(den_f) - 1
        if n not in (1, 2):
            raise ModelError(
                f"den must be of order 1 or 2 (Table 1 covers first and second order), got order {n}; "
                "reduce higher-order plants first (e.g. Skogestad's half rule)"
            )
        if len(num_f) - 1 >= n:
            raise ModelError(f"num must be of lower order than den (strictly proper), got num order {len(num_f) - 1}")
        lead = den_f[0]
        den_m = [v / lead for v in den_f]
        num_m = [v / lead for v in num_f]
        b0 = num_m[-1]
        b1 = num_m[-2] if len(num_m) == 2 else 0.0
        if n == 1:
            return cls(b0=b0, a0=den_m[1], L=delay)
        return cls(b0=b0, a0=den_m[2], a1=den_m[1], b1=b1, L=delay)

    @classmethod
    def double_integrator(cls, b0: float, L: float = 0.0) -> "PlantModel":
        """The hover axis model ``b0/s^2 e^{-Ls}``."""
        return cls(b0=b0, a0=0.0, a1=0.0, b1=0.0, L=L)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PlantModel":
        """Build from the identified-axis JSON (docs/architecture.md) (``b0, L`` and optional ``a0, a1, b1``).

        A ``structure`` field of ``first``/``foptd`` makes it first order;
        otherwise the presence of ``a1`` decides, and ``di`` (the default when
        only ``b0`` and ``L`` are given) is the double integrator.
        """
        if not isinstance(data, Mapping):
            raise ModelError("model must be a JSON object with at least b0 and L")
        if "b0" not in data:
            raise ModelError("model JSON has no 'b0' field")
        structure = str(data.get("structure", "")).lower()
        L = data.get("L", 0.0)
        if structure in ("first", "foptd"):
            return cls(b0=data["b0"], a0=data.get("a0", 0.0), L=L if structure == "foptd" else 0.0)
        if structure in ("", "di") and "a1" not in data:
            return cls.double_integrator(data["b0"], L)
        return cls(b0=data["b0"], a0=data.get("a0", 0.0), a1=data.get("a1", 0.0), b1=data.get("b1", 0.0), L=L)

    # --- views ------------------------------------------------------------
    @property
    def order(self) -> int:
        """Order n of the rational part G(s)."""
        return 1 if self.a1 is None else 2

    @property
    def structure(self) -> Structure:
        """The Table 1 structure this model belongs to."""
        if self.order == 1:
            return Structure.FOPTD if self.L > 0 else Structure.FIRST
        if self.a0 == 0.0 and self.a1 == 0.0 and self.b1 == 0.0:
            return Structure.DI
        return Structure.SOPTD if self.L > 0 else Structure.SECOND

    @property
    def num(self) -> list[float]:
        """Numerator of G(s), highest power first."""
        return [self.b0] if self.order == 1 or self.b1 == 0.0 else [self.b1, self.b0]

    @property
    def den(self) -> list[float]:
        """Denominator of G(s), highest power first (monic)."""
        if self.order == 1:
            return [1.0, self.a0]
        assert self.a1 is not None  # second order
        return [1.0, float(self.a1), self.a0]

    @property
    def a(self) -> list[float]:
        """Denominator coefficients ``[a0, ..., a_{n-1}]`` lowest power first, as in eq. (2)."""
        if self.order == 1:
            return [self.a0]
        assert self.a1 is not None  # second order
        return [self.a0, float(self.a1)]

    def with_delay(self, L: float) -> "PlantModel":
        """Copy with another delay."""
        return PlantModel(b0=self.b0, a0=self.a0, a1=self.a1, b1=self.b1, L=L)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields: ``structure, b0, L`` and ``a0, a1, b1`` where the structure has them."""
        out: dict[str, Any] = {"structure": self.structure.value, "b0": self.b0, "L": self.L}
        if self.structure is not Structure.DI:
            out["a0"] = self.a0
            if self.order == 2:
                out["a1"] = self.a1
                out["b1"] = self.b1
        return out

    def describe(self) -> str:
        """Human-readable transfer function, e.g. ``0.1/s^2 e^(-0.12s)``."""

        def poly(c: list[float]) -> str:
            n = len(c) - 1
            terms = []
            for i, v in enumerate(c):
                p = n - i
                if v == 0.0 and len(c) > 1:
                    continue
                s = "" if p == 0 else ("s" if p == 1 else f"s^{p}")
                coef = f"{v:.4g}" if (p == 0 or v != 1.0) else ""
                terms.append(f"{coef}{'·' if coef and s else ''}{s}")
            return " + ".join(terms) or "0"

        num, den = poly(self.num), poly(self.den)
        txt = f"({num})/({den})" if len(self.num) > 1 or "+" in den else f"{num}/{den}"
        return txt + (f" e^(-{self.L:.4g}s)" if self.L > 0 else "")


@dataclass(frozen=True)
class DisturbanceStep:
    """An unrecorded, piecewise-constant change of the plant input found in the data.

    Attributes
    ----------
    t : float
        Time of the change, s (log time).
    size : float
        Change of the input, input units (V on the rig, normalized output on ArduPilot).
    size_se : float
        Standard error of ``size`` (Newey-West, like the model's intervals).
    t_se : float
        Standard error of ``t``, s.
    """

    t: float
    size: float
    size_se: float = 0.0
    t_se: float = 0.0

    def to_dict(self) -> dict[str, float]:
        return {"t": self.t, "size": self.size, "size_se": self.size_se, "t_se": self.t_se}

    def describe(self, unit: str = "") -> str:
        """E.g. ``an unmodelled input change of -3.02 V at t = 30.51 s``."""
        return f"an unrecorded input change of {self.size:+.3g}{' ' + unit if unit else ''} at t = {self.t:.2f} s"


@dataclass
class IdentifiedAxis:
    """One axis's fitted model with its evidence.

    Attributes
    ----------
    model : PlantModel
        The fitted plant.
    b0_ci, L_ci : tuple of float
        95 % confidence intervals (low, high) of ``b0`` and ``L`` (s).
    fit_r2 : float
        Coefficient of determination of the output fit, in [0, 1] for a useful fit.
    axis : str
        ``roll``, ``pitch``, ``yaw`` or a free label.
    window : tuple of float
        Data window (t0, t1) in s that was fitted.
    residual_std : float
        Standard deviation of the output residual (output units).
    n_samples : int
        Samples used.
    warnings : list of str
        Reasons the data may not identify the model (empty when it does).
    extra : dict
        Structure-specific details (other parameters' intervals, criterion values).
    disturbances : list of DisturbanceStep
        Unrecorded input changes found and estimated jointly with the model
        (their count chosen by an information criterion, ``extra["disturbance_choice"]``).
    loop : str
        ``angle`` (``y`` in rad) or ``rate`` (``y`` in rad/s).
    units : str
        Units and log fields the data came from (the reader's ``StepData.units``).
    unmodelled : dict or None
        How much the data disagree with the structure (``identification.lagbound.unmodelled_lag``):
        ``kind`` "lag" and ``tau`` (s), the lag ``tau_u`` whose weight ``tau_u s/(tau_u s + 1)`` bounds
        ``|G_ref/(k G) - 1|`` over ``band`` (rad/s) for the fit one lag richer ``G_ref`` (``gain_ratio`` k;
        ``tau`` 0: the richer fit is no better, ``None``: no lag bounds the gap), and the same bound as
        ``tuning.Unmodelled`` reads it: ``weight`` ``[[tau_u, 0], [tau_u, 1]]`` when significant, else ``None``;
        ``lag_s`` ``None``. ``None`` when not estimated. ``extra["unmodelled"]`` is the same dict (not repeated in
        :meth:`to_dict`).
    """

    model: PlantModel
    b0_ci: tuple[float, float]
    L_ci: tuple[float, float]
    fit_r2: float
    axis: str = ""
    window: tuple[float, float] = (0.0, 0.0)
    residual_std: float = 0.0
    n_samples: int = 0
    warnings: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    disturbances: list[DisturbanceStep] = field(default_factory=list)
    loop: str = "angle"
    units: str = ""
    unmodelled: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The identified-axis JSON (docs/architecture.md); ``PlantModel.from_dict`` reads it back."""
        out = self.model.to_dict()
        out.update(
            b0_ci=list(self.b0_ci),
            L_ci=list(self.L_ci),
            fit_r2=self.fit_r2,
            axis=self.axis,
            window=list(self.window),
            residual_std=self.residual_std,
            n_samples=self.n_samples,
            warnings=list(self.warnings),
            disturbances=[d.to_dict() for d in self.disturbances],
            loop=self.loop,
            units=self.units,
        )
        if self.unmodelled is not None:
            out["unmodelled"] = dict(self.unmodelled)
        if self.extra:  # its mirror of unmodelled (the object's readers) once in the JSON
            out["extra"] = {k: v for k, v in self.extra.items() if k != "unmodelled"}
        return out
