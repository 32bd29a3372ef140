"""PX4's multicopter attitude/rate-controller parameters: names per axis, documented ranges, defaults.

The numbers come from PX4 parameter metadata (``etc/extras/parameters.json.xz`` of the PX4 build,
PX4-Autopilot ``main`` 02e73e3b6f, metadata version 1): ``default`` is the firmware default (before
any airframe file), ``min``/``max`` the documented range (``inf`` where the metadata gives none). The
SIH airframe 10040 keeps these defaults for every parameter below except ``IMU_INTEG_RATE`` (250 Hz
there) and PX4's SITL startup script's ``SDLOG_PROFILE`` (131).

mavtune may change, per axis, the attitude P, the rate PID (``P``, ``I``, ``D``, ``FF`` and the
gain ``K`` that multiplies P, I and D), the rate integrator limit and the rate limit. The filters
and the yaw weight are read (the mapping needs them), never written.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["Px4Param", "PARAMS", "AXES", "TUNED", "CONTEXT", "param_names", "axis_params", "bounds",
           "check_params", "firmware_defaults", "is_integer", "is_px4_multirotor"]

INF = math.inf
AXES = ("roll", "pitch", "yaw")
_MAV_AUTOPILOT_PX4 = 12
_MULTIROTORS = {2, 3, 4, 13, 14, 15}  # MAV_TYPE quad, coaxial, heli, hexa, octo, tricopter


def is_px4_multirotor(autopilot: int, vehicle_type: int) -> bool:
    """Whether a HEARTBEAT's ``autopilot``/``type`` is PX4 (``MAV_AUTOPILOT_PX4``) on a multirotor."""
    return int(autopilot) == _MAV_AUTOPILOT_PX4 and int(vehicle_type) in _MULTIROTORS


@dataclass(frozen=True)
class Px4Param:
    """One parameter as PX4's metadata documents it.

    Attributes
    ----------
    name : str
    default : float
        The firmware default.
    min, max : float
        The documented range (``-inf``/``inf``: none documented).
    units : str
        ``""`` for dimensionless (the rate gains act on rad/s errors and give normalized torque).
    kind : {"float", "int32"}
        ``int32`` parameters travel bytewise over MAVLink (see :mod:`assistant.params`).
    description : str
        The metadata's short description.
    """

    name: str
    default: float
    min: float
    max: float
    units: str
    kind: str
    description: str


def _p(name: str, default: float, lo: float, hi: float, units: str, kind: str, description: str) -> Px4Param:
    return Px4Param(name, float(default), float(lo), float(hi), units, kind, description)


