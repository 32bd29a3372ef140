"""MAVLink telemetry (``.tlog``) and ArduPilot DataFlash (``.bin``) readers, via pymavlink.

tlog: ``y`` from ``ATTITUDE`` (rad, ``time_boot_ms``), ``u = P + I + D + FF``
from ``PID_TUNING`` (axis 1 roll, 2 pitch, 3 yaw), stamped with the
``time_boot_ms`` of the ``ATTITUDE`` received before it, and ``r`` from the
``ATTITUDE_TARGET`` quaternion. DataFlash: ``y``, ``r`` from ``ANG`` (or the
older loop-rate ``ATT``) ``Roll/Pitch/Yaw`` and ``DesRoll/...`` (deg), ``u``
from ``RATE`` ``ROut/POut/YOut`` of the same ``TimeUS``. Yaw is unwrapped.
"""

from __future__ import annotations

import functools

import math
from pathlib import Path
from typing import Any

import numpy as np

from contract import euler_from_quaternion
from identification.data import AXES, StepData, from_arrays, wanted_axes
from identification.exceptions import LogReadError

__all__ = ["read_tlog", "read_dataflash", "euler_from_quaternion"]

_PID_AXIS = {1: "roll", 2: "pitch", 3: "yaw"}
_MAV_TYPE_GCS = 6
_MAV_MODE_FLAG_SAFETY_ARMED = 128


def _build(path: Path, wanted, t, y, u, r_t, r, *, unwrap_yaw: bool = True, **meta) -> dict[str, StepData]:
    out = {}
    for a in wanted:
        if len(t[a]) < 2:
            continue
        ta = np.asarray(t[a])
        ya = np.asarray(y[a])
        if a == "yaw" and unwrap_yaw:
            ya = np.unwrap(ya)
        ra = None
        if len(r_t[a]) >= 2:
            rt = np.asarray(r_t[a])
            rv = np.unwrap(np.asarray(r[a])) if a == "yaw" and unwrap_yaw else np.asarray(r[a])
            order = np.argsort(rt, kind="stable")
            ra = np.interp(ta, rt[order], rv[order])
        out[a] = from_arrays(ta, u[a], ya, ra, None, a, str(path), **meta)
    if not out:
        raise LogReadError(f"{path}: no samples for {', '.join(wanted)} (need attitude and control-effort messages)")
    return out


