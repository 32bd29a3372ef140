"""The rate plant of a PX4 test record (torque set-point -> body rate), and what physics expects of it on SIH.

The fit is :func:`identification.fit_axis` with the ``foptd`` structure ``b0/(s + a0) e^{-Ls}``
on the record's step part (before its torque step), from ``vehicle_torque_setpoint`` to
``vehicle_angular_velocity`` at the logged rate, as the ArduCopter pipeline does from
``PID_TUNING``.

SIH's physics (the peer's README): roll torque ``L·T_MAX·(−m0+m1+m2−m3)`` of the motor commands
``m``, motor lag ``SIH_T_TAU``, angular damping ``SIH_KDW``, inertia ``SIH_IXX``. PX4's allocator
(pseudo-inverse, roll/pitch columns normalized to an rms of 1 over half the motors) gives each
motor ``±1/√2`` per unit roll torque set-point, so ``b0 = 4·L·T_MAX/(√2·I)`` and ``a0 = KDW/I``.
The FOPTD structure lumps the motor lag (and the 40 Hz gyro filter) into ``L``, which biases its
``b0`` a little; :func:`expected_fit` measures that bias by fitting the same structure to the
physical model driven by the record's own input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from assistant.vehicles.px4.flight import Px4Record

__all__ = ["RateFit", "fit_rate", "SihPhysics", "SIH", "expected_fit", "torque_step_equivalent"]


@dataclass(frozen=True)
class RateFit:
    """A rate-plant fit: ``b0`` (rad/s² per unit torque set-point), ``a0`` (1/s), ``L`` (s), the intervals and the fit."""

    axis: str
    b0: float
    a0: float
    L: float
    b0_ci: tuple[float, float]
    a0_ci: tuple[float, float]
    L_ci: tuple[float, float]
    fit_r2: float
    ident: Any

    def to_dict(self) -> dict[str, Any]:
        return {"axis": self.axis, "b0": self.b0, "a0": self.a0, "L": self.L, "b0_ci": list(self.b0_ci),
                "a0_ci": list(self.a0_ci), "L_ci": list(self.L_ci), "fit_r2": self.fit_r2,
                "warnings": list(self.ident.warnings)}


def _step_part(rec: Px4Record) -> np.ndarray:
    return rec.t < (rec.t_dist if rec.t_dist is not None else rec.t_end)


def fit_rate(rec: Px4Record) -> RateFit:
    """FOPTD fit of the record's step part, torque set-point -> body rate, without unrecorded input steps.

    ``a0`` is held at its physical bound 0 where the fit without the bound is past it within its interval
    (:func:`identification.fit_axis`; the fit's warnings say so, ``a0_ci`` is then ``[0, upper limit]``).

    Raises
    ------
    identification.NotIdentifiableError
        The data do not identify the model.
    """
    from identification import StepData, fit_axis

    sel = _step_part(rec)
    data = StepData(t=rec.t[sel], u=rec.u[sel], y=rec.rate[sel], r=rec.rate_target[sel], d=np.zeros(int(sel.sum())),
                    axis=rec.axis, source="px4 ULog vehicle_torque_setpoint -> vehicle_angular_velocity", loop="rate")
    # No unrecorded input steps (disturbances=0): the step part ends before the flight's torque step, and SIH has
    # no other load (no wind; the motors follow the torque set-point to 1e-8, unsaturated). Free steps trade off
    # against a0 and L on SIH's gyro noise: one flight's fit took a +0.0022 step in the hold with a0 = -0.20 /s and
    # L = 0.014 s (a0 held at 0: L 0.014 s still), where without it the same record gave b0 99.6, a0 0.81, L 0.042 s
    ident = fit_axis(data, "foptd", u_limit=None, disturbances=0)
    m = ident.model
    lo, hi = ident.extra.get("a0_ci", (math.nan, math.nan))
    return RateFit(axis=rec.axis, b0=float(m.b0), a0=float(m.a0), L=float(m.L),
                   b0_ci=(float(ident.b0_ci[0]), float(ident.b0_ci[1])), a0_ci=(float(lo), float(hi)),
                   L_ci=(float(ident.L_ci[0]), float(ident.L_ci[1])), fit_r2=float(ident.fit_r2), ident=ident)


@dataclass(frozen=True)
class SihPhysics:
    """SIH's quad X (airframe 10040 defaults, the peer's README): the rate plant per axis from first principles.

    Parameters are SI: arm ``L`` (m), ``T_MAX`` (N) and ``Q_MAX`` (N m) per motor, inertia (kg m²),
    ``KDW`` angular damping (N m s/rad), ``T_TAU`` motor lag (s), ``gyro_cutoff`` (Hz, 2nd order).
    """

    arm: float = 0.2
    t_max: float = 5.0
    q_max: float = 0.1
    inertia: tuple[float, float, float] = (0.025, 0.025, 0.030)
    kdw: float = 0.025
    t_tau: float = 0.05
    gyro_cutoff: float = 40.0

    def b0(self, axis: str) -> float:
        """rad/s² per unit torque set-point: 4 motors x 1/√2 (roll/pitch) or x 1 (yaw, normalized by its max)."""
        k = ("roll", "pitch", "yaw").index(axis)
        torque = 4.0 * self.arm * self.t_max / math.sqrt(2.0) if k < 2 else 4.0 * self.q_max
        return torque / self.inertia[k]

    def a0(self, axis: str) -> float:
        return self.kdw / self.inertia[("roll", "pitch", "yaw").index(axis)]

    def torque_step(self, axis: str, rise: float, mass: float = 1.0, g: float = 9.80665) -> float:
        """The CA_ROTORn_CT torque step in torque set-point units (roll +: right down; pitch −: nose down).

        The allocator, believing two rotors ``1 + rise`` times stronger, keeps their commands in the ratio
        ``1 : 1 + rise`` to the other two; with the real total thrust at the weight (each motor ``m_h`` =
        ``m g / (4 T_MAX)`` on average) the pairs differ by ``2 m_h rise / (2 + rise)``. Roll/pitch torque
        ``2 L T_MAX`` times that, yaw ``2 Q_MAX`` times it (magnitude), over the torque of a unit set-point.
        """
        k = ("roll", "pitch", "yaw").index(axis)
        m_h = mass * g / (4.0 * self.t_max)
        diff = 2.0 * m_h * rise / (2.0 + rise)
        if k < 2:
            return (1.0 if k == 0 else -1.0) * 2.0 * self.arm * self.t_max * diff / (4.0 * self.arm * self.t_max / math.sqrt(2.0))
        return 2.0 * self.q_max * diff / (4.0 * self.q_max)

    def simulate(self, axis: str, t: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The body rate the physics gives for the input ``u`` (held between samples), through the gyro filter."""
        from scipy import signal

        wc = 2 * math.pi * self.gyro_cutoff
        butter = wc * np.exp(1j * np.array([0.75, -0.75]) * math.pi)  # 2nd-order Butterworth poles
        poles = np.concatenate([[-self.a0(axis), -1.0 / self.t_tau], butter])
        a, b, c, d = signal.zpk2ss([], poles, self.b0(axis) / self.t_tau * wc * wc)
        dt = float(np.median(np.diff(t)))
        ad, bd, cd, dd, _ = signal.cont2discrete((a, b, c, d), dt, method="zoh")
        grid = np.arange(t[0], t[-1] + 0.5 * dt, dt)
        ug = u[np.clip(np.searchsorted(t, grid, side="right") - 1, 0, u.size - 1)]
        _, y, _ = signal.dlsim((ad, bd, cd, dd, dt), ug - ug[0])
        return np.interp(t, grid, np.ravel(y))


