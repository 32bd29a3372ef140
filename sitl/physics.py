"""Rigid-body dynamics of the 3-DOF hover rig (a quadrotor on a pivot).

Pure-Python scalar arithmetic on purpose: the inner loop runs ``substeps`` times
per 0.01 s control step and numpy's per-call overhead would cost the 100x
real-time target.

Motor layout (seen from above, ``x`` forward, ``y`` right, ``z`` down)::

        front (f)
    left (l)   right (r)
        back (b)

Each motor ``i`` makes a thrust ``F_i = KF * v_i`` (``v_i`` the lagged motor
voltage) on an arm of length ``ARM``; front/back spin one way, left/right the
other, so each makes a reaction torque ``KT * v_i`` of opposite signs about yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class HoverConstants:
    """Physical constants of the simulated rig.

    The defaults make roll and pitch identify as ``0.1/s^2 e^{-0.12 s}``
    (``2 ARM KF / J_ROLL = 0.1 rad/s^2 per V``; delays: see ``docs/sitl.md``).

    Parameters
    ----------
    arm : float
        Motor arm from the pivot, m. Default 0.2.
    kf : float
        Thrust per motor volt, N/V. Default 0.1.
    kt : float
        Reaction torque per motor volt, N*m/V. Default 0.01.
    j_roll, j_pitch, j_yaw : float
        Principal inertias about the pivot, kg*m^2. Defaults 0.4, 0.4, 0.8.
    friction_roll, friction_pitch, friction_yaw : float
        Viscous friction, N*m*s/rad. Defaults 0.0008, 0.0008, 0.004 (0.002/s, 0.002/s, 0.005/s).
    pendulum : float
        Gravity torque gain ``m g h``, N*m/rad; positive = centre of mass above
        the pivot (destabilising). Default 0.0008 (0.002 rad/s^2 per rad).
    motor_tau : float
        First-order motor lag, s. Default 0.055.
    transport_steps : int
        Transport delay in control steps. Default 5 (0.05 s).
    v_max : float
        Motor voltage saturation, V. Default 10.
    stop_angle : float
        Mechanical stop of roll and pitch, rad. Default 0.65 (about 37 deg).
    quantum : float
        Encoder resolution, rad. Default 0.04 deg.
    noise_std : float
        Encoder noise standard deviation before quantization, rad. Default 0.01 deg.
    """

    arm: float = 0.2
    kf: float = 0.1
    kt: float = 0.01
    j_roll: float = 0.4
    j_pitch: float = 0.4
    j_yaw: float = 0.8
    friction_roll: float = 0.0008
    friction_pitch: float = 0.0008
    friction_yaw: float = 0.004
    pendulum: float = 0.0008
    motor_tau: float = 0.055
    transport_steps: int = 5
    v_max: float = 10.0
    stop_angle: float = 0.65
    quantum: float = math.radians(0.04)
    noise_std: float = math.radians(0.01)

    def __post_init__(self):
        for name in ("arm", "kf", "kt", "j_roll", "j_pitch", "j_yaw", "motor_tau", "v_max", "stop_angle"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        for name in ("friction_roll", "friction_pitch", "friction_yaw", "quantum", "noise_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not math.isfinite(self.pendulum):
            raise ValueError(f"pendulum must be finite, got {self.pendulum!r}")
        if int(self.transport_steps) != self.transport_steps or self.transport_steps < 0:
            raise ValueError(f"transport_steps must be an integer >= 0, got {self.transport_steps!r}")

    @property
    def b0_roll(self) -> float:
        """Roll input gain ``2 ARM KF / J_ROLL``, rad/s^2 per axis volt."""
        return 2.0 * self.arm * self.kf / self.j_roll

    @property
    def b0_pitch(self) -> float:
        """Pitch input gain ``2 ARM KF / J_PITCH``, rad/s^2 per axis volt."""
        return 2.0 * self.arm * self.kf / self.j_pitch

    @property
    def b0_yaw(self) -> float:
        """Yaw input gain ``4 KT / J_YAW``, rad/s^2 per axis volt."""
        return 4.0 * self.kt / self.j_yaw


def mix(u_roll: float, u_pitch: float, u_yaw: float, v_max: float) -> tuple[float, float, float, float]:
    """Axis efforts (V) to saturated motor voltages ``(front, back, right, left)`` (V).

    Roll torque ``ARM*KF*(v_r - v_l) = 2 ARM KF u_roll``; pitch likewise with
    front/back; yaw ``KT*(v_f + v_b - v_r - v_l) = 4 KT u_yaw``. Each motor
    saturates at ``+-v_max`` after mixing, so a large yaw effort eats roll
    authority, as on the rig.
    """
    def sat(v):
        return v_max if v > v_max else (-v_max if v < -v_max else v)

    return (sat(u_pitch + u_yaw), sat(-u_pitch + u_yaw), sat(u_roll - u_yaw), sat(-u_roll - u_yaw))


@dataclass
class HoverState:
    """Euler angles (rad, ZYX), body rates (rad/s), motor voltages after the lag (V)."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    p: float = 0.0
    q: float = 0.0
    r: float = 0.0
    motors: list = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])