# PX4 parameter metadata (PX4-Autopilot main 02e73e3b6f), copied by a script; tests/test_px4_params.py
# compares this table with the metadata file when the peer is present.
_TABLE = (
    _p("MC_ROLL_P", 4.0, 0.0, 12.0, "", "float", "Roll P gain"),
    _p("MC_ROLLRATE_P", 0.15, 0.01, 0.5, "", "float", "Roll rate P gain"),
    _p("MC_ROLLRATE_I", 0.2, 0.0, INF, "", "float", "Roll rate I gain"),
    _p("MC_ROLLRATE_D", 0.003, 0.0, 0.01, "", "float", "Roll rate D gain"),
    _p("MC_ROLLRATE_FF", 0.0, 0.0, INF, "", "float", "Roll rate feedforward"),
    _p("MC_ROLLRATE_K", 1.0, 0.01, 5.0, "", "float", "Roll rate controller gain"),
    _p("MC_RR_INT_LIM", 0.3, 0.0, INF, "", "float", "Roll rate integrator limit"),
    _p("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "float", "Max roll rate"),
    _p("MC_PITCH_P", 4.0, 0.0, 12.0, "", "float", "Pitch P gain"),
    _p("MC_PITCHRATE_P", 0.15, 0.01, 0.6, "", "float", "Pitch rate P gain"),
    _p("MC_PITCHRATE_I", 0.2, 0.0, INF, "", "float", "Pitch rate I gain"),
    _p("MC_PITCHRATE_D", 0.003, 0.0, INF, "", "float", "Pitch rate D gain"),
    _p("MC_PITCHRATE_FF", 0.0, 0.0, INF, "", "float", "Pitch rate feedforward"),
    _p("MC_PITCHRATE_K", 1.0, 0.01, 5.0, "", "float", "Pitch rate controller gain"),
    _p("MC_PR_INT_LIM", 0.3, 0.0, INF, "", "float", "Pitch rate integrator limit"),
    _p("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "float", "Max pitch rate"),
    _p("MC_YAW_P", 2.8, 0.0, 5.0, "", "float", "Yaw P gain"),
    _p("MC_YAWRATE_P", 0.2, 0.0, 0.6, "", "float", "Yaw rate P gain"),
    _p("MC_YAWRATE_I", 0.1, 0.0, INF, "", "float", "Yaw rate I gain"),
    _p("MC_YAWRATE_D", 0.0, 0.0, INF, "", "float", "Yaw rate D gain"),
    _p("MC_YAWRATE_FF", 0.0, 0.0, INF, "", "float", "Yaw rate feedforward"),
    _p("MC_YAWRATE_K", 1.0, 0.01, 5.0, "", "float", "Yaw rate controller gain"),
    _p("MC_YR_INT_LIM", 0.3, 0.0, INF, "", "float", "Yaw rate integrator limit"),
    _p("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "float", "Max yaw rate"),
    _p("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "", "float", "Yaw weight"),
    _p("MC_YAW_TQ_CUTOFF", 2.0, 0.0, 10.0, "Hz", "float", "Low pass filter cutoff frequency for yaw torque setpoint"),
    _p("IMU_GYRO_CUTOFF", 40.0, 0.0, 1000.0, "Hz", "float", "Low pass filter cutoff frequency for gyro"),
    _p("IMU_DGYRO_CUTOFF", 20.0, 0.0, 1000.0, "Hz", "float", "Cutoff frequency for angular acceleration (D-Term filter)"),
    _p("IMU_INTEG_RATE", 200, 100.0, 1000.0, "Hz", "int32", "IMU integration rate"),
    _p("CA_ROTOR0_CT", 6.5, 0.0, 100.0, "", "float", "Thrust coefficient of rotor 0"),
    _p("CA_ROTOR1_CT", 6.5, 0.0, 100.0, "", "float", "Thrust coefficient of rotor 1"),
    _p("CA_ROTOR2_CT", 6.5, 0.0, 100.0, "", "float", "Thrust coefficient of rotor 2"),
    _p("CA_ROTOR3_CT", 6.5, 0.0, 100.0, "", "float", "Thrust coefficient of rotor 3"),
    _p("SDLOG_PROFILE", 1, 0.0, 4095.0, "", "int32", "Logging topic profile (integer bitmask)"),
    _p("SDLOG_MODE", 0, -INF, INF, "", "int32", "Logging Mode"),
    _p("MIS_TAKEOFF_ALT", 2.5, 0.0, INF, "m", "float", "Default take-off altitude"),
    _p("MPC_THR_HOVER", 0.5, 0.1, 0.8, "norm", "float", "Vertical thrust required to hover"),
)
PARAMS: dict[str, Px4Param] = {p.name: p for p in _TABLE}

_AX = {"roll": ("ROLL", "RR"), "pitch": ("PITCH", "PR"), "yaw": ("YAW", "YR")}
RATE_FIELDS = ("P", "I", "D", "FF", "K")


def axis_params(axis: str) -> dict[str, str]:
    """The tunable parameters of ``axis`` by role: ``att_P``, ``P``, ``I``, ``D``, ``FF``, ``K``, ``int_lim``, ``rate_max``.

    Raises
    ------
    ValueError
        ``axis`` is not roll, pitch or yaw.
    """
    if axis not in _AX:
        raise ValueError(f"axis must be one of {', '.join(AXES)}, got {axis!r}")
    big, short = _AX[axis]
    out = {"att_P": f"MC_{big}_P"}
    out.update({k: f"MC_{big}RATE_{k}" for k in RATE_FIELDS})
    out["int_lim"] = f"MC_{short}_INT_LIM"
    out["rate_max"] = f"MC_{big}RATE_MAX"
    return out


def param_names(axis: str) -> tuple[str, ...]:
    """The parameter names mavtune may change on ``axis``, in :func:`axis_params` order."""
    return tuple(axis_params(axis).values())


TUNED: tuple[str, ...] = tuple(n for a in AXES for n in param_names(a))
# Read for the mapping (filters, yaw weight, loop rate), never written.
CONTEXT: tuple[str, ...] = ("MC_YAW_WEIGHT", "MC_YAW_TQ_CUTOFF", "IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF", "IMU_INTEG_RATE")


def bounds(name: str) -> tuple[float, float]:
    """The documented ``(min, max)`` of ``name`` (``-inf``/``inf`` where none is documented).

    Raises
    ------
    KeyError
        ``name`` is not in the table.
    """
    try:
        p = PARAMS[name]
    except KeyError:
        raise KeyError(f"{name} is not a PX4 parameter mavtune knows") from None
    return p.min, p.max


def is_integer(name: str) -> bool:
    """Whether ``name`` is an INT32 parameter (sent bytewise)."""
    p = PARAMS.get(name)
    return p is not None and p.kind == "int32"


def check_params(values: Mapping[str, float]) -> list[str]:
    """Problems of ``values``: unknown names, non-finite values, values outside the documented range."""
    problems = []
    for name, value in values.items():
        if name not in PARAMS:
            problems.append(f"{name} is not a PX4 parameter mavtune knows")
            continue
        lo, hi = bounds(name)
        v = float(value)
        if not math.isfinite(v):
            problems.append(f"{name} = {value!r} is not finite")
        elif not lo <= v <= hi:
            problems.append(f"{name} = {v:.6g} outside its documented range [{lo:g}, {hi:g}]")
        elif is_integer(name) and v != int(v):
            problems.append(f"{name} = {v:.6g} is not an integer")
    return problems


def firmware_defaults(names: tuple[str, ...] | None = None) -> dict[str, float]:
    """The firmware defaults of ``names`` (default: every tuned parameter)."""
    return {n: PARAMS[n].default for n in (TUNED if names is None else names)}
