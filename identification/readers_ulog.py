"""PX4 ULog (``.ulg``) reader, through pyulog (the library PX4's Flight Review uses).

Rate loop (the default): ``u`` = the rate controller's normalized output (``vehicle_torque_setpoint.xyz``
on newer PX4, ``actuator_controls_0.control[0..2]`` on older), ``y`` = the body rate in rad/s
(``vehicle_angular_velocity.xyz``; older logs ``vehicle_attitude.rollspeed...`` or
``control_state.roll_rate...``), ``r`` = ``vehicle_rates_setpoint`` (rad/s), all on the time stamps of
``u``. Angle loop: ``y`` from the ``vehicle_attitude`` quaternion (rad), ``r`` from
``vehicle_attitude_setpoint``. Time is the ULog ``timestamp`` (µs since boot) in s. ``segments`` are the
armed spans (``vehicle_status.arming_state == 2``) less the landed ones (``vehicle_land_detected.landed``)
where the log records them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from identification.data import AXES, StepData, from_arrays, wanted_axes
from identification.exceptions import LogReadError

__all__ = ["read_ulog"]

_TOPICS = [
    "vehicle_torque_setpoint", "actuator_controls_0", "vehicle_angular_velocity", "vehicle_attitude", "control_state",
    "vehicle_rates_setpoint", "vehicle_attitude_setpoint", "vehicle_status", "vehicle_land_detected",
]
_ARMED = 2  # vehicle_status.arming_state ARMING_STATE_ARMED


def _topic(ulog, name):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    return None


def _first(ulog, options):
    """The first of ``options`` ``[(topic, [field per axis], label)]`` the log has: ``(t s, {axis: values}, label)``."""
    for name, fields, label in options:
        data = _topic(ulog, name)
        if data is not None and all(f in data for f in fields) and data["timestamp"].size >= 2:
            return data["timestamp"] * 1e-6, {a: np.asarray(data[f], dtype=float) for a, f in zip(AXES, fields)}, label
    return None


def _euler(q0, q1, q2, q3):
    roll = np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    pitch = np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return {"roll": roll, "pitch": pitch, "yaw": np.unwrap(yaw)}


def _spans(t: np.ndarray, flag: np.ndarray) -> list[tuple[float, float]]:
    edges = np.diff(np.concatenate([[0], flag.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [(float(t[a]), float(t[b])) for a, b in zip(starts, ends) if t[b] > t[a]]


def _segments(ulog, t0: float, t1: float) -> tuple[tuple, tuple, str]:
    """Armed and not-landed spans within ``t0..t1``, the spans left out with why, and a note."""
    status = _topic(ulog, "vehicle_status")
    note = []
    spans = [(t0, t1)]
    excluded = []
    if status is not None and "arming_state" in status:
        ts = status["timestamp"] * 1e-6
        armed = np.asarray(status["arming_state"]) == _ARMED
        if armed.any():
            spans = _spans(ts, armed)
            excluded += [(a, b, "disarmed") for a, b in _spans(ts, ~armed)]
        else:
            note.append("vehicle_status.arming_state never ARMED in this log (not used)")
    land = _topic(ulog, "vehicle_land_detected")
    if land is not None and "landed" in land:
        tl = land["timestamp"] * 1e-6
        landed = np.asarray(land["landed"]).astype(bool)
        flying = _spans(tl, ~landed)
        excluded += [(a, b, "on the ground") for a, b in _spans(tl, landed)]
        spans = [(max(a, c), min(b, d)) for a, b in spans for c, d in flying if min(b, d) > max(a, c)]
    spans = [(max(a, t0), min(b, t1)) for a, b in spans if min(b, t1) > max(a, t0)]
    return tuple(spans), tuple(excluded), "; ".join(note)


def read_ulog(path: str | Path, axis: str | None = None, *, loop: str = "auto") -> dict[str, StepData]:
    """Axes from a PX4 ULog file.

    Parameters
    ----------
    path : str or Path
    axis : {"roll", "pitch", "yaw", "all"} or None, optional
        Default ``None``: all three.
    loop : {"auto", "rate", "angle"}, optional
        ``rate``: controller output -> body rate (rad/s); ``angle``: controller output -> attitude (rad).
        Default ``"auto"``: ``rate``.

    Raises
    ------
    LogReadError
        Not a readable ULog, or without the controller output or the body rate / attitude.
    """
    from pyulog import ULog

    path = Path(path)
    wanted = wanted_axes(axis)
    if loop not in ("auto", "rate", "angle"):
        raise LogReadError(f"loop must be auto, rate or angle; got {loop!r}")
    try:
        ulog = ULog(str(path), _TOPICS, disable_str_exceptions=True)
    except Exception as exc:  # noqa: BLE001 - pyulog raises many types for a damaged file
        raise LogReadError(f"{path}: not a readable ULog file ({type(exc).__name__}: {exc})") from None
    effort = _first(ulog, [
        ("vehicle_torque_setpoint", [f"xyz[{i}]" for i in range(3)], "vehicle_torque_setpoint.xyz"),
        ("actuator_controls_0", [f"control[{i}]" for i in range(3)], "actuator_controls_0.control[0..2]"),
    ])
    if effort is None:
        raise LogReadError(f"{path}: no rate-controller output (vehicle_torque_setpoint or actuator_controls_0) in this ULog")
    t, u, u_label = effort
    if loop in ("auto", "rate"):
        meas = _first(ulog, [
            ("vehicle_angular_velocity", [f"xyz[{i}]" for i in range(3)], "vehicle_angular_velocity.xyz"),
            ("vehicle_attitude", ["rollspeed", "pitchspeed", "yawspeed"], "vehicle_attitude.rollspeed/pitchspeed/yawspeed"),
            ("control_state", ["roll_rate", "pitch_rate", "yaw_rate"], "control_state.roll_rate/pitch_rate/yaw_rate"),
        ])
        ref = _first(ulog, [("vehicle_rates_setpoint", ["roll", "pitch", "yaw"], "vehicle_rates_setpoint")])
        kind, y_unit = "rate", "rad/s"
    else:
        att = _topic(ulog, "vehicle_attitude")
        meas = None
        if att is not None and all(f"q[{i}]" in att for i in range(4)):
            meas = (att["timestamp"] * 1e-6, _euler(*(np.asarray(att[f"q[{i}]"], dtype=float) for i in range(4))),
                    "vehicle_attitude.q -> Euler")
        ref = _first(ulog, [("vehicle_attitude_setpoint", ["roll_body", "pitch_body", "yaw_body"], "vehicle_attitude_setpoint")])
        kind, y_unit = "angle", "rad"
    if meas is None:
        raise LogReadError(f"{path}: no {'body rate' if kind == 'rate' else 'attitude'} topic in this ULog")
    t_y, y, y_label = meas
    lo, hi = max(t[0], t_y[0]), min(t[-1], t_y[-1])
    sel = (t >= lo) & (t <= hi)
    if sel.sum() < 2:
        raise LogReadError(f"{path}: the controller output and the {kind} do not overlap in time")
    segments, excluded, note = _segments(ulog, float(t[sel][0]), float(t[sel][-1]))
    units = f"u = {u_label} (normalized -1..1); y = {y_label} ({y_unit})"
    if ref is not None:
        units += f"; r = {ref[2]} ({y_unit})"
    if note:
        units += f"; {note}"
    out = {}
    for a in wanted:
        ya = np.interp(t[sel], t_y, y[a])
        ra = np.interp(t[sel], ref[0], ref[1][a]) if ref is not None else None
        out[a] = from_arrays(t[sel], u[a][sel], ya, ra, None, a, str(path), loop=kind, units=units,
                             segments=segments, excluded=excluded)
    return out
