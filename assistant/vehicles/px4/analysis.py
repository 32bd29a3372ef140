"""Offline: ``MC_*`` proposals from a PX4 ULog (``.ulg``).

The rate plant ``b0/(s+a0) e^{-Ls}`` of roll and pitch is identified from ``vehicle_torque_setpoint``
to ``vehicle_angular_velocity`` (``identification.readers_ulog``) inside the attitude-step windows
found on the angle; the gains in force are the log's parameters (initial values with their changes
applied). The design and its mapping are those of ``mavtune tune`` on PX4 (the shared cascade
pipeline with PX4's firmware adapter).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["propose_mc", "read_params"]


def read_params(path: str | Path) -> dict[str, float]:
    """The parameter values a ULog records: its initial values, then its changes in order (the last holds)."""
    from pyulog import ULog

    ulog = ULog(str(path), [], disable_str_exceptions=True)
    params = {str(k): float(v) for k, v in ulog.initial_parameters.items()}
    for _stamp, name, value in ulog.changed_parameters:
        params[str(name)] = float(value)
    return params


def propose_mc(path: str | Path, axes: tuple[str, ...] = ("roll", "pitch")) -> dict[str, Any]:
    """Identify, design and map ``axes`` of a ULog; the JSON-ready proposal per axis (or why not)."""
    from identification import read_log

    from assistant.vehicles.cascade_session import propose_offline
    from assistant.vehicles.px4.firmware import PX4_FIRMWARE

    params = read_params(path)
    rates = read_log(path, loop="rate")
    angles = _with_setpoint(path, read_log(path, loop="angle"))
    # as a tune without --ms-max on PX4: no less robust than the log's gains (PX4's defaults run above Ms 1.4)
    return propose_offline(PX4_FIRMWARE, params, rates, angles, axes, ms_in_force=True)


def _with_setpoint(path: str | Path, angles: dict[str, Any]) -> dict[str, Any]:
    """``angles`` with ``r`` = the logged attitude set-point (``vehicle_attitude_setpoint.q_d``), so the
    attitude steps are found on it; unchanged when the log has none."""
    from dataclasses import replace

    import numpy as np
    from pyulog import ULog

    ulog = ULog(str(path), ["vehicle_attitude_setpoint"], disable_str_exceptions=True)
    sp = next((d.data for d in ulog.data_list if d.name == "vehicle_attitude_setpoint" and d.multi_id == 0), None)
    if sp is None or not all(f"q_d[{i}]" in sp for i in range(4)) or sp["timestamp"].size < 2:
        return angles
    q0, q1, q2, q3 = (np.asarray(sp[f"q_d[{i}]"], dtype=float) for i in range(4))
    euler = {"roll": np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2)),
             "pitch": np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))}
    t = sp["timestamp"] * 1e-6

    def held(times: Any, values: Any) -> Any:  # the set-point holds until the next one (no ramps between samples)
        return values[np.clip(np.searchsorted(t, times, side="right") - 1, 0, t.size - 1)]

    return {axis: (replace(data, r=held(data.t, euler[axis])) if axis in euler else data)
            for axis, data in angles.items()}
