"""Flying a PX4 multicopter over MAVLink for tuning: arm in Hold, take off, offboard attitude steps,
the control allocator's torque step, back to Hold, land.

Every wait is in vehicle time (``ATTITUDE.time_boot_ms``) under a monotonic wall deadline
scaled by ``speed_floor``, so the firmware may run at any SITL speed factor.

Excitation: ``SET_ATTITUDE_TARGET`` in OFFBOARD (attitude quaternion, body rates ignored,
type_mask 7) with a normalized collective thrust (the hover thrust measured in Hold, with a
small altitude correction); PX4 applies an attitude set-point as a step. Between axes the
vehicle holds position (``SET_POSITION_TARGET_LOCAL_NED``, velocity x/y 0, position z).

Disturbance (any PX4 multicopter): the allocator's thrust coefficients ``CA_ROTORn_CT`` of two
rotors raised x1.25 in flight. The allocator then commands those rotors 11 % less and the other
two 11 % more: a torque step, total thrust unchanged; the original values end it. Roll: the
right pair (0, 3); pitch: the front pair (0, 2); yaw: the diagonal pair (0, 1), which spin the
same way (roll and pitch cancel, a yaw torque stays).

The samples (controller output, body rate, rate set-point, attitude) come from the vehicle's
ULog (:mod:`assistant.vehicles.px4.ulog`); a test here records the phase times.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from assistant.link import CommandRejectedError, Link, LinkTimeoutError
from assistant.params import ParamClient, ParamError, ParamTimeoutError
from assistant.vehicles.base import LinkFailsafe
from contract import euler_from_quaternion, quaternion_from_euler

__all__ = [
    "DISTURB_ROTORS",
    "Px4Flight",
    "Px4Plan",
    "Px4Record",
    "Px4Telemetry",
    "Px4Test",
    "Px4FlightError",
    "Px4EnvelopeError",
    "custom_mode",
    "DLL_ACTIONS",
]

AXES = ("roll", "pitch", "yaw")
DISTURB_ROTORS: dict[str, tuple[int, ...]] = {"roll": (0, 3), "pitch": (0, 2), "yaw": (0, 1)}
_MAIN_AUTO, _MAIN_OFFBOARD = 4, 6
_SUB_TAKEOFF, _SUB_LOITER, _SUB_LAND = 2, 3, 6
_MAV_CMD_ARM = 400
_MAV_CMD_NAV_TAKEOFF = 22
_MAV_CMD_NAV_LAND = 21
_MAV_CMD_DO_SET_MODE = 176
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_ATTITUDE_ONLY = 0b0000_0111  # SET_ATTITUDE_TARGET type_mask: body rates ignored
_HOLD_MASK = 2531  # SET_POSITION_TARGET_LOCAL_NED: velocity x, y and position z used, yaw used
_MAV_FRAME_LOCAL_NED = 1
# msg id -> rate multiplier of the requested rate: ATTITUDE, ATTITUDE_TARGET at it; position slower
_STREAMS = {30: 1.0, 83: 1.0, 32: 0.4, 33: 0.2, 245: 0.1}
_SETPOINT_S = 0.02  # set-points every 20 ms of vehicle time (50 Hz)
_FOLLOWED_RAD = math.radians(1.0)  # a set-point counts as followed when ATTITUDE_TARGET is this close to it


def custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT ``custom_mode`` of a main/sub mode (``main << 16 | sub << 24``)."""
    return (main << 16) | (sub << 24)


HOLD_MODE = custom_mode(_MAIN_AUTO, _SUB_LOITER)  # PX4's Hold = AUTO.LOITER
OFFBOARD_MODE = custom_mode(_MAIN_OFFBOARD)


#: PX4's ``NAV_DLL_ACT`` values -> (what the vehicle does on a lost data link, whether it lands or returns).
DLL_ACTIONS: dict[int, tuple[str, bool]] = {
    0: ("disabled: the vehicle keeps flying where mavtune left it", False), 1: ("Hold: it loiters in place", False),
    2: ("Return", True), 3: ("Land", True), 5: ("Terminate: it falls", False), 6: ("Disarm: it falls", False),
}


class Px4FlightError(RuntimeError):
    """A flight step did not happen (mode, arming, take-off, landing, a parameter echo)."""


