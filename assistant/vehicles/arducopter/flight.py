"""Flying an ArduCopter over MAVLink for tuning: modes, arming, take-off, attitude steps, torque steps, landing.

Everything waits in vehicle time (``ATTITUDE.time_boot_ms``) under a monotonic wall
deadline scaled by ``speed_floor``, so the firmware may run at any SITL speed-up.

Excitation: attitude steps through ``SET_ATTITUDE_TARGET`` in GUIDED (attitude
quaternion, body rates ignored), re-sent every 40 ms of vehicle time because GUIDED
drops back to level after ``GUID_TIMEOUT`` (3 s) without a set-point. They are
cleaner than ArduCopter's SYSID mode for this purpose: they need no parameter changes
and the rate loop sees a broadband input (the shaped angle step) while the vehicle
holds altitude; SYSID chirps need ``SID_*`` set and last ~20 s per axis. The
rate-controller output (``PID_TUNING`` P+I+D+FF, normalized units) and the body
rate (``PID_TUNING.achieved``) give the rate plant; ``ATTITUDE`` gives the angle.

Disturbance, two ways. SITL only: ``SIM_ENGINE_MUL`` < 1 on the motors of ``SIM_ENGINE_FAIL``
scales their thrust from the next physics step, a repeatable torque step. Any ArduCopter:
the SYSID flight mode (25) with ``SID_AXIS`` 10/11/12 adds a chirp to the mixer's roll, pitch
or yaw input, a real torque input (:meth:`CopterFlight.sysid_test`); the mode flies on the
pilot's sticks (centred by ``RC_CHANNELS_OVERRIDE``, throttle mid = the learned hover).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from assistant.link import CommandRejectedError, Link, LinkTimeoutError
from assistant.params import ParamClient
from assistant.vehicles.base import LinkFailsafe
from contract import quaternion_from_euler

__all__ = [
    "COPTER_MODES",
    "DISTURB_MOTORS",
    "CopterFlight",
    "CopterRecord",
    "CopterTelemetry",
    "EnvelopeError",
    "FlightError",
    "GCS_FAILSAFE_ACTIONS",
    "LATCHED_ERROR",
    "SAFE_MODES",
    "StepPlan",
    "SysidPlan",
    "SysidRecord",
    "taken_up_at",
]

COPTER_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
                "AUTOTUNE": 15, "POSHOLD": 16, "BRAKE": 17, "SMART_RTL": 21, "SYSTEMID": 25}
#: Modes in which the vehicle is landing or returning by itself (the GCS failsafe's): parameters may be restored.
SAFE_MODES = frozenset({"RTL", "LAND", "SMART_RTL"})
#: ArduCopter's ``FS_GCS_ENABLE`` values -> (what the vehicle does on a lost GCS link, whether it lands or returns).
#: From GUIDED (where mavtune flies) 2, "continue the mission in AUTO", is an RTL; 7 brakes and then
#: loiters where it is, which lands nothing.
GCS_FAILSAFE_ACTIONS: dict[int, tuple[str, bool]] = {
    0: ("disabled: the vehicle keeps flying where mavtune left it", False),
    1: ("RTL", True), 2: ("RTL (outside AUTO)", True), 3: ("SmartRTL or RTL", True), 4: ("SmartRTL or land", True),
    5: ("land", True), 6: ("DO_LAND_START or RTL", True), 7: ("brake, then loiter in place", False),
}
PID_AXIS = {1: "roll", 2: "pitch", 3: "yaw"}
_AXIS_NUM = {v: k for k, v in PID_AXIS.items()}
_MAV_CMD_DO_SET_MODE = 176
_MAV_CMD_NAV_TAKEOFF = 22
_MAV_CMD_ARM = 400
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_ATTITUDE_ONLY = 0b0000_0111  # SET_ATTITUDE_TARGET type_mask: body rates ignored, thrust used (climb rate 0 at 0.5)
_RATES_ONLY = 0b1000_0000  # attitude ignored
# Motors (1-based) whose thrust loss gives a torque step about the axis, on a PLUS quad (motor 1 right,
# 2 left, both counter-clockwise: losing both gives a yaw torque and no roll torque; 3 front).
DISTURB_MOTORS = {"roll": (1,), "pitch": (3,), "yaw": (1, 2)}
STREAMS_HZ = {30: "ATTITUDE", 194: "PID_TUNING", 83: "ATTITUDE_TARGET"}
#: ``SID_AXIS`` of the mixer input of each axis (ArduCopter's SYSID mode).
SID_MIXER_AXIS = {"roll": 10, "pitch": 11, "yaw": 12}
SYSID_DELAY_S = 1.0  # the mode waits this long after it starts before the chirp begins (firmware constant)
_SYSID_TEXT_WAIT_S = 0.5  # s of vehicle time the mode's start text may lag the heartbeat showing the mode
SYSID_TAIL_S = 0.5  # recorded after the sweep: the response's end
_STABILIZE_S = 0.1  # in STABILIZE on centred sticks before SYSID, when entered from a step's return
_SETTLE_MIN_S = 0.1  # the shortest level hold before a step, and the span it must be level and still
_LEVEL_RAD = math.radians(1.0)  # level: roll and pitch within this of the set-point
_STILL_RAD_S = math.radians(3.0)  # still: roll and pitch rates within this
_STILL_CLIMB_MS = 0.2  # ... and the climb rate within this, m/s
_RC_RELEASE = 0
_RC_IGNORE = 65535
#: How the arming refusal names an internal error the firmware latched (it clears it only at a reboot).
LATCHED_ERROR = "which it clears only when rebooted"
_TAKEN_UP_FRACTION = 0.2  # the rate target has taken up a set-point change once it moved this much of its largest move
_TAKEN_UP_LATE_S = 0.05  # later than this after the send, the step is timed from the firmware's uptake (normal: 0.02 s)


class FlightError(RuntimeError):
    """A flight step did not happen (mode, arming, take-off, landing)."""


class EnvelopeError(FlightError):
    """The attitude left the envelope during a test."""


class CopterTelemetry:
    """Link listener keeping time series in vehicle time (s).

    ``att``: ATTITUDE ``t, roll, pitch, yaw, p, q, r`` (rad, rad/s); ``pid[axis]``:
    PID_TUNING ``t, desired, achieved, P, I, D, FF`` stamped with the ATTITUDE before it
    (PID_TUNING has no time field); ``alt`` relative altitude (m); ``mode``, ``armed``
    from HEARTBEAT; ``texts`` STATUSTEXTs.
    """

    def __init__(self, link: Link) -> None:
        self.link = link
        self._cond = threading.Condition()
        self.t: float | None = None
        self.att: list[tuple[float, ...]] = []
        self.pid: dict[str, list[tuple[float, ...]]] = {a: [] for a in PID_AXIS.values()}
        self.alt = math.nan
        self.climb = 0.0  # m/s, up
        self.mode: int | None = None
        self.armed = False
        self.texts: list[tuple[float, str]] = []
        self.heartbeats = 0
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
        elif kind == "PID_TUNING":
            axis = PID_AXIS.get(msg.axis)
            if axis is not None and self.t is not None:
                row = (self.t, msg.desired, msg.achieved, msg.P, msg.I, msg.D, msg.FF)
                with self._cond:
                    rows = self.pid[axis]
                    if not rows or rows[-1][0] < self.t:
                        rows.append(row)
        elif kind == "HEARTBEAT":
            with self._cond:
                self.mode = int(msg.custom_mode)
                self.armed = bool(msg.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
                self.heartbeats += 1
                self._cond.notify_all()
        elif kind == "GLOBAL_POSITION_INT":
            self.alt = msg.relative_alt / 1000.0
            self.climb = -msg.vz / 100.0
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

    def window(self, axis: str, t0: float, t1: float) -> dict[str, np.ndarray]:
        """One axis between ``t0`` and ``t1``: PID_TUNING rows and the ATTITUDE angle at their times."""
        col = {"roll": 1, "pitch": 2, "yaw": 3}[axis]
        with self._cond:
            rows = np.array(self.pid[axis], dtype=float).reshape(-1, 7)
            att = np.array(self.att, dtype=float).reshape(-1, 7)
        rows = rows[(rows[:, 0] >= t0) & (rows[:, 0] <= t1)]
        at = att[(att[:, 0] >= t0 - 0.1) & (att[:, 0] <= t1 + 0.1)]
        angle = np.interp(rows[:, 0], at[:, 0], np.unwrap(at[:, col])) if at.size else np.full(len(rows), np.nan)
        return {"t": rows[:, 0], "rate_target": rows[:, 1], "rate": rows[:, 2], "P": rows[:, 3], "I": rows[:, 4],
                "D": rows[:, 5], "FF": rows[:, 6], "u": rows[:, 3:7].sum(axis=1), "angle": angle}


@dataclass(frozen=True)
class StepPlan:
    """One axis test in vehicle time.

    Parameters
    ----------
    amplitude : float, optional
        Attitude step in rad (roll/pitch) or yaw-rate step in rad/s (yaw). Default 0.1745 (10 deg).
    settle, hold, back : float, optional
        Level before the step (at most: the step starts as soon as the vehicle is level and still,
        after ``0.1`` s at least; see :meth:`CopterFlight.settle`), step held, level after it, s.
        Defaults 0.5, 1.5, 1.0.
    disturbance : float, optional
        Fraction of one motor's thrust removed for the torque step (``1 - SIM_ENGINE_MUL``);
        0 = no torque step. Default 0.1.
    disturb, recover : float, optional
        Torque step held and level after it, s. Defaults 1.5, 0.5.
    envelope : float, optional
        Abort when |roll| or |pitch| exceeds this, rad. Default 0.52 (30 deg).
    """

    amplitude: float = math.radians(10.0)
    settle: float = 0.5
    hold: float = 1.5
    back: float = 1.0
    disturbance: float = 0.1
    disturb: float = 1.5
    recover: float = 0.5
    envelope: float = math.radians(30.0)

    def __post_init__(self) -> None:
        for name in ("amplitude", "settle", "hold", "back", "disturbance", "disturb", "recover", "envelope"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if not 0 <= self.disturbance < 0.5:
            raise ValueError(f"disturbance must be a thrust fraction in [0, 0.5), got {self.disturbance}")
        if self.hold <= 0 or min(self.settle, self.back, self.disturb, self.recover) < 0:
            raise ValueError("durations must be >= 0 s and hold > 0 s")

    @property
    def duration(self) -> float:
        return self.settle + self.hold + self.back + (self.disturb + self.recover if self.disturbance else 0.0)


@dataclass(frozen=True)
class SysidPlan:
    """ArduCopter's SYSID mode chirp at the mixer input of one axis (the ``SID_*`` values).

    Parameters
    ----------
    magnitude : float, optional
        ``SID_MAGNITUDE``: chirp amplitude in mixer units (the rate controller's normalized
        output). Default 0.05 (the 10 % thrust step of one motor is ~0.04 on the SITL quad).
    f_start_hz, f_stop_hz : float, optional
        ``SID_F_START_HZ``, ``SID_F_STOP_HZ``: sweep from, to, Hz. Defaults 1.0, 8.0 (around the
        angle loop's crossover, below the 25 Hz of 50 Hz telemetry).
    t_rec : float, optional
        ``SID_T_REC``: the sweep's length (with its 2 cycles at ``f_start_hz`` first), s. Default 4:
        the shortest whose IAE_d agrees with the torque step's (5 and 8 s gave the same within a few %,
        for 1 and 4 s more hover per axis and test; 3.5 and 3 s read up to 2.7x and 4.4x; docs/ardupilot.md).
    t_fade_in, t_fade_out : float, optional
        ``SID_T_FADE_IN``, ``SID_T_FADE_OUT``, s. Defaults 0.5, 0.5.
    """

    magnitude: float = 0.05
    f_start_hz: float = 1.0
    f_stop_hz: float = 8.0
    t_rec: float = 4.0
    t_fade_in: float = 0.5
    t_fade_out: float = 0.5

    def __post_init__(self) -> None:
        for name in ("magnitude", "f_start_hz", "f_stop_hz", "t_rec", "t_fade_in", "t_fade_out"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        if not 0 < self.magnitude <= 0.2:
            raise ValueError(f"magnitude must be in (0, 0.2] mixer units, got {self.magnitude}")
        if not 0 < self.f_start_hz <= self.f_stop_hz <= 100:
            raise ValueError(f"need 0 < f_start_hz <= f_stop_hz <= 100, got {self.f_start_hz}, {self.f_stop_hz}")
        if self.t_rec <= 2.0 / self.f_start_hz or min(self.t_fade_in, self.t_fade_out) < 0:
            raise ValueError("t_rec must exceed the 2 cycles at f_start_hz, fades must be >= 0 s")
        if self.t_fade_in + self.t_fade_out > self.t_rec:
            raise ValueError("the fades must fit in t_rec")

    def params(self, axis: str) -> dict[str, float]:
        """The ``SID_*`` values for ``axis`` (``SID_AXIS`` first: it enables the others)."""
        return {"SID_AXIS": float(SID_MIXER_AXIS[axis]), "SID_MAGNITUDE": self.magnitude,
                "SID_F_START_HZ": self.f_start_hz, "SID_F_STOP_HZ": self.f_stop_hz,
                "SID_T_FADE_IN": self.t_fade_in, "SID_T_REC": self.t_rec, "SID_T_FADE_OUT": self.t_fade_out}

    @property
    def duration(self) -> float:
        """Vehicle s of the record: the firmware's delay, the sweep, :data:`SYSID_TAIL_S` to see the response end."""
        return SYSID_DELAY_S + self.t_rec + SYSID_TAIL_S


