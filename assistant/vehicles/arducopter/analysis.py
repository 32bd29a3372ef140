"""Offline: ``ATC_*`` proposals from an ArduCopter DataFlash log (``.BIN``).

The rate plant ``b0/(s+a0) e^{-Ls}`` of roll and pitch is identified from ``RATE``
(``ROut``/``POut`` → ``R``/``P``, 400 Hz with ATTITUDE_FAST logging; the reader is
``identification.readers_mavlink.read_dataflash``) inside the step windows found on the angle
(``identification.find_steps``); the gains in force come from the log's ``PARM`` messages. The
design and its mapping are those of ``mavtune tune`` (:class:`assistant.vehicles.arducopter.vehicle.ArduCopterPipeline`),
on the same firmware model.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


from assistant.ardupilot_model import (
    ap_margins,
    axis_from_params,
    axis_to_params,
    map_design,
    param_names,
)

__all__ = ["propose_atc", "read_params"]

def read_params(path: str | Path) -> dict[str, float]:
    """The parameter values a DataFlash log records (``PARM``; the last value of each name)."""
    from pymavlink import DFReader

    params: dict[str, float] = {}
    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    try:
        while (msg := log.recv_match(type=["PARM"])) is not None:
            params[str(msg.Name)] = float(msg.Value)
    finally:
        log.close()
    return params


def propose_atc(path: str | Path, *, settling: float = 0.3, gm_min: float = 1.6, force: bool = False,
                identified: Any = None) -> dict[str, Any]:
    """Identify, design and map roll and pitch of a DataFlash log; returns the JSON-ready proposal per axis.

    ``identified`` (axis -> ``IdentifiedAxis`` of the rate loop, e.g. ``mavtune analyze``'s own fit of the
    same log) is designed on instead of fitting again, so the log has one model and one delay. Default None.

    Each axis carries ``model`` (b0 rad/s² per unit output, a0 1/s, L s, fit R²), ``current`` and
    ``proposed`` ``ATC_*`` values, ``margins`` of the loop the firmware would run with each, the
    mapping's ``notes``, or ``error`` when it cannot be identified or designed.
    """
    from identification import IdentificationError, PlantModel, fit_axis

    from assistant.analysis import delay_parts
    from identification.readers_mavlink import read_dataflash
    from identification.segment import find_steps
    from tuning import ReferenceModel, TuningError, design

    params = read_params(path)
    rates = read_dataflash(path, loop="rate")  # RATE: ROut/POut -> R/P (rad/s)
    angles = read_dataflash(path, loop="angle")  # the step windows are found on the angle
    out: dict[str, Any] = {}
    for axis in ("roll", "pitch"):
        names = param_names(axis)
        missing = [n for n in names if n not in params]
        if missing or axis not in angles or axis not in rates:
            out[axis] = {"error": "log lacks " + (", ".join(missing) if missing else "RATE/ANG samples")}
            continue
        windows = find_steps(angles[axis])
        if not windows:
            out[axis] = {"error": "no attitude step in the log"}
            continue
        given = (identified or {}).get(axis)
        try:
            ident = given if given is not None else fit_axis(rates[axis], "foptd", windows, u_limit=None)
        except IdentificationError as exc:
            out[axis] = {"error": f"not identified: {exc}"}
            continue
        m = ident.model
        delay = delay_parts(ident)
        L = delay["design_s"]  # the fit's pure delay and the rate loop's hold, as `mavtune tune` designs
        plant = {"b0": float(m.b0), "a0": float(m.a0), "L": L}
        current = axis_from_params(axis, params)
        entry: dict[str, Any] = {"model": {**plant, "fit_r2": float(ident.fit_r2)}, "delay": delay,
                                 "windows": [list(w) for w in (ident.extra.get("windows") or windows)],
                                 "current": axis_to_params(axis, current), "margins_current": ap_margins(plant, current)}
        try:
            d = design(PlantModel.from_tf([plant["b0"]], [1.0, plant["a0"], 0.0], L), ReferenceModel.from_settling(settling),
                       method="ude-opt", T="auto", gm_min=gm_min)
        except (TuningError, ValueError) as exc:
            entry["error"] = f"no design: {exc}"
            out[axis] = entry
            continue
        mapping = map_design(d.pid.to_dict(), current, wc=d.margins.wc, input_tc=settling / 5.83 * 2.0, force=force,
                             envelope_rad=math.radians(5.0))
        entry.update(design=d.pid.to_dict(), T=d.T, proposed=axis_to_params(axis, mapping.gains),
                     margins_proposed=ap_margins(plant, mapping.gains), notes=mapping.notes, problems=mapping.problems)
        out[axis] = entry
    out["yaw"] = {"error": "yaw is not proposed from a log (roll and pitch only; `mavtune tune` designs yaw in flight)"}
    return out