class HoverPhysics:
    """Fixed-step integration of the pivot dynamics.

    Parameters
    ----------
    constants : HoverConstants
        Physical constants.
    dt : float
        Control period, s. Default 0.01.
    substeps : int
        Integration steps per control period. Default 5 (2 ms).
    """

    def __init__(self, constants: HoverConstants | None = None, dt: float = 0.01, substeps: int = 5):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.c = constants or HoverConstants()
        self.dt = dt
        self.substeps = int(substeps)
        self.h = dt / self.substeps
        # Exact discretisation of the first-order motor lag over one sub-step.
        self._lag = 1.0 - math.exp(-self.h / self.c.motor_tau)
        self.state = HoverState()
        self.external = [0.0, 0.0, 0.0]  # extra body torques (N*m), e.g. a push

    def step(self, volts: tuple[float, float, float, float]) -> None:
        """Advance one control period with motor commands ``(front, back, right, left)`` in V.

        Per sub-step: Euler on the rates, the angles from the mid-step rates.
        """
        c = self.c
        s = self.state
        vf_cmd, vb_cmd, vr_cmd, vl_cmd = volts
        vf, vb, vr, vl = s.motors
        roll, pitch, yaw, p, q, r = s.roll, s.pitch, s.yaw, s.p, s.q, s.r
        h, lag = self.h, self._lag
        arm_kf, kt = c.arm * c.kf, c.kt
        jx, jy, jz = c.j_roll, c.j_pitch, c.j_yaw
        cx, cy, cz = c.friction_roll, c.friction_pitch, c.friction_yaw
        mgh = c.pendulum
        ex, ey, ez = self.external
        stop = c.stop_angle
        for _ in range(self.substeps):
            vf += (vf_cmd - vf) * lag
            vb += (vb_cmd - vb) * lag
            vr += (vr_cmd - vr) * lag
            vl += (vl_cmd - vl) * lag
            sr, cr = math.sin(roll), math.cos(roll)
            sp, cp = math.sin(pitch), math.cos(pitch)
            tx = arm_kf * (vr - vl) + mgh * sr * cp - cx * p + ex
            ty = arm_kf * (vf - vb) + mgh * sp - cy * q + ey
            tz = kt * (vf + vb - vr - vl) - cz * r + ez
            # Euler's equations: the gyroscopic cross terms couple the axes.
            dp = h * (tx - (jz - jy) * q * r) / jx
            dq = h * (ty - (jx - jz) * p * r) / jy
            dr = h * (tz - (jy - jx) * p * q) / jz
            # Angles from the mid-step rates: exact for a constant acceleration (plain
            # semi-implicit Euler would lead the response by h/2).
            pm, qm, rm = p + 0.5 * dp, q + 0.5 * dq, r + 0.5 * dr
            p, q, r = p + dp, q + dq, r + dr
            tp = sp / cp
            roll += h * (pm + (qm * sr + rm * cr) * tp)
            pitch += h * (qm * cr - rm * sr)
            yaw += h * (qm * sr + rm * cr) / cp
            # Mechanical stops: inelastic, the rate into the stop is lost.
            if roll > stop or roll < -stop:
                roll = stop if roll > 0 else -stop
                p = 0.0
            if pitch > stop or pitch < -stop:
                pitch = stop if pitch > 0 else -stop
                q = 0.0
        s.roll, s.pitch, s.yaw, s.p, s.q, s.r = roll, pitch, yaw, p, q, r
        s.motors[0], s.motors[1], s.motors[2], s.motors[3] = vf, vb, vr, vl