def read_tlog(path: str | Path, axis: str | None = None) -> dict[str, StepData]:
    """Axes from a MAVLink telemetry log (``ATTITUDE``, ``PID_TUNING``, ``ATTITUDE_TARGET``)."""
    from pymavlink import mavutil

    path = Path(path)
    wanted = wanted_axes(axis)
    t: dict[str, list[float]] = {a: [] for a in AXES}
    y: dict[str, list[float]] = {a: [] for a in AXES}
    u: dict[str, list[float]] = {a: [] for a in AXES}
    r_t: dict[str, list[float]] = {a: [] for a in AXES}
    r: dict[str, list[float]] = {a: [] for a in AXES}
    vehicle = None  # (system, component) of the first ATTITUDE: ignore other sources
    last_att = None
    beats: list[tuple[float, bool]] = []  # the vehicle's HEARTBEATs: (log time, armed)
    armed_at: dict[str, list[bool]] = {a: [] for a in AXES}
    try:
        log = mavutil.mavlogfile(str(path), robust_parsing=True)
        try:
            while True:  # ends at the end of the file (recv_match -> None)
                msg = log.recv_match(type=["ATTITUDE", "PID_TUNING", "ATTITUDE_TARGET", "HEARTBEAT"])
                if msg is None:
                    break
                src = (msg.get_srcSystem(), msg.get_srcComponent())
                kind = msg.get_type()
                if kind == "HEARTBEAT":
                    if msg.type != _MAV_TYPE_GCS and (vehicle is None or src == vehicle):
                        beats.append((getattr(msg, "_timestamp", 0.0), bool(msg.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)))
                    continue
                if kind == "ATTITUDE":
                    vehicle = vehicle or src
                    if src == vehicle:
                        last_att = msg
                elif src != vehicle:
                    continue
                elif kind == "PID_TUNING" and last_att is not None and msg.axis in _PID_AXIS:
                    a = _PID_AXIS[msg.axis]
                    t[a].append(last_att.time_boot_ms * 1e-3)
                    armed_at[a].append(beats[-1][1] if beats else True)
                    y[a].append(getattr(last_att, a))
                    u[a].append(msg.P + msg.I + msg.D + msg.FF)
                elif kind == "ATTITUDE_TARGET":
                    for a, angle in zip(AXES, euler_from_quaternion(msg.q)):
                        r_t[a].append(msg.time_boot_ms * 1e-3)
                        r[a].append(angle)
        finally:
            log.close()
    except Exception as exc:  # noqa: BLE001 - pymavlink raises many types for a damaged file
        raise LogReadError(f"{path}: not a readable MAVLink tlog ({type(exc).__name__}: {exc})") from None
    if vehicle is None:
        raise LogReadError(f"{path}: no ATTITUDE messages in this tlog")
    segments, excluded = [], []
    if any(b for _, b in beats):  # the vehicle armed in this log: only its armed spans are flight data
        for a in wanted:
            if len(t[a]) >= 2:
                ta, flag = np.asarray(t[a]), np.asarray(armed_at[a], dtype=bool)
                edges = np.diff(np.concatenate([[0], flag.astype(int), [0]]))
                for i0, i1 in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1):
                    if ta[i1] > ta[i0]:
                        segments.append((float(ta[i0]), float(ta[i1])))
                if flag.size and not flag[0]:
                    first = int(np.argmax(flag)) if flag.any() else flag.size - 1
                    excluded.append((float(ta[0]), float(ta[first]), "before arming"))
                break
    units = "u = PID_TUNING.P+I+D+FF (controller units); y = ATTITUDE.roll/pitch/yaw (rad); r = ATTITUDE_TARGET.q (rad)"
    return _build(path, wanted, t, y, u, r_t, r, units=units, segments=tuple(segments), excluded=tuple(excluded))


_EV_ARMED, _EV_DISARMED, _EV_LAND_MAYBE, _EV_LANDED, _EV_NOT_LANDED = 10, 11, 17, 18, 28  # ArduPilot LogEvent ids


def _flight_segments(events, modes, arm, t0: float, t1: float):
    """Spans of the DataFlash log in the air in one flight mode: from ``NOT_LANDED`` (or the log start when the
    vehicle is armed in it) to ``LAND_COMPLETE(_MAYBE)``/disarm, cut at every mode change. Returns
    ``(segments, excluded)`` with ``excluded`` ``(t0, t1, why)``."""
    flying, start, excluded = [], None, []
    armed = not arm or not arm[0][1]  # the log starts at arming unless its first ARM message is an arming
    airborne = None if not any(e in (_EV_NOT_LANDED, _EV_LAND_MAYBE, _EV_LANDED) for _, e in events) else False
    edges = sorted([(t, "ev", e) for t, e in events] + [(t, "arm", a) for t, a in arm])
    state_t = t0
    for t, kind, value in edges:
        if kind == "arm":
            armed = bool(value)
        elif value == _EV_ARMED:
            armed = True
        elif value == _EV_DISARMED:
            armed = False
        elif value == _EV_NOT_LANDED:
            airborne = True
        elif value in (_EV_LAND_MAYBE, _EV_LANDED):
            airborne = False
        ok = armed and airborne is not False
        if ok and start is None:
            start = max(t, t0)
            if start > state_t:
                excluded.append((state_t, start, "on the ground or disarmed"))
        elif not ok and start is not None:
            flying.append((start, min(t, t1)))
            start, state_t = None, t
    if start is not None:
        flying.append((start, t1))
    elif not flying:
        flying = [] if airborne is not None or not armed else [(t0, t1)]
    cuts = sorted(t for t, _ in modes if t0 < t < t1)
    out = []
    for a, b in flying:
        pieces = [a] + [c for c in cuts if a < c < b] + [b]
        for c, d in zip(pieces[:-1], pieces[1:]):
            if d > c:
                out.append((c, d))
        excluded += [(c, c, "flight mode change") for c in cuts if a < c < b]
    out = [(max(a, t0), min(b, t1)) for a, b in out if min(b, t1) > max(a, t0)]
    return tuple(out), tuple(excluded)