SIH = SihPhysics()


def expected_fit(rec: Px4Record, physics: SihPhysics = SIH) -> dict[str, float]:
    """The FOPTD fit physics predicts for this record: ``fit_rate`` of the physical model driven by the record's input.

    Returns ``{"b0_physics", "a0_physics", "b0", "a0", "L"}``: the model's own b0/a0 and what an
    FOPTD fit of its noise-free response to the same ``u`` gives (the structure's bias, no noise).
    """
    sel = _step_part(rec)
    t, u = rec.t[sel], rec.u[sel]
    y = physics.simulate(rec.axis, t, u) + float(np.mean(rec.rate[sel][:10]))
    twin = Px4Record(axis=rec.axis, t=t, r=rec.r[sel], y=rec.y[sel], u=u, rate=y, rate_target=rec.rate_target[sel],
                     t_step=rec.t_step, t_back=rec.t_back, t_dist=None, t_off=rec.t_end, t_end=rec.t_end,
                     amplitude=rec.amplitude, disturbance=0.0)
    fit = fit_rate(twin)
    return {"b0_physics": physics.b0(rec.axis), "a0_physics": physics.a0(rec.axis), "b0": fit.b0, "a0": fit.a0, "L": fit.L}


def torque_step_equivalent(rec: Px4Record, fit: RateFit) -> float:
    """The torque step of ``rec`` in torque set-point units, from the fitted plant equation.

    With ``ω' = -a0 ω + b0 (u(t - L) + d)``: ``d = (ω' + a0 ω)/b0 - u(t - L)`` averaged over the
    last 60 % of the torque step (right also while the loop still recovers), as the ArduCopter
    pipeline measures its motor-loss step.

    Raises
    ------
    ValueError
        The record has no torque step, or too few samples in it.
    """
    if rec.t_dist is None:
        raise ValueError(f"{rec.axis}: the test had no torque step")
    t, u, w = rec.t, rec.u, rec.rate
    win = (t >= rec.t_dist + 0.4 * (rec.t_off - rec.t_dist)) & (t < rec.t_off)
    if win.sum() < 5:
        raise ValueError(f"{rec.axis}: too few samples in the torque step")
    u_delayed = np.interp(t - fit.L, t, u)
    d = (np.gradient(w, t) + fit.a0 * w) / fit.b0 - u_delayed
    return float(np.mean(d[win]))
