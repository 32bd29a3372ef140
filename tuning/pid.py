"""The 2-DOF PID of eq. (16)-(17) with the derivative filter of eq. (38) and the lead-lag F(s).

    y_f = F(s) y,   F(s) = (alpha s + 1)/(tau s + 1)
    u   = Kp [ beta r - y_f + (r - y_f)/(Ti s) + Td s/(N Td s + 1) (gamma r - y_f) ]

This is the controller the SITL runs (docs/interfaces.md section 2). Eq. (38) is
taken literally: the derivative filter time constant is ``N*Td``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from tuning.errors import SpecError

__all__ = ["PID2DOF"]


def _number(name: str, value: float, *, low: float | None = None, strict: bool = False) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise SpecError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise SpecError(f"{name} must be finite, got {value!r}")
    if low is not None and (out < low or (strict and out == low)):
        raise SpecError(f"{name} must be {'>' if strict else '>='} {low:g}, got {out:g}")
    return out


@dataclass(frozen=True)
class PID2DOF:
    """Gains of the 2-DOF PID with lead-lag measurement filter.

    Parameters
    ----------
    Kp : float
        Proportional gain (plant input units per output unit, V/rad on the rig); non-zero.
    Ti : float
        Integral time in s, > 0.
    Td : float, optional
        Derivative time in s, >= 0. Default 0.
    beta, gamma : float, optional
        Proportional and derivative set-point weights. Defaults 1 and 0.
    N : float, optional
        Derivative filter factor of eq. (38) (filter time constant ``N*Td``), > 0. Default 0.1.
    alpha, tau : float, optional
        Lead and lag time constants of F(s) in s, >= 0. ``alpha > 0`` needs ``tau > 0``
        for a proper controller. Defaults 0.
    """

    Kp: float
    Ti: float
    Td: float = 0.0
    beta: float = 1.0
    gamma: float = 0.0
    N: float = 0.1
    alpha: float = 0.0
    tau: float = 0.0

    def __post_init__(self) -> None:
        kp = _number("Kp", self.Kp)
        if kp == 0.0:
            raise SpecError("Kp must be non-zero")
        object.__setattr__(self, "Kp", kp)
        object.__setattr__(self, "Ti", _number("Ti", self.Ti, low=0.0, strict=True))
        object.__setattr__(self, "Td", _number("Td", self.Td, low=0.0))
        object.__setattr__(self, "beta", _number("beta", self.beta))
        object.__setattr__(self, "gamma", _number("gamma", self.gamma))
        object.__setattr__(self, "N", _number("N", self.N, low=0.0, strict=True))
        object.__setattr__(self, "alpha", _number("alpha", self.alpha, low=0.0))
        object.__setattr__(self, "tau", _number("tau", self.tau, low=0.0))

    def to_dict(self) -> dict[str, float]:
        """``Kp, Ti, Td, beta, gamma, N, alpha, tau``."""
        return asdict(self)

    @property
    def proper(self) -> bool:
        """False for a lead ``alpha > 0`` with ``tau = 0`` (F(s) not realisable)."""
        return not (self.alpha > 0.0 and self.tau == 0.0)

    def realised(self, tau_min: float) -> "PID2DOF":
        """Copy with ``tau = max(tau, tau_min)`` where F(s) needs a lag (the SITL's rule with its sample time)."""
        if self.proper:
            return self
        return replace(self, tau=_number("tau_min", tau_min, low=0.0, strict=True))

    def state_space(self):
        """The controller as a python-control ``StateSpace`` from ``[r, y]`` to ``u``.

        States (only those present): F(s) lag, integral, derivative filter.

        Raises
        ------
        SpecError
            If F(s) is improper (``alpha > 0``, ``tau = 0``): use :meth:`realised`.
        """
        import control

        if not self.proper:
            raise SpecError("alpha > 0 with tau = 0 makes F(s) improper: give tau > 0 (e.g. the sample time)")
        names = []
        if self.tau > 0.0:
            names.append("f")
        names.append("i")
        if self.Td > 0.0:
            names.append("d")
        n = len(names)
        idx = {k: i for i, k in enumerate(names)}
        # Signals as rows over [states..., r, y].
        r = np.zeros(n + 2)
        r[n] = 1.0
        y = np.zeros(n + 2)
        y[n + 1] = 1.0

        def state(k: str) -> np.ndarray:
            v = np.zeros(n + 2)
            v[idx[k]] = 1.0
            return v

        deriv = {}
        if self.tau > 0.0:
            ratio = self.alpha / self.tau
            yf = ratio * y + (1.0 - ratio) * state("f")
            deriv["f"] = (y - state("f")) / self.tau
        else:
            yf = y
        deriv["i"] = (r - yf) / self.Ti
        u_rows = self.beta * r - yf + state("i")
        if self.Td > 0.0:
            v = self.gamma * r - yf
            deriv["d"] = (v - state("d")) / (self.N * self.Td)
            u_rows = u_rows + (v - state("d")) / self.N
        u_rows = self.Kp * u_rows
        M = np.array([deriv[k] for k in names])
        return control.ss(M[:, :n], M[:, n:], u_rows[None, :n], u_rows[None, n:])

    def feedback_ss(self):
        """``PID_y(s) F(s)`` (from y to -u) as a ``StateSpace``: the controller in the loop."""
        import control

        sys = self.state_space()
        return control.ss(sys.A, sys.B[:, 1:2], -sys.C, -sys.D[:, 1:2])

    def setpoint_ss(self):
        """``PID_r(s)`` (from r to u) as a ``StateSpace``."""
        import control

        sys = self.state_space()
        return control.ss(sys.A, sys.B[:, 0:1], sys.C, sys.D[:, 0:1])

    @property
    def hf_gain(self) -> float:
        """High-frequency gain of ``PID_y F`` (V/rad on the rig): the jump in u per unit jump in y."""
        return float(abs(self.feedback_ss().D[0, 0]))
