"""The reference model G_m(s) of eq. (3)-(4) that the set-point response follows."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tuning.errors import SpecError

__all__ = ["ReferenceModel"]


def _positive(name: str, value: float) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise SpecError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out) or out <= 0.0:
        raise SpecError(f"{name} must be a finite number > 0, got {value!r}")
    return out


@dataclass(frozen=True)
class ReferenceModel:
    """Desired closed-loop dynamics ``a0m/(s + a0m)`` or ``a0m/(s^2 + a1m s + a0m)``.

    Parameters
    ----------
    a0m : float
        Constant term of the reference denominator (1/s or 1/s^2), > 0.
    a1m : float or None, optional
        ``s`` coefficient of a second-order reference (1/s), > 0; ``None``
        gives a first-order reference. Default ``None``.
    settling_s, zeta : float or None, optional
        The specification the model was built from (kept so that
        :meth:`for_order` can rebuild it for another plant order).
    """

    a0m: float
    a1m: float | None = None
    settling_s: float | None = None
    zeta: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "a0m", _positive("a0m", self.a0m))
        if self.a1m is not None:
            object.__setattr__(self, "a1m", _positive("a1m", self.a1m))

    @classmethod
    def from_settling(cls, ts: float, zeta: float = 1.0, order: int = 2) -> "ReferenceModel":
        """Reference model from a 2 % settling time (docs/architecture.md, numerical conventions).

        Parameters
        ----------
        ts : float
            Settling time in s, ``ts = 4/(zeta wn)`` (second order) or ``4/a0m`` (first order).
        zeta : float, optional
            Damping ratio of the second-order model, > 0. Default 1 (critically damped,
            no overshoot, which eq. (25) assumes).
        order : {1, 2}, optional
            Order of the reference model; must match the plant's. Default 2.
        """
        ts = _positive("settling time", ts)
        zeta = _positive("zeta", zeta)
        if order == 1:
            return cls(a0m=4.0 / ts, settling_s=ts, zeta=zeta)
        if order != 2:
            raise SpecError(f"order must be 1 or 2, got {order!r}")
        wn = 4.0 / (zeta * ts)
        return cls(a0m=wn * wn, a1m=2.0 * zeta * wn, settling_s=ts, zeta=zeta)

    @property
    def order(self) -> int:
        """Order of the reference model (1 or 2)."""
        return 1 if self.a1m is None else 2

    def for_order(self, order: int) -> "ReferenceModel":
        """The same specification for a plant of another order (needs ``settling_s``)."""
        if order == self.order:
            return self
        if self.settling_s is None:
            raise SpecError(
                f"the reference model is of order {self.order} but the plant of order {order}: "
                "give a1m for a second-order plant (or none for a first-order one), or a settling time"
            )
        return ReferenceModel.from_settling(self.settling_s, self.zeta or 1.0, order)

    @property
    def poles(self) -> list[complex]:
        """Poles of G_m(s) (1/s)."""
        if self.a1m is None:
            return [complex(-self.a0m)]
        disc = complex(self.a1m * self.a1m - 4.0 * self.a0m) ** 0.5
        return [(-self.a1m + disc) / 2.0, (-self.a1m - disc) / 2.0]

    @property
    def settling_estimate_s(self) -> float:
        """2 % settling time estimate ``4/sigma``, sigma the slowest pole's decay rate (s)."""
        return 4.0 / min(-p.real for p in self.poles)

    def tf(self):
        """G_m(s) as a python-control ``TransferFunction``."""
        import control

        den = [1.0, self.a0m] if self.a1m is None else [1.0, self.a1m, self.a0m]
        return control.tf([self.a0m], den)

    def to_dict(self) -> dict:
        """``a0m, a1m`` (and the specification it came from, when known)."""
        out = {"a0m": self.a0m, "a1m": self.a1m}
        if self.settling_s is not None:
            out.update(settling_s=self.settling_s, zeta=self.zeta)
        return out
