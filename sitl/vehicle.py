"""The simulated vehicle without its radio: sensors, on-board controllers, delays, physics.

One call of :meth:`Vehicle.step` is one 0.01 s control period ``k``:

1. the encoders are read at ``t_k = k dt`` (quantized, with noise);
2. each axis controller computes its effort ``u_k`` from ``r`` and ``y_k``;
3. the mixer turns ``u_k + d_k`` into four saturated motor voltages, which reach
   the motors one control period later (computation delay) plus
   ``transport_steps`` periods (transport delay); the motors then lag with
   ``motor_tau``;
4. the physics integrates ``[t_k, t_{k+1}]``.

Time is ``steps * dt``: there is no clock in here.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass

from sitl.controller import AxisController, PIDGains
from sitl.param_table import AXES, ParamTable
from sitl.physics import HoverConstants, HoverPhysics, mix

_SUFFIX_TO_FIELD = {"KP": "Kp", "TI": "Ti", "TD": "Td", "BETA": "beta", "GAMMA": "gamma", "N": "N", "ALPHA": "alpha", "TAU": "tau"}
DISTURBANCE_MAX_V = 20.0


@dataclass
class AxisSample:
    """What one axis did in one control step: angles rad, efforts V."""

    desired: float
    achieved: float
    u: float
    P: float
    I: float  # noqa: E741 - the PID's integral term, named as in PID_TUNING
    D: float
    FF: float  # 0 unless saturated: then u - (P + I + D), so that u = P + I + D + FF always
    d: float


@dataclass
class StepSample:
    """One control step: time ``t`` (s), measured angles (rad), body rates (rad/s), axes."""

    step: int
    t: float
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    axes: tuple


def wrap_pi(angle: float) -> float:
    """Angle wrapped to [-pi, pi), rad."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def gains_from_table(table: ParamTable, ax: str) -> PIDGains:
    """PIDGains of axis ``ax`` from the parameter table."""
    return PIDGains(**{_SUFFIX_TO_FIELD[k]: v for k, v in table.axis_gains(ax).items()})


class Vehicle:
    """Hover rig with its on-board 2-DOF PIDs.

    Parameters
    ----------
    seed : int
        Seed of the encoder noise. Default 0.
    constants : HoverConstants or None
        Physical constants; default ``HoverConstants()``.
    dt : float
        Control period, s. Default 0.01.
    substeps : int
        Physics sub-steps per control period. Default 5.
    """

    def __init__(self, seed: int = 0, constants: HoverConstants | None = None, dt: float = 0.01, substeps: int = 5):
        self.constants = constants or HoverConstants()
        self.dt = dt
        self.physics = HoverPhysics(self.constants, dt=dt, substeps=substeps)
        self.params = ParamTable()
        self.controllers = [AxisController(gains_from_table(self.params, ax), dt=dt, u_max=self.constants.v_max) for ax in AXES]
        self.rng = random.Random(seed)
        self.steps = 0
        self.armed = False
        self.setpoint = [0.0, 0.0, 0.0]  # roll, pitch, yaw, rad
        self.disturbance = [0.0, 0.0, 0.0]  # V added to each axis input
        self._disturbance_end: list[int | None] = [None, None, None]  # step at which it stops (None: held)
        self._pipeline = deque([(0.0, 0.0, 0.0, 0.0)] * (1 + self.constants.transport_steps))

    @property
    def time(self) -> float:
        """Vehicle time, s."""
        return self.steps * self.dt

    def set_param(self, name: str, value: float) -> tuple[bool, float]:
        """Set a parameter (KeyError if unknown); gains change bumplessly. Returns (accepted, stored)."""
        old = self.params.get(name)
        ok, stored = self.params.set(name, value)
        if ok and stored != old:
            ax = name.split("_")[1]
            try:
                gains = gains_from_table(self.params, ax)
            except ValueError:
                self.params.set(name, old)  # a combination the controller cannot run
                return False, old
            self.controllers[AXES.index(ax)].set_gains(gains)
        return ok, stored

    def arm(self, armed: bool) -> None:
        """Arm (controllers run, motors powered) or disarm (motors at 0 V, controllers reset)."""
        if armed and not self.armed:
            for c in self.controllers:
                c.reset()
        self.armed = bool(armed)

    def set_disturbance(self, axis: int, volts: float, duration: float = 0.0) -> None:
        """Add ``volts`` (V) to the input of ``axis`` (0 roll, 1 pitch, 2 yaw) for ``duration`` s (0: held)."""
        if axis not in (0, 1, 2):
            raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
        if not (math.isfinite(volts) and abs(volts) <= DISTURBANCE_MAX_V):
            raise ValueError(f"volts must be finite and within +-{DISTURBANCE_MAX_V}, got {volts!r}")
        if not (math.isfinite(duration) and duration >= 0):
            raise ValueError(f"duration must be finite and >= 0, got {duration!r}")
        self.disturbance[axis] = float(volts)
        self._disturbance_end[axis] = self.steps + max(1, round(duration / self.dt)) if duration > 0 else None

    def set_setpoint(self, roll: float, pitch: float, yaw: float) -> None:
        """Hold a new attitude set-point (rad); refuses non-finite values."""
        if not all(math.isfinite(v) for v in (roll, pitch, yaw)):
            raise ValueError("set-point angles must be finite")
        self.setpoint = [float(roll), float(pitch), float(yaw)]

    def _encoder(self, angle: float) -> float:
        c = self.constants
        noisy = angle + (self.rng.gauss(0.0, c.noise_std) if c.noise_std > 0 else 0.0)
        return round(noisy / c.quantum) * c.quantum if c.quantum > 0 else noisy

    def step(self) -> StepSample:
        """Run one control period and return what was measured and commanded at its start."""
        s = self.physics.state
        t = self.time
        y = (self._encoder(s.roll), self._encoder(s.pitch), self._encoder(s.yaw))
        rates = (s.p, s.q, s.r)
        for i, end in enumerate(self._disturbance_end):
            if end is not None and self.steps >= end:
                self.disturbance[i] = 0.0
                self._disturbance_end[i] = None
        axes = []
        efforts = [0.0, 0.0, 0.0]
        for i, ctrl in enumerate(self.controllers):
            r = self.setpoint[i]
            if i == 2:  # yaw: track the equivalent set-point nearest the (unwrapped) angle
                r = y[2] + wrap_pi(r - y[2])
            if self.armed:
                u = ctrl.step(r, y[i])
                efforts[i] = u + self.disturbance[i]
                p, i_term, d_term = ctrl.terms
                axes.append(AxisSample(r, y[i], u, p, i_term, d_term, u - (p + i_term + d_term), self.disturbance[i]))
            else:
                axes.append(AxisSample(r, y[i], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        volts = mix(efforts[0], efforts[1], efforts[2], self.constants.v_max) if self.armed else (0.0, 0.0, 0.0, 0.0)
        self._pipeline.append(volts)
        self.physics.step(self._pipeline.popleft())
        sample = StepSample(self.steps, t, y[0], y[1], wrap_pi(y[2]), *rates, tuple(axes))
        self.steps += 1
        return sample
