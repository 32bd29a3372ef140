"""The on-board 2-DOF PID of one axis, eq. (16)-(17) with the derivative filter of eq. (38).

    y_f = (alpha s + 1)/(tau s + 1) y
    u   = Kp [ beta r - y_f + (r - y_f)/(Ti s) + Td s/(N Td s + 1) (gamma r - y_f) ]

Discretisation at the control period ``dt`` (one block at a time):

- lead-lag ``F``: Tustin; when ``alpha > 0`` and ``tau < dt`` the SITL uses
  ``tau = dt`` (a pure lead is not realisable); ``alpha = tau = 0`` is ``y_f = y``;
- integral: forward Euler on the state ``I`` kept in volts, so a change of
  ``Kp`` or ``Ti`` does not step the output; anti-windup by clamping: the
  integral does not move when the output is saturated and the error would
  drive it further;
- derivative: backward Euler of ``Kp Td s/(N Td s + 1)``, state kept in volts;
- bumpless gain changes: on a new gain set the integral absorbs the jump of the
  P and D terms, so ``u`` is continuous (Astrom & Hagglund, bumpless parameter change).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields


@dataclass(frozen=True)
class PIDGains:
    """Gains of one axis (names as the HOV_<AX>_* parameters).

    Parameters
    ----------
    Kp : float
        Proportional gain, V/rad.
    Ti : float
        Integral time, s (> 0).
    Td : float
        Derivative time, s. Default 0.
    beta, gamma : float
        Set-point weights of P and D. Defaults 1, 0.
    N : float
        Derivative filter ratio of eq. (38). Default 0.1.
    alpha, tau : float
        Lead-lag filter on the measurement, s. Defaults 0, 0.
    """

    Kp: float
    Ti: float
    Td: float = 0.0
    beta: float = 1.0
    gamma: float = 0.0
    N: float = 0.1
    alpha: float = 0.0
    tau: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value):
                raise ValueError(f"{f.name} must be finite, got {value!r}")
        if self.Ti <= 0:
            raise ValueError(f"Ti must be > 0, got {self.Ti!r}")
        if self.N <= 0:
            raise ValueError(f"N must be > 0, got {self.N!r}")
        for name in ("Kp", "Td", "alpha", "tau"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")


class AxisController:
    """Discrete 2-DOF PID of one axis.

    Parameters
    ----------
    gains : PIDGains
        Initial gains.
    dt : float
        Control period, s. Default 0.01.
    u_max : float
        Output saturation, V. Default 10.
    """

    def __init__(self, gains: PIDGains, dt: float = 0.01, u_max: float = 10.0):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if not (math.isfinite(u_max) and u_max > 0):
            raise ValueError(f"u_max must be finite and > 0, got {u_max!r}")
        self.dt = dt
        self.u_max = u_max
        self.P = self.I = self.D = self.u = 0.0
        self.terms = (0.0, 0.0, 0.0)
        self._yf: float | None = None  # filtered measurement of the last step (None: not started)
        self._y = 0.0
        self._ed = 0.0  # derivative input gamma r - y_f of the last step
        self._r = 0.0
        self._set_gains(gains)

    def _set_gains(self, g: PIDGains) -> None:
        self.gains = g
        dt = self.dt
        tau = g.tau
        if g.alpha > 0 and tau < dt:
            tau = dt
        if tau > 0:  # Tustin of (alpha s + 1)/(tau s + 1)
            k = 2.0 / dt
            den = tau * k + 1.0
            self._f_b0 = (g.alpha * k + 1.0) / den
            self._f_b1 = (1.0 - g.alpha * k) / den
            self._f_a1 = (1.0 - tau * k) / den
        else:
            self._f_b0, self._f_b1, self._f_a1 = 1.0, 0.0, 0.0
        tf = g.N * g.Td
        self._d_pole = tf / (tf + dt)
        self._d_gain = g.Kp * g.Td / (tf + dt)
        self._ki_dt = g.Kp * dt / g.Ti

    def set_gains(self, gains: PIDGains) -> None:
        """Switch to new gains without a step in the output (bumpless)."""
        old_pd = self.P + self.D
        old = self.gains
        self._set_gains(gains)
        if self._yf is None:
            return
        g = gains
        self.P = g.Kp * (g.beta * self._r - self._yf)
        # D carries Kp Td times the filtered derivative: rescale it to the new Kp Td
        self.D = self.D * (g.Kp * g.Td / max(old.Kp * old.Td, 1e-300)) if g.Td > 0 else 0.0
        new_i = self.I + old_pd - (self.P + self.D)
        self.I = max(-self.u_max, min(self.u_max, new_i))

    def reset(self) -> None:
        """Zero the states (used while disarmed): the next step starts fresh."""
        self.P = self.I = self.D = self.u = 0.0
        self._yf = None

    def step(self, r: float, y: float) -> float:
        """One control step: set-point ``r`` (rad), measurement ``y`` (rad) -> effort (V), saturated."""
        g = self.gains
        if self._yf is None:  # start with the filters at rest on the first sample
            self._yf, self._y = y, y
            self._ed = g.gamma * r - y
        yf = self._f_b0 * y + self._f_b1 * self._y - self._f_a1 * self._yf
        ed = g.gamma * r - yf
        self.D = self._d_pole * self.D + self._d_gain * (ed - self._ed)
        self.P = g.Kp * (g.beta * r - yf)
        e = r - yf
        u_max = self.u_max
        i_now = self.I
        unsat = self.P + i_now + self.D
        u = u_max if unsat > u_max else (-u_max if unsat < -u_max else unsat)
        # The integral for the next step; frozen while saturated in the direction of the error.
        if not ((unsat >= u_max and e > 0) or (unsat <= -u_max and e < 0)):
            self.I += self._ki_dt * e
        self._y, self._yf, self._ed, self._r = y, yf, ed, r
        self.u = u
        self.terms = (self.P, i_now, self.D)  # the P, I, D of this step: they sum to u unless saturated
        return u