def taken_up_at(t: np.ndarray, rate_target: np.ndarray, t_sent: float, change: float, t_limit: float) -> float:
    """When the firmware took up a set-point change sent at ``t_sent`` (vehicle s).

    The telemetry sample before the rate controller's target (``PID_TUNING.desired``, rad/s) first moved,
    in the sign of ``change`` (the set-point's change: rad, or rad/s for a yaw-rate step), by
    :data:`_TAKEN_UP_FRACTION` of its largest move before ``t_limit``. It is normally one 50 Hz sample after
    the send; ``t_sent`` is returned unless the uptake is later than :data:`_TAKEN_UP_LATE_S`, or the target
    never moved by half of ``|change|`` per s (a hover's noise is not an uptake). Why: the real firmware at
    speed-up 10 under load took up the first step after a SYSID chirp 0.2-0.6 s late (never at speed-up 1:
    a wall-clock stall, not the gains), which the step's IAE would charge to the gains.
    """
    sel = (t >= t_sent) & (t < t_limit)
    if int(sel.sum()) < 3 or change == 0:
        return t_sent
    before = rate_target[t < t_sent]
    base = float(before[-1]) if before.size else float(rate_target[sel][0])
    move = math.copysign(1.0, change) * (rate_target[sel] - base)
    peak = float(np.max(move))
    if not peak > 0.5 * abs(change):
        return t_sent
    i = int(np.argmax(move >= _TAKEN_UP_FRACTION * peak))
    t_up = float(t[sel][i - 1]) if i > 0 else t_sent
    return t_up if t_up - t_sent > _TAKEN_UP_LATE_S else t_sent


