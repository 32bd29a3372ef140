"""MAVLink telemetry (``.tlog``) and ArduPilot DataFlash (``.bin``) readers, via pymavlink.

tlog: ``y`` from ``ATTITUDE`` (rad, ``time_boot_ms``), ``u = P + I + D + FF``
from ``PID_TUNING`` (axis 1 roll, 2 pitch, 3 yaw), stamped with the
``time_boot_ms`` of the ``ATTITUDE`` received before it, and ``r`` from the
``ATTITUDE_TARGET`` quaternion. DataFlash: ``y``, ``r`` from ``ANG`` (or the
older loop-rate ``ATT``) ``Roll/Pitch/Yaw`` and ``DesRoll/...`` (deg), ``u``
from ``RATE`` ``ROut/POut/YOut`` of the same ``TimeUS``. Yaw is unwrapped.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from identification.data import StepData
from identification.errors import LogReadError
from contract import euler_from_quaternion
from identification.readers import AXES, _wanted_axes, from_arrays

__all__ = ["read_tlog", "read_dataflash", "euler_from_quaternion"]

_PID_AXIS = {1: "roll", 2: "pitch", 3: "yaw"}


def _build(path: Path, wanted, t, y, u, r_t, r) -> dict[str, StepData]:
    out = {}
    for a in wanted:
        if len(t[a]) < 2:
            continue
        ta = np.asarray(t[a])
        ya = np.asarray(y[a])
        if a == "yaw":
            ya = np.unwrap(ya)
        ra = None
        if len(r_t[a]) >= 2:
            rt = np.asarray(r_t[a])
            rv = np.unwrap(np.asarray(r[a])) if a == "yaw" else np.asarray(r[a])
            order = np.argsort(rt, kind="stable")
            ra = np.interp(ta, rt[order], rv[order])
        out[a] = from_arrays(ta, u[a], ya, ra, None, a, str(path))
    if not out:
        raise LogReadError(f"{path}: no samples for {', '.join(wanted)} (need attitude and control-effort messages)")
    return out


def read_tlog(path: str | Path, axis: str | None = None) -> dict[str, StepData]:
    """Axes from a MAVLink telemetry log (``ATTITUDE``, ``PID_TUNING``, ``ATTITUDE_TARGET``)."""
    from pymavlink import mavutil

    path = Path(path)
    wanted = _wanted_axes(axis)
    t = {a: [] for a in AXES}
    y = {a: [] for a in AXES}
    u = {a: [] for a in AXES}
    r_t = {a: [] for a in AXES}
    r = {a: [] for a in AXES}
    vehicle = None  # (system, component) of the first ATTITUDE: ignore other sources
    last_att = None
    try:
        log = mavutil.mavlogfile(str(path), robust_parsing=True)
        try:
            while True:  # ends at the end of the file (recv_match -> None)
                msg = log.recv_match(type=["ATTITUDE", "PID_TUNING", "ATTITUDE_TARGET"])
                if msg is None:
                    break
                src = (msg.get_srcSystem(), msg.get_srcComponent())
                kind = msg.get_type()
                if kind == "ATTITUDE":
                    vehicle = vehicle or src
                    if src == vehicle:
                        last_att = msg
                elif src != vehicle:
                    continue
                elif kind == "PID_TUNING" and last_att is not None and msg.axis in _PID_AXIS:
                    a = _PID_AXIS[msg.axis]
                    t[a].append(last_att.time_boot_ms * 1e-3)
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
    return _build(path, wanted, t, y, u, r_t, r)


def read_dataflash(path: str | Path, axis: str | None = None) -> dict[str, StepData]:
    """Axes from an ArduPilot DataFlash log (``ANG``/``ATT`` and ``RATE``)."""
    from pymavlink import DFReader

    path = Path(path)
    wanted = _wanted_axes(axis)
    angle_field = {"roll": "Roll", "pitch": "Pitch", "yaw": "Yaw"}
    out_field = {"roll": "ROut", "pitch": "POut", "yaw": "YOut"}
    att: dict[str, dict[int, object]] = {"ANG": {}, "ATT": {}}
    rate: dict[int, object] = {}
    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=False)
        try:
            while True:  # ends at the end of the file (recv_match -> None)
                msg = log.recv_match(type=["ANG", "ATT", "RATE"])
                if msg is None:
                    break
                kind = msg.get_type()
                if kind == "RATE":
                    rate[msg.TimeUS] = msg
                else:
                    att[kind][msg.TimeUS] = msg
        finally:
            log.close()  # the file and its mmap
    except Exception as exc:  # noqa: BLE001 - DFReader raises many types for a damaged file
        raise LogReadError(f"{path}: not a readable DataFlash log ({type(exc).__name__}: {exc})") from None
    source = att["ANG"] if att["ANG"] else att["ATT"]
    stamps = sorted(set(source) & set(rate))
    if not stamps:
        raise LogReadError(f"{path}: no ANG/ATT and RATE messages with common TimeUS in this DataFlash log")
    t = {a: [] for a in AXES}
    y = {a: [] for a in AXES}
    u = {a: [] for a in AXES}
    r = {a: [] for a in AXES}
    for stamp in stamps:
        m_att, m_rate = source[stamp], rate[stamp]
        for a in wanted:
            t[a].append(stamp * 1e-6)
            y[a].append(math.radians(getattr(m_att, angle_field[a])))
            u[a].append(getattr(m_rate, out_field[a]))
            r[a].append(math.radians(getattr(m_att, "Des" + angle_field[a])))
    return _build(path, wanted, t, y, u, t, r)
