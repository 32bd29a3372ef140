"""Offline: ``ATC_*`` proposals from an ArduCopter DataFlash log (``.BIN``).

The rate plant ``b0/(s+a0) e^{-Ls}`` of roll and pitch is identified from ``RATE``
(``ROut``/``POut`` → ``R``/``P``, 400 Hz with ATTITUDE_FAST logging) inside the step windows
found on the angle (``identification.find_steps``); the gains in force come from the log's
``PARM`` messages. The design and its mapping are those of ``mavtune tune``
(:class:`assistant.ardupilot_vehicle.ArduCopterPipeline`), on the same firmware model.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from assistant.ardupilot_model import (
    ap_margins,
    axis_from_params,
    axis_to_params,
    map_design,
    param_names,
)

__all__ = ["propose_atc", "read_rate_loops"]

_RATE_FIELDS = {"roll": ("ROut", "R", "RDes"), "pitch": ("POut", "P", "PDes")}


def read_rate_loops(path: str | Path) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, float]]:
    """``RATE`` samples per axis (``t`` s, ``u`` normalized, ``rate``/``target`` rad/s) and the ``PARM`` values."""
    from pymavlink import DFReader

    rows: list[Any] = []
    params: dict[str, float] = {}
    log = DFReader.DFReader_binary(str(path), zero_time_base=False)
    try:
        while (msg := log.recv_match(type=["RATE", "PARM"])) is not None:
            if msg.get_type() == "PARM":
                params[str(msg.Name)] = float(msg.Value)
            else:
                rows.append(msg)
    finally:
        log.close()
    out = {}
    t = np.array([m.TimeUS * 1e-6 for m in rows])
    for axis, (u, y, r) in _RATE_FIELDS.items():
        out[axis] = {"t": t, "u": np.array([getattr(m, u) for m in rows]),
                     "rate": np.radians([getattr(m, y) for m in rows]),
                     "target": np.radians([getattr(m, r) for m in rows])}
    return out, params


def propose_atc(path: str | Path, *, settling: float = 0.3, gm_min: float = 1.6, force: bool = False) -> dict[str, Any]:
    """Identify, design and map roll and pitch of a DataFlash log; returns the JSON-ready proposal per axis.

    Each axis carries ``model`` (b0 rad/s² per unit output, a0 1/s, L s, fit R²), ``current`` and
    ``proposed`` ``ATC_*`` values, ``margins`` of the loop the firmware would run with each, the
    mapping's ``notes``, or ``error`` when it cannot be identified or designed.
    """
    from identification import (
        IdentificationError,
        PlantModel,
        StepData,
        fit_axis,
        read_log,
    )
    from identification.segment import find_steps
    from tuning import ReferenceModel, TuningError, design

    rates, params = read_rate_loops(path)
    angles = read_log(path)
    out: dict[str, Any] = {}
    for axis in ("roll", "pitch"):
        names = param_names(axis)
        missing = [n for n in names if n not in params]
        if missing or axis not in angles or rates[axis]["t"].size < 10:
            out[axis] = {"error": "log lacks " + (", ".join(missing) if missing else "RATE/ANG samples")}
            continue
        windows = find_steps(angles[axis])
        if not windows:
            out[axis] = {"error": "no attitude step in the log"}
            continue
        r = rates[axis]
        data = StepData(t=r["t"], u=r["u"], y=r["rate"], r=r["target"], d=np.zeros_like(r["t"]), axis=axis,
                        source=str(path))
        try:
            ident = fit_axis(data, "foptd", windows, u_limit=None)
        except IdentificationError as exc:
            out[axis] = {"error": f"not identified: {exc}"}
            continue
        m = ident.model
        L = float(m.L + ident.extra.get("hold_delay", 0.0))
        plant = {"b0": float(m.b0), "a0": float(m.a0), "L": L}
        current = axis_from_params(axis, params)
        entry: dict[str, Any] = {"model": {**plant, "fit_r2": float(ident.fit_r2)}, "windows": [list(w) for w in windows],
                                 "current": axis_to_params(axis, current), "margins_current": ap_margins(plant, current)}
        try:
            d = design(PlantModel.from_tf([plant["b0"]], [1.0, plant["a0"], 0.0], L), ReferenceModel.from_settling(settling),
                       T="auto", gm_min=gm_min)
        except (TuningError, ValueError) as exc:
            entry["error"] = f"no design: {exc}"
            out[axis] = entry
            continue
        mapping = map_design(d.pid.to_dict(), current, wc=d.margins.wc, input_tc=settling / 5.83 * 2.0, force=force,
                             envelope_rad=math.radians(5.0))
        entry.update(design=d.pid.to_dict(), T=d.T, proposed=axis_to_params(axis, mapping.gains),
                     margins_proposed=ap_margins(plant, mapping.gains), notes=mapping.notes, problems=mapping.problems)
        out[axis] = entry
    return out