@dataclass
class SysidRecord:
    """One SYSID-mode run: telemetry samples (vehicle s) and when the mode started.

    ``t_start`` is the vehicle time of the mode's "SystemID Starting" text (the chirp begins
    :data:`SYSID_DELAY_S` later); ``angle`` (rad), ``rate`` (rad/s), ``u`` the rate controller's
    output (P+I+D+FF, without the injection).
    """

    axis: str
    t: np.ndarray
    angle: np.ndarray
    rate: np.ndarray
    u: np.ndarray
    t_start: float
    plan: SysidPlan
    stopped: str | None = None  # the firmware's reason when it stopped the chirp early

    @property
    def max_gap(self) -> float:
        return float(np.max(np.diff(self.t))) if self.t.size > 1 else math.inf


@dataclass
class CopterRecord:
    """One axis test: samples and phase times (vehicle s).

    ``r`` is the commanded step (the raw set-point, before ATC_INPUT_TC shaping), ``y`` the
    measured angle (yaw: rate), ``u`` the rate controller's output (P+I+D+FF, normalized),
    ``rate``/``rate_target`` the body rate and the rate PID's (filtered) target.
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
    sysid: SysidRecord | None = None  # the SYSID-mode disturbance test flown after the step, if any

    @property
    def max_gap(self) -> float:
        return float(np.max(np.diff(self.t))) if self.t.size > 1 else math.inf

    def to_step_data(self) -> Any:
        """The rate-plant data of the attitude step (before the torque step) as ``identification.StepData``:
        ``u`` the rate controller's output, ``y`` the body rate (rad/s), ``r`` the rate target."""
        from identification import StepData

        sel = self.t < (self.t_dist if self.t_dist is not None else self.t_end)
        return StepData(t=self.t[sel], u=self.u[sel], y=self.rate[sel], r=self.rate_target[sel],
                        d=np.zeros(int(sel.sum())), axis=self.axis, source="rate controller output -> body rate")