def _stamp(path: Path) -> tuple[int, int]:
    """``(size, mtime_ns)`` of ``path`` (0, 0 when it cannot be read: the parser then says why)."""
    try:
        st = path.stat()
    except OSError:
        return 0, 0
    return st.st_size, st.st_mtime_ns


@functools.lru_cache(maxsize=2)
def _parse_dataflash(path: str, size: int, mtime_ns: int) -> tuple[Any, ...]:
    """The records of a DataFlash log :func:`read_dataflash` uses, parsed once per file version.

    ``analyze`` reads one log's rate loop, angle loop and every axis (six reads): DFReader's parse is
    99 % of that time. Keyed by size and mtime, so a file written again is parsed again.
    """
    from pymavlink import DFReader

    pid_name = {"roll": "PIDR", "pitch": "PIDP", "yaw": "PIDY"}
    att: dict[str, dict[int, Any]] = {"ANG": {}, "ATT": {}}  # pymavlink DFMessage (duck-typed)
    rate: dict[int, Any] = {}
    pids: dict[str, dict[int, Any]] = {n: {} for n in pid_name.values()}
    events, modes, arm = [], [], []
    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=False)
        try:
            while True:  # ends at the end of the file (recv_match -> None)
                msg = log.recv_match(type=["ANG", "ATT", "RATE", "PIDR", "PIDP", "PIDY", "EV", "MODE", "ARM"])
                if msg is None:
                    break
                kind = msg.get_type()
                if kind == "RATE":
                    rate[msg.TimeUS] = msg
                elif kind in pids:
                    pids[kind][msg.TimeUS] = msg
                elif kind == "EV":
                    events.append((msg.TimeUS * 1e-6, int(msg.Id)))
                elif kind == "MODE":
                    modes.append((msg.TimeUS * 1e-6, int(msg.ModeNum)))
                elif kind == "ARM":
                    arm.append((msg.TimeUS * 1e-6, int(msg.ArmState)))
                else:
                    att[kind][msg.TimeUS] = msg
        finally:
            log.close()  # the file and its mmap
    except Exception as exc:  # noqa: BLE001 - DFReader raises many types for a damaged file
        raise LogReadError(f"{path}: not a readable DataFlash log ({type(exc).__name__}: {exc})") from None
    return att, rate, pids, events, modes, arm