class Px4EnvelopeError(Px4FlightError):
    """The attitude left the envelope during a test."""


class Px4Telemetry:
    """Link listener keeping what the flight needs, in vehicle time (s).

    ``att``: ATTITUDE ``t, roll, pitch, yaw, p, q, r`` (rad, rad/s); ``thrust``: ATTITUDE_TARGET
    ``t, thrust``; ``z``/``vz`` local NED (m, m/s); ``rel_alt``/``amsl`` (m) from GLOBAL_POSITION_INT;
    ``mode`` (custom_mode), ``armed`` from HEARTBEAT; ``texts`` STATUSTEXTs.
    """

    def __init__(self, link: Link) -> None:
        self.link = link
        self._cond = threading.Condition()
        self.t: float | None = None
        self.att: list[tuple[float, ...]] = []
        self.thrust: list[tuple[float, float]] = []
        self.target: tuple[float, float, float, float] | None = None  # the last ATTITUDE_TARGET: t, roll, pitch, yaw
        self.z = math.nan
        self.vz = math.nan
        self.rel_alt = math.nan
        self.amsl = math.nan
        self.mode: int | None = None
        self.armed = False
        self.landed_state = 0
        self.texts: list[tuple[float, str]] = []
        link.add_listener(self._on)

    def close(self) -> None:
        self.link.remove_listener(self._on)

    @property
    def vehicle_time(self) -> float | None:
        """Latest ATTITUDE time, s."""
        return self.t

    @property
    def first_time(self) -> float | None:
        return self.att[0][0] if self.att else None

    def _on(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "ATTITUDE":
            t = msg.time_boot_ms / 1000.0
            with self._cond:
                if self.t is None or t > self.t:
                    self.t = t
                    self.att.append((t, msg.roll, msg.pitch, msg.yaw, msg.rollspeed, msg.pitchspeed, msg.yawspeed))
                self._cond.notify_all()
        elif kind == "ATTITUDE_TARGET":
            t = msg.time_boot_ms / 1000.0
            self.thrust.append((t, float(msg.thrust)))
            roll, pitch, yaw = euler_from_quaternion(msg.q)
            with self._cond:
                self.target = (t, roll, pitch, yaw)
        elif kind == "HEARTBEAT":
            with self._cond:
                self.mode = int(msg.custom_mode)
                self.armed = bool(msg.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
                self._cond.notify_all()
        elif kind == "LOCAL_POSITION_NED":
            self.z, self.vz = float(msg.z), float(msg.vz)
        elif kind == "GLOBAL_POSITION_INT":
            self.rel_alt, self.amsl = msg.relative_alt / 1000.0, msg.alt / 1000.0
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif kind == "STATUSTEXT":
            self.texts.append((self.t or 0.0, str(msg.text)))

    def wait_until(self, t_vehicle: float, wall_timeout: float) -> float:
        """Block until vehicle time reaches ``t_vehicle``; returns it (monotonic wall deadline)."""
        deadline = time.monotonic() + wall_timeout
        with self._cond:
            while self.t is None or self.t < t_vehicle:
                self.link.check()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkTimeoutError(f"vehicle time stuck at {self.t} s, wanted {t_vehicle:.2f} s "
                                           f"within {wall_timeout:g} s wall")
                self._cond.wait(min(remaining, 0.05))
            return self.t

    def attitude(self) -> tuple[float, ...]:
        with self._cond:
            return self.att[-1] if self.att else (0.0,) * 7


@dataclass(frozen=True)
class Px4Plan:
    """One axis test in vehicle time.

    Parameters
    ----------
    amplitude : float, optional
        Attitude step, rad. Default 0.1745 (10 deg; yaw the same).
    settle, hold, back : float, optional
        Level before the step, step held, level after it, s. Defaults 0.5, 1.0, 1.0: PX4's angle
        loop settles within 5 % in 0.3-0.7 s of either edge at its defaults and at mavtune's gains
        (measured on SIH: 1.0 s of the hold holds 97 % of 1.5 s's IAE). 1.5 s each until this
        version: 6 s more airborne per tune of two axes.
    disturbance : float, optional
        Relative rise of the two rotors' ``CA_ROTORn_CT`` (0.25: x1.25, a torque of 11 % of hover
        thrust times the arm); 0 = no torque step. Default 0.25.
    disturb, recover : float, optional
        Torque step held and level after it, s. Defaults 2.5, 0.5 (after it the position hold and the next
        test's own level phase; nothing is measured there, and after a flight's last test Hold recovers).
    reposition : float, optional
        Position hold between two axes' tests of one flight, s: it stops the drift the tilts left. Default
        0.5 (1.0 until this version; the next test's level and settle phases follow it).
    envelope : float, optional
        Abort when |roll| or |pitch| exceeds this, rad. Default 0.52 (30 deg).
    """

    amplitude: float = math.radians(10.0)
    settle: float = 0.5
    hold: float = 1.0
    back: float = 1.0
    disturbance: float = 0.25
    disturb: float = 2.5
    recover: float = 0.5
    reposition: float = 0.5
    envelope: float = math.radians(30.0)

    def __post_init__(self) -> None:
        for name in ("amplitude", "settle", "hold", "back", "disturbance", "disturb", "recover", "reposition",
                     "envelope"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if not 0 <= self.disturbance <= 1.0:
            raise ValueError(f"disturbance must be a relative CT rise in [0, 1], got {self.disturbance}")
        if self.hold <= 0 or min(self.settle, self.back, self.disturb, self.recover, self.reposition) < 0:
            raise ValueError("durations must be >= 0 s and hold > 0 s")
        if not 0 < abs(self.amplitude) < self.envelope <= math.radians(60.0):
            raise ValueError("need 0 < |amplitude| < envelope <= 60 deg")

    @property
    def duration(self) -> float:
        return self.settle + self.hold + self.back + (self.disturb + self.recover if self.disturbance else 0.0)


@dataclass(frozen=True)
class Px4Test:
    """The phase times (vehicle s) of one axis test as flown; the ULog gives its samples."""

    axis: str
    t0: float
    t_step: float
    t_back: float
    t_dist: float | None
    t_off: float
    t_end: float
    amplitude: float
    disturbance: float
    level_yaw: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ("axis", "t0", "t_step", "t_back", "t_dist", "t_off", "t_end",
                                               "amplitude", "disturbance")}


@dataclass
class Px4Record:
    """One axis test: samples (from the ULog) and phase times (vehicle s).

    The fields of :class:`assistant.vehicles.arducopter.flight.CopterRecord`: ``r`` the commanded attitude
    step (rad), ``y`` the measured angle (rad; yaw from the heading held at the start), ``u`` the
    rate controller's output (``vehicle_torque_setpoint``, normalized), ``rate``/``rate_target``
    the body rate and the attitude loop's rate set-point (rad/s). ``parts`` holds more logged
    series on the same time stamps (``attitude_sp``: the logged attitude set-point angle).
    """

    axis: str
    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    rate: np.ndarray
    rate_target: np.ndarray
    t_step: float
    t_back: float
    t_dist: float | None
    t_off: float
    t_end: float
    amplitude: float
    disturbance: float
    parts: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def max_gap(self) -> float:
        return float(np.max(np.diff(self.t))) if self.t.size > 1 else math.inf

    def to_step_data(self) -> Any:
        """The rate-plant data of the attitude step (before the torque step) as ``identification.StepData``:
        ``u`` the torque set-point, ``y`` the body rate (rad/s), ``r`` the rate set-point."""
        from identification import StepData

        sel = self.t < (self.t_dist if self.t_dist is not None else self.t_end)
        return StepData(t=self.t[sel], u=self.u[sel], y=self.rate[sel], r=self.rate_target[sel],
                        d=np.zeros(int(sel.sum())), axis=self.axis,
                        source="px4 ULog vehicle_torque_setpoint -> vehicle_angular_velocity", loop="rate")


class Px4Flight:
    """Flight operations on one link to a PX4 multicopter.

    Parameters
    ----------
    link : Link
        Open link with the vehicle heard.
    speed_floor : float, optional
        Slowest vehicle-time speed assumed for wall deadlines (vehicle s per wall s). Default 0.5.
    on_phase : callable or None, optional
        ``on_phase(text)`` progress callback.
    params : ParamClient or None, optional
        Parameter access (the disturbance); ``None`` makes one on ``link``.

    Attributes
    ----------
    hover_thrust : float
        Normalized collective thrust in Hold (measured over :meth:`offboard`'s lead with ``measure_hover``). Default 0.5.
    flight_s : float
        Vehicle seconds from the take-off command to the disarm.
    phases : list of (str, float)
        Each phase started and its vehicle time.
    """

    def __init__(self, link: Link, *, speed_floor: float = 0.5, on_phase: Callable[[str], None] | None = None,
                 params: ParamClient | None = None) -> None:
        if speed_floor <= 0:
            raise ValueError(f"speed_floor must be > 0, got {speed_floor}")
        self.link = link
        self.speed_floor = float(speed_floor)
        self.telemetry = Px4Telemetry(link)
        self.params = params if params is not None else ParamClient(link)  # the default tries: a starved firmware answers late, not never
        self._on_phase = on_phase or (lambda text: None)
        self.hover_thrust = 0.5
        self.setpoint = (0.0, 0.0, 0.0)  # roll, pitch, yaw (rad) of the attitude phases
        self.hold_z: float | None = None  # None: attitude set-points; else the held NED z (m)
        self.hold_z_ref: float | None = None  # the NED z (m) held from entering OFFBOARD
        self.problems: list[str] = []  # what make_safe or an abort's landing could not do
        self.level_yaw = 0.0
        self.flight_s = 0.0
        self.phases: list[tuple[str, float]] = []
        self.ct_original: dict[str, float] = {}
        self.disturbing: str | None = None
        self._t_takeoff: float | None = None
        self.t_disarmed: float | None = None

    # --- basics -----------------------------------------------------------------------
    def now(self) -> float:
        return self.telemetry.wait_until(-math.inf, 5.0 / self.speed_floor)

    def wall(self, vehicle_s: float) -> float:
        return vehicle_s / self.speed_floor + 2.0

    def sleep(self, vehicle_s: float) -> float:
        return self.telemetry.wait_until(self.now() + vehicle_s, self.wall(vehicle_s))

    def phase(self, text: str) -> None:
        self.phases.append((text, self.telemetry.t if self.telemetry.t is not None else math.nan))
        self._on_phase(text)

    def request_streams(self, rate_hz: float = 50.0) -> None:
        """ATTITUDE and ATTITUDE_TARGET at ``rate_hz`` (vehicle time), positions and landed state slower."""
        if not 0 < rate_hz <= 250:
            raise ValueError(f"rate_hz must be in (0, 250], got {rate_hz}")
        for msg_id, k in _STREAMS.items():
            self.link.command_long(_MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 1e6 / (rate_hz * k)], timeout=0.5)

    def wait_ready(self, timeout_s: float = 30.0) -> float:
        """Wait for the vehicle clock and a HEARTBEAT mode; returns the vehicle time."""
        deadline = time.monotonic() + timeout_s / self.speed_floor + 5.0
        while self.telemetry.t is None or self.telemetry.mode is None:
            self.link.check()
            if time.monotonic() > deadline:
                raise Px4FlightError(f"no ATTITUDE/HEARTBEAT from the vehicle within {timeout_s:g} s")
            time.sleep(0.02)
        return self.now()

    def _wait_for(self, what: str, cond: Callable[[], bool], timeout_s: float, step_s: float = 0.1) -> float:
        t_end = self.now() + timeout_s
        while not cond():
            if self.now() > t_end:
                texts = "; ".join(t for _, t in self.telemetry.texts[-3:])
                tm = self.telemetry
                raise Px4FlightError(f"{what} not within {timeout_s:g} s of vehicle time (mode 0x{tm.mode or 0:08x}, "
                                     f"armed {tm.armed}, {tm.rel_alt:.1f} m)" + (f"; last messages: {texts}" if texts else ""))
            self.telemetry.wait_until(self.now() + step_s, self.wall(step_s))
        return self.now()

    def datalink_failsafe(self) -> LinkFailsafe:
        """The vehicle's data-link failsafe, read (``NAV_DLL_ACT``, ``COM_DL_LOSS_T``)."""
        return LinkFailsafe.from_params(self.params.get_many(["NAV_DLL_ACT", "COM_DL_LOSS_T"]), "NAV_DLL_ACT",
                                        "COM_DL_LOSS_T", DLL_ACTIONS)

    def set_mode(self, main: int, sub: int = 0, timeout_s: float = 3.0) -> None:
        """MAV_CMD_DO_SET_MODE (custom); done when PX4 accepts it, else when the HEARTBEAT shows the mode.

        PX4's commander answers ACCEPTED only for a transition it made (a refused one is
        TEMPORARILY_REJECTED), and its HEARTBEAT comes at a fixed 1 Hz (SET_MESSAGE_INTERVAL
        for it is refused): waiting for the HEARTBEAT cost 0.5 s per switch on average.
        """
        try:
            self.link.command_long(_MAV_CMD_DO_SET_MODE, [1.0, float(main), float(sub)], timeout=0.5)
            return
        except LinkTimeoutError:  # the ACK lost on a loaded link: the HEARTBEAT tells
            pass
        want = custom_mode(main, sub)
        self._wait_for(f"mode {main}.{sub}", lambda: self.telemetry.mode == want, timeout_s)

    # --- take-off, land ------------------------------------------------------------------
    def arm(self, ready_timeout_s: float = 30.0) -> float:
        """Arm in Hold, retried while the pre-arm checks refuse (~4 s after boot); returns the vehicle time."""
        t_end = self.now() + ready_timeout_s
        last = ""
        while True:
            try:
                self.link.command_long(_MAV_CMD_ARM, [1.0], timeout=0.5, retries=3)
                break
            except CommandRejectedError as exc:
                last = str(exc)
            except LinkTimeoutError as exc:  # a loaded host: the ACK is late or lost; the deadline is vehicle time
                if self.telemetry.armed:
                    break
                last = str(exc)
            if self.now() > t_end:
                texts = "; ".join(t for _, t in self.telemetry.texts[-3:])
                raise Px4FlightError(f"not armed within {ready_timeout_s:g} s of vehicle time ({last}; {texts})")
            self.sleep(0.5)
        return self._wait_for("armed (HEARTBEAT)", lambda: self.telemetry.armed, 3.0)

    def takeoff(self, altitude_m: float = 5.0, timeout_s: float = 40.0) -> float:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home, wait for Hold there; returns the vehicle time.

        PX4 takes param 7 as AMSL: home's AMSL (GLOBAL_POSITION_INT ``alt - relative_alt``) plus the altitude.
        """
        if not 1.0 <= altitude_m <= 100.0:
            raise ValueError(f"altitude_m must be in [1, 100] m, got {altitude_m}")
        self.phase("take-off")
        self._wait_for("GLOBAL_POSITION_INT", lambda: math.isfinite(self.telemetry.amsl), 5.0)
        target = self.telemetry.amsl - self.telemetry.rel_alt + altitude_m
        nan = math.nan
        self.link.command_long(_MAV_CMD_NAV_TAKEOFF, [nan, 0, 0, nan, nan, nan, target], timeout=0.5)
        self._t_takeoff = self.now()
        return self._wait_for(f"Hold at {altitude_m:g} m after the take-off",
                              lambda: self.telemetry.mode == HOLD_MODE and self.telemetry.rel_alt >= 0.9 * altitude_m,
                              timeout_s)

    def _hover_since(self, t0: float) -> float:
        """The mean ATTITUDE_TARGET thrust since vehicle time ``t0`` (PX4's own, in Hold) as ``hover_thrust``."""
        values = [th for t, th in list(self.telemetry.thrust) if t >= t0]
        if len(values) < 5 or not 0.1 < float(np.mean(values)) < 0.9:
            raise Px4FlightError(f"hover thrust not measured: {len(values)} ATTITUDE_TARGET samples in "
                                 f"{self.now() - t0:.2f} s")
        self.hover_thrust = float(np.mean(values))
        return self.hover_thrust

    def hold_mode(self) -> None:
        """PX4's Hold (AUTO.LOITER)."""
        self.phase("hold")
        self.set_mode(_MAIN_AUTO, _SUB_LOITER)

    def land(self, timeout_s: float = 60.0) -> float:
        """MAV_CMD_NAV_LAND and wait for PX4 to disarm by itself; returns the vehicle time of the disarm."""
        self.phase("land")
        self.link.command_long(_MAV_CMD_NAV_LAND, [0, 0, 0, math.nan, math.nan, math.nan, math.nan], timeout=0.5)
        t = self._wait_for("disarm after the landing", lambda: not self.telemetry.armed, timeout_s, 0.2)
        self.t_disarmed = t
        self.phases.append(("disarmed", t))  # the end of the flight's last phase (not a phase to announce)
        if self._t_takeoff is not None:
            self.flight_s += t - self._t_takeoff
            self._t_takeoff = None
        return t

    # --- set-points -------------------------------------------------------------------------
    def _thrust(self, roll: float, pitch: float) -> float:
        """Hover thrust with a small altitude correction (NED z held from entering OFFBOARD), tilt-compensated."""
        dz = 0.0
        if self.hold_z_ref is not None and math.isfinite(self.telemetry.z):
            dz = 0.08 * (self.telemetry.z - self.hold_z_ref) + 0.04 * (self.telemetry.vz if math.isfinite(self.telemetry.vz) else 0.0)
        th = (self.hover_thrust + max(-0.08, min(0.08, dz))) / max(0.5, math.cos(roll) * math.cos(pitch))
        return max(0.05, min(0.9, th))

    def send_setpoint(self) -> None:
        enc, link = self.link.encoder, self.link
        stamp = int(self.now() * 1000) & 0xFFFFFFFF
        if self.hold_z is not None:
            nan = math.nan
            msg = enc.set_position_target_local_ned_encode(stamp, link.target_system, link.target_component,
                                                           _MAV_FRAME_LOCAL_NED, _HOLD_MASK, nan, nan, self.hold_z,
                                                           0.0, 0.0, nan, nan, nan, nan, self.level_yaw, nan)
        else:
            roll, pitch, yaw = self.setpoint
            msg = enc.set_attitude_target_encode(stamp, link.target_system, link.target_component, _ATTITUDE_ONLY,
                                                 quaternion_from_euler(roll, pitch, yaw), 0.0, 0.0, 0.0,
                                                 self._thrust(roll, pitch))
        link.send(msg)

    def stream(self, duration_s: float, envelope: float = math.radians(30.0)) -> float:
        """Stream the current set-point every 20 ms for ``duration_s`` watching the envelope; returns the end time."""
        t = self.now()
        t_end = t + duration_s
        while t < t_end:
            self.send_setpoint()
            t = self.telemetry.wait_until(min(t_end, t + _SETPOINT_S), self.wall(_SETPOINT_S))
            att = self.telemetry.attitude()
            if max(abs(att[1]), abs(att[2])) > envelope:
                raise Px4EnvelopeError(f"attitude roll {math.degrees(att[1]):.1f} deg, pitch {math.degrees(att[2]):.1f} deg "
                                       f"left the envelope of ±{math.degrees(envelope):.0f} deg at t={t:.2f} s")
        return t

    def position_hold(self) -> None:
        """Hold the position's altitude, zero horizontal velocity, the heading (set-point only)."""
        self.level_yaw = self.telemetry.attitude()[3]
        z = self.telemetry.z if math.isfinite(self.telemetry.z) else 0.0
        self.hold_z = self.hold_z_ref if self.hold_z_ref is not None else z
        self.hold_z_ref = self.hold_z

    def level(self) -> None:
        """Attitude set-points, level, at the current heading."""
        self.hold_z = None
        self.level_yaw = self.telemetry.attitude()[3]
        self.setpoint = (0.0, 0.0, self.level_yaw)
        self.send_setpoint()

    def command(self, axis: str, value: float) -> float:
        """Change the attitude set-point of ``axis`` (rad; yaw: from the heading at :meth:`level`); returns its time."""
        roll, pitch, yaw = self.setpoint
        if axis == "roll":
            self.setpoint = (value, pitch, yaw)
        elif axis == "pitch":
            self.setpoint = (roll, value, yaw)
        else:
            self.setpoint = (roll, pitch, self.level_yaw + value)
        t = self.now()
        self.send_setpoint()
        return self.followed(t)

    def followed(self, since: float, timeout_s: float = 5.0) -> float:
        """Stream the set-point until the vehicle's ATTITUDE_TARGET shows it (half-way, after ``since``); its time.

        On a loaded host PX4 may apply a set-point seconds of vehicle time after it was sent, and then a backlog
        at once: a phase timed from the sending would be flown short, or not in OFFBOARD at all.
        """
        roll, pitch, _ = self.setpoint
        t_end = self.now() + timeout_s
        while True:
            target = self.telemetry.target
            if target is not None and target[0] >= since and abs(target[1] - roll) < _FOLLOWED_RAD \
                    and abs(target[2] - pitch) < _FOLLOWED_RAD:
                return target[0]
            if self.now() > t_end:
                shown = "none" if target is None else f"roll {math.degrees(target[1]):.1f}, pitch {math.degrees(target[2]):.1f} deg"
                raise Px4FlightError(f"the vehicle did not follow the attitude set-point (roll {math.degrees(roll):.1f}, "
                                     f"pitch {math.degrees(pitch):.1f} deg) within {timeout_s:g} s: its target is {shown}")
            self.stream(_SETPOINT_S)

    def offboard(self, lead_s: float = 0.5, *, measure_hover: bool = False) -> None:
        """Stream a position hold for ``lead_s``, then switch to OFFBOARD (PX4 wants set-points first).

        ``measure_hover``: the hover thrust is measured over the lead (still Hold: PX4's own thrust), which
        saves the second of hover that measured it before.
        """
        self.phase("offboard")
        self.position_hold()
        t0 = self.now()
        self.stream(lead_s)
        if measure_hover:
            self._hover_since(t0)
        try:  # ACCEPTED: PX4 is in OFFBOARD (see set_mode); each test checks that its set-points are followed
            self.link.command_long(_MAV_CMD_DO_SET_MODE, [1.0, float(_MAIN_OFFBOARD), 0.0], timeout=0.5)
            return
        except LinkTimeoutError:
            pass
        t_end = self.now() + 3.0
        while self.telemetry.mode != OFFBOARD_MODE:
            if self.now() > t_end:
                raise Px4FlightError("OFFBOARD not shown by HEARTBEAT within 3 s")
            self.stream(0.1)

    # --- the disturbance --------------------------------------------------------------------
    def _ct_names(self, axis: str) -> list[str]:
        return [f"CA_ROTOR{n}_CT" for n in DISTURB_ROTORS[axis]]

    def read_ct(self) -> dict[str, float]:
        """Read (once) the original ``CA_ROTORn_CT`` of every rotor the disturbances use."""
        names = sorted({n for a in DISTURB_ROTORS for n in self._ct_names(a)})
        for name in names:
            if name not in self.ct_original:
                self.ct_original[name] = self.params.get(name)
        return dict(self.ct_original)

    def set_together(self, values: Mapping[str, float], timeout_s: float = 2.0) -> float:
        """PARAM_SET of every value back to back, then wait for each echo (resent when missing); returns the send time.

        Raises
        ------
        Px4FlightError
            An echo did not match or did not come within ``timeout_s`` (wall, per round; 4 rounds).
        """
        link, enc = self.link, self.link.encoder
        want = {n: float(np.float32(v)) for n, v in values.items()}
        got: dict[str, float] = {}
        t_sent = math.nan
        with link.subscribe("PARAM_VALUE", lambda m: m.param_id in want) as sub:
            for attempt in range(4):
                missing = [n for n in want if n not in got or got[n] != want[n]]
                if not missing:
                    break
                t = self.now()
                if attempt == 0:
                    t_sent = t
                for name in missing:
                    field_value, kind = self.params.encode(name, want[name])
                    self.params.touched.add(name)
                    link.send(enc.param_set_encode(link.target_system, link.target_component, name.encode("ascii"),
                                                   field_value, kind))
                deadline = time.monotonic() + timeout_s
                while any(got.get(n) != want[n] for n in want) and (left := deadline - time.monotonic()) > 0:
                    try:
                        msg = sub.get(left)
                    except LinkTimeoutError:
                        break
                    got[msg.param_id] = float(np.float32(self.params.decode(msg)))
        bad = {n: got.get(n) for n in want if got.get(n) != want[n]}
        if bad:
            raise Px4FlightError("parameter echoes do not match: " + ", ".join(f"{n}={v} (wanted {want[n]:g})"
                                                                             for n, v in bad.items()))
        return t_sent

    def disturbance(self, axis: str | None, rise: float = 0.25) -> float:
        """Torque step on ``axis``: its two rotors' CT x(1 + ``rise``); ``None``: every CT back. Returns its time."""
        if not self.ct_original:
            self.read_ct()
        if axis is None:
            t = self.set_together(self.ct_original)
            self.disturbing = None
            return t
        if axis not in DISTURB_ROTORS:
            raise ValueError(f"axis must be one of {', '.join(DISTURB_ROTORS)}, got {axis!r}")
        self.disturbing = axis
        return self.set_together({n: self.ct_original[n] * (1.0 + rise) for n in self._ct_names(axis)})

    def make_safe(self) -> list[str]:
        """Disturbance off (the CT values back, verified), level, Hold (best effort); returns the problems met."""
        problems = []
        if self.ct_original:
            try:
                self.set_together(self.ct_original)
                self.disturbing = None
            except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
                problems.append(f"CA_ROTORn_CT back: {exc}")
        if self.telemetry.armed:
            try:
                self.level()
                self.stream(0.2, envelope=math.pi)
            except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
                problems.append(f"level: {exc}")
            try:
                self.set_mode(_MAIN_AUTO, _SUB_LOITER)
            except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
                problems.append(f"Hold: {exc}")
        return problems

    # --- the test ---------------------------------------------------------------------------
    def step_test(self, axis: str, plan: Px4Plan, *, last: bool = False) -> Px4Test:
        """One axis in OFFBOARD: level, step +A, level, torque step (when planned), level, position hold.

        ``last``: the flight's last test, which Hold follows: no recovery after the torque step and no position
        hold of its own (``plan.recover`` and ``plan.reposition``: 1 s less airborne per flight).
        """
        if axis not in AXES:
            raise ValueError(f"axis must be one of {', '.join(AXES)}, got {axis!r}")
        try:
            self.phase(f"{axis}: step")
            self.level()
            yaw0 = self.level_yaw
            t0 = self.followed(self.now())  # in OFFBOARD on our attitude set-points, whatever the host's load
            self.stream(plan.settle, plan.envelope)
            t_step = self.command(axis, plan.amplitude)
            self.stream(plan.hold, plan.envelope)
            t_back = self.command(axis, 0.0)
            t_end = self.stream(plan.back, plan.envelope)
            t_dist = None
            t_off = t_end
            if plan.disturbance > 0:
                self.phase(f"{axis}: torque step")
                t_dist = self.disturbance(axis, plan.disturbance)
                self.stream(plan.disturb, plan.envelope)
                t_off = self.disturbance(None)
                # the last test's recovery is Hold's own (nothing is measured there)
                t_end = t_off if last else self.stream(plan.recover, plan.envelope)
            if not last:
                self.position_hold()
                self.stream(plan.reposition, plan.envelope)
        except BaseException:
            self.problems += self.make_safe()
            raise
        return Px4Test(axis=axis, t0=t0, t_step=t_step, t_back=t_back, t_dist=t_dist, t_off=t_off, t_end=t_end,
                       amplitude=plan.amplitude, disturbance=plan.disturbance if t_dist is not None else 0.0,
                       level_yaw=yaw0)

    def fly(self, axes: Iterable[str], plan: Px4Plan, *, altitude_m: float = 5.0,
            plans: Mapping[str, Px4Plan] | None = None) -> dict[str, Px4Test]:
        """The whole flight: streams, arm, take-off, hover thrust, OFFBOARD, each axis, Hold, land, disarm.

        On any error the vehicle is made safe (:meth:`make_safe`) and, when airborne, landed.
        """
        axes = list(axes)
        for a in axes:
            if a not in AXES:
                raise ValueError(f"axis must be one of {', '.join(AXES)}, got {a!r}")
        out: dict[str, Px4Test] = {}
        self.request_streams()
        self.wait_ready()
        self.read_ct()
        try:
            self.phase("arm")
            self.arm()
            self.takeoff(altitude_m)
            self.offboard(measure_hover=True)
            for a in axes:
                out[a] = self.step_test(a, (plans or {}).get(a, plan), last=a == axes[-1])
            self.hold_mode()
            self.land()
        except BaseException:
            self.problems += self.make_safe()
            if self.telemetry.armed:
                try:
                    self.land()
                except (OSError, RuntimeError, TimeoutError, ParamError, ParamTimeoutError) as exc:
                    self.problems.append(f"land after the abort: {exc}")  # the first error is the one raised
            raise
        return out