class CopterFlight:
    """Flight operations on one link.

    Parameters
    ----------
    link : Link
        Open link with the vehicle heard.
    speed_floor : float, optional
        Slowest vehicle-time speed assumed for wall deadlines (vehicle s per wall s). Default 0.5.
    on_phase : callable or None, optional
        ``on_phase(text)`` progress callback.
    """

    def __init__(self, link: Link, *, speed_floor: float = 0.5, on_phase: Callable[[str], None] | None = None) -> None:
        if speed_floor <= 0:
            raise ValueError(f"speed_floor must be > 0, got {speed_floor}")
        self.link = link
        self.speed_floor = float(speed_floor)
        self.telemetry = CopterTelemetry(link)
        self.params = ParamClient(link)  # the default tries: a starved firmware answers late, not never
        self.on_phase = on_phase or (lambda text: None)
        self.setpoint = (0.0, 0.0, 0.0)  # roll, pitch, yaw (rad)
        self.yaw_rate: float | None = None  # body yaw rate set-point (rad/s) instead of the attitude's yaw
        self.level_yaw = 0.0
        self.flight_s = 0.0  # vehicle time spent airborne by this object's take-off/land
        self._t_takeoff: float | None = None
        self.disturbing: str | None = None
        self.sticks = False  # RC override of sticks 1-4 active
        self.throttle_trim = 0.0  # µs added to mid throttle while the sticks are ours
        self._sid_written: dict[str, float] = {}  # SID_* values this flight wrote (echo verified)
        # SYSID records whose tail (after the sweep) is still being recorded, level in GUIDED:
        # (step record, plan, t_start, record until, text count before)
        self._pending: list[tuple[CopterRecord, SysidPlan, float, float, int]] = []
        # called with each step's record as soon as its step part is recorded (before a SYSID chirp flown
        # from its return ends): the session's early design
        self.on_step: Callable[[CopterRecord], None] | None = None

    # --- basics -------------------------------------------------------------------
    def now(self) -> float:
        return self.telemetry.wait_until(-math.inf, 5.0 / self.speed_floor)

    def wall(self, vehicle_s: float) -> float:
        return vehicle_s / self.speed_floor + 2.0

    def _check_envelope(self, envelope: float, t: float, where: str = "") -> None:
        """Raise :class:`EnvelopeError` when the last attitude's roll or pitch is beyond ``envelope`` (rad)."""
        att = self.telemetry.attitude()
        if max(abs(att[1]), abs(att[2])) > envelope:
            raise EnvelopeError(f"attitude roll {math.degrees(att[1]):.1f} deg, pitch {math.degrees(att[2]):.1f} deg "
                                f"left the envelope of ±{math.degrees(envelope):.0f} deg at t={t:.2f} s{where}")

    def request_streams(self, rate_hz: float = 50.0) -> None:
        """ATTITUDE, PID_TUNING, ATTITUDE_TARGET at ``rate_hz``; GLOBAL_POSITION_INT at 10 Hz."""
        if not 0 < rate_hz <= 400:
            raise ValueError(f"rate_hz must be in (0, 400], got {rate_hz}")
        for msg_id in STREAMS_HZ:
            self.link.command_long(_MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 1e6 / rate_hz], timeout=0.5)
        self.link.command_long(_MAV_CMD_SET_MESSAGE_INTERVAL, [33, 1e5], timeout=0.5)

    def gcs_failsafe(self) -> LinkFailsafe:
        """The vehicle's GCS failsafe, read (``FS_GCS_ENABLE``, ``FS_GCS_TIMEOUT``)."""
        return LinkFailsafe.from_params(self.params.get_many(["FS_GCS_ENABLE", "FS_GCS_TIMEOUT"]), "FS_GCS_ENABLE",
                                        "FS_GCS_TIMEOUT", GCS_FAILSAFE_ACTIONS)

    def mode_name(self) -> str:
        """The flight mode the last HEARTBEAT showed, by name (``"mode N"`` for one not in :data:`COPTER_MODES`)."""
        mode = self.telemetry.mode
        return next((k for k, v in COPTER_MODES.items() if v == mode), f"mode {mode}")

    def set_mode(self, name: str, timeout_s: float = 3.0) -> None:
        """Set a flight mode and wait for the HEARTBEAT to show it (vehicle-time timeout)."""
        mode = COPTER_MODES[name]
        self.link.command_long(_MAV_CMD_DO_SET_MODE, [1.0, float(mode)], timeout=0.5)
        t_end = self.now() + timeout_s
        while self.telemetry.mode != mode:
            if self.now() > t_end:
                raise FlightError(f"mode {name} not shown by HEARTBEAT within {timeout_s:g} s")
            self.telemetry.wait_until(self.now() + 0.1, self.wall(0.1))

    def arm(self, ready_timeout_s: float = 90.0) -> None:
        """GUIDED then arm, retried until the pre-arm checks pass (EKF ready ~44 s after boot).

        GUIDED is set right before each try: a mode set in the first seconds after boot is
        overridden when the firmware reads SITL's RC mode switch.
        """
        t_end = self.now() + ready_timeout_s
        last = ""
        while True:
            try:
                self.set_mode("GUIDED")
                self.link.command_long(_MAV_CMD_ARM, [1.0], timeout=0.5, retries=3)
                break
            except (CommandRejectedError, FlightError) as exc:
                last = str(exc)
            except LinkTimeoutError as exc:  # a loaded host: the ACK is late or lost; the deadline is vehicle time
                if self.telemetry.armed:
                    break
                last = str(exc)
            internal = [t for _, t in self.telemetry.texts[-3:] if "Internal errors" in t]
            if internal:  # latched by the firmware until it reboots: waiting for the deadline cannot help
                raise FlightError(f"not armed: the firmware reports {internal[-1]!r}, {LATCHED_ERROR} ({last})")
            if self.now() > t_end:
                texts = "; ".join(t for _, t in self.telemetry.texts[-3:])
                raise FlightError(f"not armed within {ready_timeout_s:g} s of vehicle time ({last}; {texts})")
            self.telemetry.wait_until(self.now() + 1.0, self.wall(1.0))
        t_end = self.now() + 3.0
        while not self.telemetry.armed:
            if self.now() > t_end:
                raise FlightError("arm accepted but HEARTBEAT does not show armed")
            self.telemetry.wait_until(self.now() + 0.1, self.wall(0.1))

    def takeoff(self, altitude_m: float = 10.0, timeout_s: float = 30.0) -> float:
        """NAV_TAKEOFF in GUIDED and wait for 95 % of the altitude; returns the vehicle time reached."""
        if not 1.0 <= altitude_m <= 100.0:
            raise ValueError(f"altitude_m must be in [1, 100] m, got {altitude_m}")
        self.on_phase("take-off")
        self.link.command_long(_MAV_CMD_NAV_TAKEOFF, [0, 0, 0, 0, 0, 0, altitude_m], timeout=0.5)
        self._t_takeoff = self.now()
        t_end = self._t_takeoff + timeout_s
        while not self.telemetry.alt >= 0.95 * altitude_m:
            if self.now() > t_end:
                raise FlightError(f"take-off: at {self.telemetry.alt:.1f} m after {timeout_s:g} s, wanted {altitude_m:g} m")
            self.telemetry.wait_until(self.now() + 0.1, self.wall(0.1))
        return self.now()

    def land(self, timeout_s: float = 60.0) -> None:
        """LAND and wait for the firmware to disarm by itself.

        A SYSID record's tail still pending (:meth:`finish_sysid`) is recorded in LAND's first moments, level
        on the same attitude controller as it descends.
        """
        self.on_phase("land")
        self.set_mode("LAND")
        t_end = self.now() + timeout_s
        self.finish_sysid(level=False)
        while self.telemetry.armed:
            if self.now() > t_end:
                raise FlightError(f"still armed {timeout_s:g} s after LAND")
            self.telemetry.wait_until(self.now() + 0.2, self.wall(0.2))
        if self._t_takeoff is not None:
            self.flight_s += self.now() - self._t_takeoff
            self._t_takeoff = None

    # --- set-points --------------------------------------------------------------------
    def send_setpoint(self) -> None:
        enc = self.link.encoder
        stamp = int(self.now() * 1000) & 0xFFFFFFFF
        if self.yaw_rate is None:
            msg = enc.set_attitude_target_encode(stamp, self.link.target_system, self.link.target_component,
                                                 _ATTITUDE_ONLY, quaternion_from_euler(*self.setpoint), 0.0, 0.0, 0.0, 0.5)
        else:
            msg = enc.set_attitude_target_encode(stamp, self.link.target_system, self.link.target_component,
                                                 _RATES_ONLY, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, self.yaw_rate, 0.5)
        self.link.send(msg)

    def hold(self, duration_s: float, envelope: float = math.radians(30.0)) -> float:
        """Stream the current set-point every 40 ms for ``duration_s`` watching the envelope; returns the end time."""
        t = self.now()
        t_end = t + duration_s
        while t < t_end:
            self.send_setpoint()
            t = self.telemetry.wait_until(min(t_end, t + 0.04), self.wall(0.04))
            self._check_envelope(envelope, t)
        return t

    def settle(self, max_s: float, envelope: float = math.radians(30.0)) -> float:
        """Hold the current set-point until the vehicle is level and still, at most ``max_s``; returns the time.

        At least :data:`_SETTLE_MIN_S`; then done once, over the last :data:`_SETTLE_MIN_S` of ``ATTITUDE``,
        roll and pitch stayed within :data:`_LEVEL_RAD` of the set-point and their rates within
        :data:`_STILL_RAD_S`, and the climb rate is within :data:`_STILL_CLIMB_MS` (the take-off ends at 95 %
        of the altitude, still climbing: the thrust is still changing). Before, a fixed wait of ``max_s``:
        after a previous test the vehicle is level and still well before it.
        """
        t = self.now()
        t_min, t_end = t + min(_SETTLE_MIN_S, max_s), t + max_s
        while t < t_end:
            self.send_setpoint()
            t = self.telemetry.wait_until(min(t_end, t + 0.04), self.wall(0.04))
            self._check_envelope(envelope, t)
            if t >= t_min and self._level_and_still(t - _SETTLE_MIN_S):
                break
        return t

    def _level_and_still(self, since: float) -> bool:
        with self.telemetry._cond:
            rows = [r for r in self.telemetry.att[-40:] if r[0] >= since]
        if len(rows) < 3 or not abs(self.telemetry.climb) < _STILL_CLIMB_MS:
            return False
        roll_sp, pitch_sp = self.setpoint[0], self.setpoint[1]
        return all(abs(r[1] - roll_sp) < _LEVEL_RAD and abs(r[2] - pitch_sp) < _LEVEL_RAD
                   and abs(r[4]) < _STILL_RAD_S and abs(r[5]) < _STILL_RAD_S for r in rows)

    def finish_sysid(self, envelope: float = math.radians(30.0), *, level: bool = True) -> None:
        """Wait until every pending SYSID record's tail is recorded, and fill in those records' ``sysid``.

        ``level``: hold the level set-point in GUIDED meanwhile (watching ``envelope``); ``False``: only wait
        (in LAND, which holds the vehicle level itself: :meth:`land`).
        """
        while self._pending:
            rec, plan, t_start, t_until, n_texts = self._pending[0]
            if self.now() < t_until:
                if level:
                    self.hold(t_until - self.now(), envelope)
                else:
                    self.telemetry.wait_until(t_until, self.wall(t_until - self.now()))
            rec.sysid = self._sysid_record(rec.axis, plan, t_start, t_until, n_texts)
            self._pending.pop(0)

    def level(self) -> None:
        """Angle control, level, at the current heading."""
        self.yaw_rate = None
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
        self.send_setpoint()
        return self.now()

    # --- disturbance ---------------------------------------------------------------------
    def disturbance(self, axis: str | None, fraction: float = 0.0) -> float:
        """Torque step: ``fraction`` of the thrust of the axis's motor removed (``None``: off); returns the vehicle
        time ``SIM_ENGINE_FAIL`` was sent.

        The firmware applies a parameter when it receives it: the body rate moved 0.04 s after the send, while
        the echo the set waits for came up to 0.18 s after it (×10, two CPU burners beside it). Timed from the
        echo, the torque step's IAE_d lost its first 0.18 s: 20 % of a tuned loop's (0.067 against 0.083).
        """
        if axis is None:
            t_sent = self.now()
            self.params.set("SIM_ENGINE_FAIL", 0)
            self.disturbing = None
            return t_sent
        self.params.set("SIM_ENGINE_MUL", 1.0 - fraction)
        self.disturbing = axis
        t_sent = self.now()
        self.params.set("SIM_ENGINE_FAIL", sum(1 << (m - 1) for m in DISTURB_MOTORS[axis]))
        return t_sent

    def rc_override(self, centred: bool, throttle: float = 1500.0) -> None:
        """Sticks 1-4 centred (roll, pitch, yaw; throttle ``throttle`` µs) or released; the others untouched
        (channel 5 is the SITL's mode switch)."""
        value = 1500 if centred else _RC_RELEASE
        thr = int(round(throttle)) if centred else _RC_RELEASE
        enc = self.link.encoder
        self.link.send(enc.rc_channels_override_encode(self.link.target_system, self.link.target_component,
                                                       value, value, thr, value, *([_RC_IGNORE] * 4)))
        self.sticks = centred

    def hold_sticks(self, duration_s: float, envelope: float = math.radians(30.0)) -> float:
        """Keep the sticks centred (every 40 ms) for ``duration_s``, watching the envelope; returns the end time."""
        t = self.now()
        t_end = t + duration_s
        while t < t_end:
            # the pilot's throttle: mid stick is the learned hover throttle, which may be off; a slow PI on
            # the climb rate holds the height (80 µs per m/s: ~2 m/s² per m/s on a hover at 35 % throttle)
            climb = self.telemetry.climb
            self.throttle_trim = min(150.0, max(-150.0, self.throttle_trim - 40.0 * climb * 0.04))
            self.rc_override(True, min(1700.0, max(1300.0, 1500.0 + self.throttle_trim - 80.0 * climb)))
            t = self.telemetry.wait_until(min(t_end, t + 0.04), self.wall(0.04))
            self._check_envelope(envelope, t, " in SYSID")
        return t

    def write_sysid(self, axis: str, plan: SysidPlan) -> None:
        """Write the ``SID_*`` values of ``plan`` for ``axis`` (``SID_AXIS`` first: it enables the others),
        each verified by its echo; a value this flight already wrote and had echoed is not written again
        (between two axes only ``SID_AXIS`` changes). The caller backs them up and restores them."""
        for name, value in plan.params(axis).items():
            if self._sid_written.get(name) != value:
                self._sid_written.pop(name, None)
                self.params.set(name, value)
                self._sid_written[name] = value

    def forget_sysid(self) -> None:
        """Someone else wrote the ``SID_*`` values (a restore): :meth:`write_sysid` writes them all again."""
        self._sid_written.clear()

    def _enter_sysid(self, stabilize_s: float, envelope: float) -> tuple[float, int]:
        """Sticks centred, STABILIZE (the mode accepts attitude axes only from a manual-throttle mode),
        then SYSTEMID; returns the vehicle time of its "SystemID Starting" text and the text count before."""
        n_texts = len(self.telemetry.texts)
        self.rc_override(True)
        self.set_mode("STABILIZE")
        self.hold_sticks(stabilize_s, envelope)
        try:
            self.set_mode("SYSTEMID")
        except CommandRejectedError as exc:
            texts = "; ".join(t for _, t in self.telemetry.texts[n_texts:])
            raise FlightError(f"SYSID mode refused ({exc}; {texts})") from None
        # the firmware queues the text at the mode's entry and may send it after the heartbeat that shows
        # the mode: wait for it (sticks held) well inside the mode's 1 s before the chirp
        t_give_up = self.now() + _SYSID_TEXT_WAIT_S
        while True:
            starts = [t for t, text in self.telemetry.texts[n_texts:] if text.startswith("SystemID Starting")]
            if starts or self.now() >= t_give_up:
                break
            self.hold_sticks(0.04, envelope)
        if not starts:
            raise FlightError(f"SYSID mode shown without its 'SystemID Starting' text within {_SYSID_TEXT_WAIT_S:g} s "
                              "of vehicle time")
        return starts[0], n_texts

    def _sysid_record(self, axis: str, plan: SysidPlan, t_start: float, t_end: float, n_texts: int) -> SysidRecord:
        stops = [text for _, text in self.telemetry.texts[n_texts:] if text.startswith("SystemID Stopped")]
        w = self.telemetry.window(axis, t_start, t_end)
        return SysidRecord(axis=axis, t=w["t"], angle=w["angle"], rate=w["rate"], u=w["u"], t_start=t_start,
                           plan=plan, stopped=stops[0] if stops else None)

    def sysid_test(self, axis: str, plan: SysidPlan, envelope: float = math.radians(30.0)) -> SysidRecord:
        """The SYSID mode's chirp at the mixer input of ``axis``, from a level hover in GUIDED and back to it.

        The ``SID_*`` values are written first (:meth:`write_sysid`). SYSID is entered from STABILIZE
        (the firmware accepts its attitude axes only from a manual-throttle mode), the sticks centred by
        RC override (throttle mid is the learned hover throttle), and left for GUIDED, the sticks
        released, which holds the position again. :meth:`step_test` with ``sysid`` flies the same chirp
        from the return of an attitude step, without the level hover before it.
        """
        if axis not in SID_MIXER_AXIS:
            raise ValueError(f"axis must be one of roll, pitch, yaw, got {axis!r}")
        self.on_phase(f"{axis}: SYSID mixer chirp {plan.magnitude:g} from {plan.f_start_hz:g} to {plan.f_stop_hz:g} Hz")
        self.write_sysid(axis, plan)
        try:
            self.level()
            self.hold(0.3, envelope)
            t_start, n_texts = self._enter_sysid(0.3, envelope)
            t_end = self.hold_sticks(t_start + plan.duration - self.now(), envelope)
        except BaseException:
            self.make_safe()
            raise
        self.make_safe()
        return self._sysid_record(axis, plan, t_start, t_end, n_texts)

    def make_safe(self) -> list[str]:
        """Torque step off, back to GUIDED with the sticks released, level set-point (best effort); returns
        the problems met."""
        problems = []
        if self.telemetry.mode in (COPTER_MODES["SYSTEMID"], COPTER_MODES["STABILIZE"]) and self.sticks:
            try:
                self.set_mode("GUIDED")
            except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
                problems.append(f"leave SYSID: {exc}")
        if self.sticks:
            try:
                self.rc_override(False)
            except (OSError, ValueError, RuntimeError) as exc:
                problems.append(f"release sticks: {exc}")
        if self.disturbing is not None:
            try:
                self.disturbance(None)
            except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
                problems.append(f"clear torque step: {exc}")
        try:
            self.level()
        except (OSError, ValueError, RuntimeError, TimeoutError) as exc:
            problems.append(f"level: {exc}")
        return problems

    # --- the test --------------------------------------------------------------------------
    def step_test(self, axis: str, plan: StepPlan, sysid: SysidPlan | None = None) -> CopterRecord:
        """One axis: level, step, level, torque step (roll/pitch, when planned), level.

        ``sysid`` (roll and pitch): the SYSID mixer chirp of that plan is flown from the step's return
        instead of the torque step (the record's ``sysid``). At the return the vehicle goes to STABILIZE on
        centred sticks and on to SYSID, whose firmware wait of :data:`SYSID_DELAY_S` before the chirp holds
        it level on the same attitude controller: the step's ``back`` is recorded in that wait (cut at the
        chirp's start), so the chirp needs no level hover of its own. The ``SID_*`` values are written
        before the step (:meth:`write_sysid`). After the sweep the vehicle is back in GUIDED, level, and
        the chirp's record goes on for :data:`SYSID_TAIL_S` there: the record's ``sysid`` is filled in by
        :meth:`finish_sysid`, which the next step's level hold calls (the tail is recorded during it);
        call it after the last test.
        """
        if axis not in _AXIS_NUM:
            raise ValueError(f"axis must be one of roll, pitch, yaw, got {axis!r}")
        if sysid is not None and axis not in ("roll", "pitch"):
            raise ValueError(f"sysid: the chirp is flown from the step's return on roll or pitch only, not {axis!r} "
                             "(STABILIZE holds the heading where it is: a yaw step would not return)")
        rec: CopterRecord | None = None
        try:
            if sysid is not None:
                self.write_sysid(axis, sysid)
            self.on_phase(f"{axis}: step")
            self.level()
            self.settle(plan.settle, plan.envelope)
            self.finish_sysid(plan.envelope)  # the previous axis's chirp tail: recorded in this level hold
            t0 = self.now()
            t_step = self.command(axis, plan.amplitude)
            self.hold(plan.hold, plan.envelope)
            t_back = self.command(axis, 0.0)
            if sysid is not None:
                self.on_phase(f"{axis}: SYSID mixer chirp {sysid.magnitude:g} from {sysid.f_start_hz:g} to "
                              f"{sysid.f_stop_hz:g} Hz from the step's return")
                t_start, n_texts = self._enter_sysid(_STABILIZE_S, plan.envelope)
                t_end = min(t_back + plan.back, t_start + SYSID_DELAY_S)
                self.hold_sticks(t_end - self.now(), plan.envelope)  # the step's back, in the firmware's wait
                rec = self._step_record(axis, plan, t0, t_step, t_back, None, t_end, t_end)
                if self.on_step is not None:
                    self.on_step(rec)
                self.hold_sticks(t_start + sysid.duration - SYSID_TAIL_S - self.now(), plan.envelope)
                self.make_safe()  # GUIDED, level: the tail is recorded there (pending, see finish_sysid)
                self._pending.append((rec, sysid, t_start, t_start + sysid.duration, n_texts))
                return rec
            t_dist = None
            t_end = self.hold(plan.back, plan.envelope)
            t_off = t_end
            if plan.disturbance and axis in DISTURB_MOTORS:
                self.on_phase(f"{axis}: torque step")
                t_dist = self.disturbance(axis, plan.disturbance)
                self.hold(plan.disturb, plan.envelope)
                t_off = self.disturbance(None)
                t_end = self.hold(plan.recover, plan.envelope)
        except BaseException:
            self.make_safe()
            raise
        rec = self._step_record(axis, plan, t0, t_step, t_back, t_dist, t_off, t_end)
        if self.on_step is not None:
            self.on_step(rec)
        return rec

    def _step_record(self, axis: str, plan: StepPlan, t0: float, t_step: float, t_back: float, t_dist: float | None,
                     t_off: float, t_end: float) -> CopterRecord:
        w = self.telemetry.window(axis, t0, t_end)
        sent = (t_step, t_back)
        t_step = taken_up_at(w["t"], w["rate_target"], t_step, plan.amplitude, t_back)
        t_back = taken_up_at(w["t"], w["rate_target"], t_back, -plan.amplitude, t_dist if t_dist is not None else t_end)
        for what, t_sent, t_up in (("step", sent[0], t_step), ("return", sent[1], t_back)):
            if t_up != t_sent:
                self.on_phase(f"{axis}: the firmware took up the {what} {t_up - t_sent:.2f} s after it was sent; "
                              "measured from then")
        y = w["angle"]
        if axis == "yaw":  # from the heading held at the start, wrapped to ±pi
            y = (y - self.level_yaw + math.pi) % (2 * math.pi) - math.pi
        r = np.where((w["t"] >= t_step) & (w["t"] < t_back), plan.amplitude, 0.0)
        parts = {k: w[k] for k in ("P", "I", "D", "FF")}
        return CopterRecord(axis=axis, t=w["t"], r=r, y=y, u=w["u"], rate=w["rate"], rate_target=w["rate_target"],
                            t_step=t_step, t_back=t_back, t_dist=t_dist, t_off=t_off, t_end=t_end,
                            amplitude=plan.amplitude, disturbance=plan.disturbance if t_dist is not None else 0.0,
                            parts=parts)

    def run_tests(self, axes: Iterable[str], plan: StepPlan, yaw_plan: StepPlan | None = None) -> dict[str, CopterRecord]:
        out = {}
        for axis in axes:
            out[axis] = self.step_test(axis, yaw_plan if (axis == "yaw" and yaw_plan is not None) else plan)
        return out

