"""The ArduCopter vehicle profile: ``ATC_*`` parameter names, their documented ranges, recognition, its session.

The flight is :mod:`assistant.vehicles.arducopter.flight`, the session's vehicle
:mod:`~assistant.vehicles.arducopter.vehicle`, its numerics :mod:`~assistant.vehicles.arducopter.pipeline`
(the firmware's controller and the mapping: ``assistant.ardupilot_model``); this module stays light
(they are imported when a session is built) so that :mod:`assistant.vehicles` can list it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from assistant.ardupilot_model import RANGES, _range_key, axis_from_params, param_names
from assistant.vehicles.base import ProfileError, SessionParts, VehicleProfile

__all__ = ["ArduCopterProfile", "is_arducopter"]

_MULTIROTORS = {2, 3, 4, 13, 14, 15}  # MAV_TYPE quad, coaxial, heli, hexa, octo, tricopter
_ARDUPILOT = 3  # MAV_AUTOPILOT_ARDUPILOTMEGA


def is_arducopter(heartbeat: Any) -> bool:
    """Whether a HEARTBEAT is ArduPilot on a multirotor."""
    return ArduCopterProfile.matches(heartbeat.autopilot, heartbeat.type)


class ArduCopterProfile(VehicleProfile):
    """The session's view of ArduCopter's parameters: ``ATC_*`` names and documented ranges.

    A design's gains (``PID2DOF`` fields) become the ``ATC_*`` values the pipeline mapped them
    to (``mapped``, shared with :class:`ArduCopterVehicle`); the mapping itself is
    :func:`assistant.ardupilot_model.map_design`, called by :class:`ArduCopterPipeline`.
    """

    name = "arducopter"
    proposes_from_logs = True
    description = "ArduCopter (ArduPilot multirotor): ATC_ANG_*_P -> ATC_RAT_*_P/I/D cascade, 400 Hz"
    structure = "foptd"
    concurrent_tests = True
    disturbance_injection = False
    disturbance_unit = ("fraction of one motor's thrust removed by the SITL's SIM_ENGINE_MUL (--disturbance-test engine); "
                        "0 turns the disturbance test off (also the SYSID one)")
    per_axis_refused = ("its pipeline designs and maps every axis under one rule set, and ATC_INPUT_TC, which the "
                        "mapping sets, is one parameter for roll and pitch")
    # The angle loop settles in ~0.3 s, not the hover's 3 s; 10 deg steps stand out of the
    # EKF's attitude noise; GM 1.6 on the design model leaves the mapped loop GM ~1.9 (the
    # hover's 2 costs ~40 % of the disturbance rejection, docs/ardupilot.md); PID_TUNING at
    # 100 Hz jitters by a period in vehicle time (one rate fit in eight off), 50 Hz does not.
    tune_defaults = {"settling": 0.3, "amplitude_deg": 10.0, "envelope_deg": 30.0, "gm_min": 1.6, "rate": 50.0,
                     "disturbance": 0.1, "robust": False, "disturbance_test": "sysid"}

    def session_parts(self, link: Any, options: Mapping[str, Any], config: Any, settings: Any, *,
                      backup_path: Path, log_path: Path | None,
                      on_phase: Callable[[str], None] | None = None) -> SessionParts:
        """ArduCopter's session: it flies its tests (take-off to landing unless ``no_fly``), designs on
        the angle plant of the identified rate plant and gates the mapped cascade
        (:func:`~assistant.vehicles.arducopter.pipeline.gate_constraints`); yaw keeps its own 0.5 s
        settling unless the user gave ``--settling``."""
        from dataclasses import replace

        from assistant.vehicles.arducopter.flight import StepPlan, SysidPlan
        from assistant.vehicles.arducopter.pipeline import ArduCopterPipeline, gate_constraints
        from assistant.vehicles.arducopter.vehicle import ArduCopterVehicle

        given = options.get("given", frozenset())
        test = str(options.get("disturbance_test") or "sysid")
        if test not in ("sysid", "engine"):
            raise ProfileError(f"--disturbance-test: {self.name} flies sysid (SYSID mixer chirp) or engine "
                               f"(SITL's SIM_ENGINE_MUL step), got {test!r}")
        try:
            plan = StepPlan(amplitude=math.radians(float(options["amplitude_deg"])),
                            envelope=math.radians(float(options["envelope_deg"])),
                            disturbance=float(options["disturbance"]) if test == "engine" else 0.0)
        except ValueError as exc:
            raise ProfileError(f"test plan on {self.name}: {exc}") from None
        vehicle = ArduCopterVehicle(link, backup_path, profile=self, plan=plan, fly=not options["no_fly"], rate_hz=float(options["rate"]),
                                    connect_timeout=float(options["connect_timeout"]),
                                    restore_budget_s=float(options["restore_budget"]), log_path=log_path,
                                    on_phase=on_phase,
                                    disturbance_given=test == "engine" and ("disturbance" in given or "disturbance_test" in given),
                                    land_between=bool(options["land_between"]) if "land_between" in given else None,
                                    pilot_on_sticks=bool(options["pilot_on_sticks"]),
                                    disturbance_test=test,
                                    sysid_magnitude=SysidPlan().magnitude if test == "sysid" and float(options["disturbance"]) > 0 else 0.0)
        vehicle.one_group = bool(config.concurrent)
        pipeline = ArduCopterPipeline(vehicle, settings=settings, force=bool(options["force"]),
                                      yaw_settling=None if "settling" in given else 0.5,
                                      constraints=config.constraints, dm_min_fraction=config.dm_min_fraction)
        gate = gate_constraints(config.constraints, {k: options[k] for k in ("dm_min", "gm_min", "ms_max") if k in given})
        return SessionParts(vehicle=vehicle, pipeline=pipeline.as_pipeline(), config=replace(config, gate_constraints=gate),
                            summary=vehicle.summary)

    @classmethod
    def writes_log(cls, source: str) -> bool:
        return str(source).lower().endswith(".bin")

    def propose_from_log(self, source: str, progress: Callable[[str], None] | None = None,
                         identified: Any = None) -> dict[str, Any] | None:
        """``ATC_*`` proposals for a DataFlash log (:func:`~assistant.vehicles.arducopter.analysis.propose_atc`),
        designed on ``identified`` (the analysis's rate models) where given."""
        from assistant.vehicles.arducopter.analysis import propose_atc

        if not self.writes_log(source):
            return None
        if progress is not None:
            progress("ArduCopter: rate loops and ATC_* proposal")
        try:
            return propose_atc(source, identified=identified)
        except (OSError, ValueError, KeyError) as exc:
            return {"error": f"no ATC_* proposal: {exc}"}

    def __init__(self, mapped: dict[str, dict[str, float]] | None = None) -> None:
        self.mapped = mapped if mapped is not None else {}

    @classmethod
    def matches(cls, autopilot: int, vehicle_type: int) -> bool:
        return autopilot == _ARDUPILOT and vehicle_type in _MULTIROTORS

    def param_names(self, axis: str) -> tuple[str, ...]:
        return tuple(param_names(axis))

    def bounds(self, name: str) -> tuple[float, float]:
        try:
            return RANGES[_range_key(name)]
        except (KeyError, ValueError):
            return (-math.inf, math.inf)

    def gains_to_params(self, axis: str, gains: Mapping[str, float]) -> dict[str, float]:
        if all(k.startswith("ATC_") for k in gains):
            return {k: float(v) for k, v in gains.items()}
        return dict(self.mapped.get(axis, {}))

    def params_to_gains(self, axis: str, params: Mapping[str, float]) -> dict[str, float]:
        return {n: float(params[n]) for n in param_names(axis) if n in params}

    def gains_from_design(self, axis: str, design: Any) -> dict[str, float]:
        """The ``ATC_*`` values ``ArduCopterPipeline.design`` mapped ``design`` to (its ``params``)."""
        params = getattr(design, "params", None)
        if params is None:
            params = self.mapped.get(axis)
        if not params:
            raise ProfileError("ArduCopter designs are mapped by ArduCopterPipeline (they need the current ATC values)")
        return {k: float(v) for k, v in params.items()}

    def controller(self, axis: str, gains: Mapping[str, float]) -> Any:
        return axis_from_params(axis, self.gains_to_params(axis, gains))