def read_dataflash(path: str | Path, axis: str | None = None, *, loop: str = "auto") -> dict[str, StepData]:
    """Axes from an ArduPilot DataFlash log.

    ``loop="rate"`` (the default when the log has it): ``u`` = ``RATE.ROut/POut/YOut`` (normalized), ``y`` =
    ``RATE.R/P/Y`` (deg/s -> rad/s), ``r`` = ``RATE.RDes/...``; without ``RATE`` the ``PIDR/PIDP/PIDY``
    records (``u = P + I + D + FF + DFF``, ``y = Act``, ``r = Tar``, rad/s). ``loop="angle"``: ``y``, ``r``
    from ``ANG`` (or the older loop-rate ``ATT``) ``Roll/Pitch/Yaw``, ``DesRoll/...`` (deg -> rad), ``u`` from
    ``RATE`` of the same ``TimeUS``. ``segments``: in the air (``EV`` NOT_LANDED to LAND_COMPLETE, armed),
    cut at ``MODE`` changes.
    """
    path = Path(path)
    wanted = wanted_axes(axis)
    if loop not in ("auto", "rate", "angle"):
        raise LogReadError(f"loop must be auto, rate or angle; got {loop!r}")
    angle_field = {"roll": "Roll", "pitch": "Pitch", "yaw": "Yaw"}
    out_field = {"roll": "ROut", "pitch": "POut", "yaw": "YOut"}
    rate_field = {"roll": "R", "pitch": "P", "yaw": "Y"}
    pid_name = {"roll": "PIDR", "pitch": "PIDP", "yaw": "PIDY"}
    att, rate, pids, events, modes, arm = _parse_dataflash(str(path.resolve()), *_stamp(path))
    has_pid = all(pids[pid_name[a]] for a in wanted)
    if rate:  # a RATE record without the measured rates (R, P, Y) holds only the controller output
        first = next(iter(rate.values()))
        if not all(f in first.get_fieldnames() for f in ("R", "P", "Y", "RDes", "PDes", "YDes")):
            rate_loop = False
        else:
            rate_loop = True
    else:
        rate_loop = False
    kind = "rate" if loop == "rate" or (loop == "auto" and (rate_loop or has_pid)) else "angle"
    if kind == "rate" and not (rate_loop or has_pid):
        raise LogReadError(f"{path}: no RATE or PIDR/PIDP/PIDY messages: this DataFlash log holds no rate loop")
    t: dict[str, list[float]] = {a: [] for a in AXES}
    y: dict[str, list[float]] = {a: [] for a in AXES}
    u: dict[str, list[float]] = {a: [] for a in AXES}
    r: dict[str, list[float]] = {a: [] for a in AXES}
    if kind == "rate" and rate_loop:
        stamps = sorted(rate)
        units = "u = RATE.ROut/POut/YOut (normalized -1..1); y = RATE.R/P/Y (deg/s -> rad/s); r = RATE.RDes/PDes/YDes (deg/s -> rad/s)"
        for stamp in stamps:
            m = rate[stamp]
            for a in wanted:
                t[a].append(stamp * 1e-6)
                y[a].append(math.radians(getattr(m, rate_field[a])))
                u[a].append(getattr(m, out_field[a]))
                r[a].append(math.radians(getattr(m, rate_field[a] + "Des")))
    elif kind == "rate":
        units = "u = PIDx.P+I+D+FF+DFF (normalized -1..1); y = PIDx.Act (rad/s); r = PIDx.Tar (rad/s)"
        for a in wanted:
            for stamp, m in sorted(pids[pid_name[a]].items()):
                t[a].append(stamp * 1e-6)
                y[a].append(float(m.Act))
                u[a].append(float(m.P + m.I + m.D + m.FF + getattr(m, "DFF", 0.0)))
                r[a].append(float(m.Tar))
    else:
        source = att["ANG"] if att["ANG"] else att["ATT"]
        stamps = sorted(set(source) & set(rate))
        if not stamps:
            raise LogReadError(f"{path}: no ANG/ATT and RATE messages with common TimeUS in this DataFlash log")
        units = (f"u = RATE.ROut/POut/YOut (normalized -1..1); y = {'ANG' if att['ANG'] else 'ATT'}.Roll/Pitch/Yaw "
                 "(deg -> rad); r = DesRoll/DesPitch/DesYaw (deg -> rad)")
        for stamp in stamps:
            m_att, m_rate = source[stamp], rate[stamp]
            for a in wanted:
                t[a].append(stamp * 1e-6)
                y[a].append(math.radians(getattr(m_att, angle_field[a])))
                u[a].append(getattr(m_rate, out_field[a]))
                r[a].append(math.radians(getattr(m_att, "Des" + angle_field[a])))
    firsts = [t[a][0] for a in wanted if t[a]]
    if not firsts:
        raise LogReadError(f"{path}: no samples for {', '.join(wanted)} in this DataFlash log")
    t0, t1 = min(firsts), max(t[a][-1] for a in wanted if t[a])
    segments, excluded = _flight_segments(events, modes, arm, t0, t1)
    meta = dict(loop=kind, units=units, segments=segments, excluded=excluded)
    return _build(path, wanted, t, y, u, t, r, unwrap_yaw=kind == "angle", **meta)
