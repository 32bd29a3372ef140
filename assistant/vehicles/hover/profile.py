"""The hover rig (mavtune's own SITL): the paper's 2-DOF PID on board, one parameter per gain."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Mapping

from assistant.vehicles.base import ProfileError, SessionParts, VehicleProfile
from contract import HOVER_GAINS, hover_param_name, hover_spec

__all__ = ["HoverProfile"]

_MAV_AUTOPILOT_GENERIC = 0
_MAV_TYPE_QUADROTOR = 2
_FIELDS = tuple(g.field for g in HOVER_GAINS)


class HoverProfile(VehicleProfile):
    """The 3-DOF hover rig of the paper's Section VI, as the bundled simulator implements it.

    Each axis runs eq. (16)-(17) with the derivative filter of eq. (38) and the
    lead-lag ``F(s)``; its eight ``HOV_<AX>_*`` parameters are exactly the fields of
    ``tuning.PID2DOF`` (contract.hover_params), so a design maps one to one and the
    controller checked is the design itself. The identified plant is effort (V) to
    angle (rad), ``b0/s^2 e^{-Ls}``; the axes are decoupled, so one test excites all
    three, and the simulator accepts disturbance injection.
    """

    name = "hover"
    description = "the mavtune Hover SITL (3-DOF hover rig, HOV_* gains)"
    structure = "di"
    concurrent_tests = True
    disturbance_injection = True
    per_axis_refused = None  # the generic session: each axis's rule set is its design's and its gate's
    refused_options = {"no_fly": "the hover rig stands on its pivot and never flies: there is no flight to leave to a pilot",
                       "land_between": "the hover rig stands on its pivot and never flies: there is nothing to land",
                       "pilot_on_sticks": "the hover rig stands on its pivot and never flies: no failsafe to override",
                       "disturbance_test": "the hover rig has one disturbance test, its own voltage injection"}

    def session_parts(self, link: Any, options: Mapping[str, Any], config: Any, settings: Any, *,
                      backup_path: Path, log_path: Path | None,
                      on_phase: Callable[[str], None] | None = None) -> SessionParts:
        """The hover rig's session: :class:`~assistant.vehicles.hover.vehicle.MavlinkVehicle` and the
        generic pipeline (the design IS the on-board controller); ``config`` as built."""
        from dataclasses import replace

        from assistant.pipeline import DefaultPipeline
        from assistant.vehicles.hover.steptest import TestPlan
        from assistant.vehicles.hover.vehicle import MavlinkVehicle

        settling = float(options["settling"])
        try:
            # Hold each step about twice the settling time: 4/(zeta wn) underestimates the 2 % settling
            # of a critically damped reference, and a step still moving would leak into IAE_d.
            plan = TestPlan(amplitude=math.radians(float(options["amplitude_deg"])), disturbance=float(options["disturbance"]),
                            envelope=math.radians(float(options["envelope_deg"])), hold=2.0 * settling,
                            disturb=1.5 * settling)
        except ValueError as exc:
            raise ProfileError(f"test plan on {self.name}: {exc}") from None
        if not abs(plan.disturbance) <= 10.0:
            raise ProfileError(f"--disturbance: must be within the rig's ±10 V, got {plan.disturbance:g} V")
        vehicle = MavlinkVehicle(link, backup_path, log_path=log_path, rate_hz=float(options["rate"]),
                                 connect_timeout=float(options["connect_timeout"]), on_phase=on_phase, vehicle=self,
                                 restore_budget_s=float(options["restore_budget"]))
        return SessionParts(vehicle=vehicle, pipeline=DefaultPipeline(self, settings).as_pipeline(),
                            config=replace(config, plan=plan))

    @classmethod
    def writes_log(cls, source: str) -> bool:
        return str(source).lower().endswith(".mcap")

    @classmethod
    def matches(cls, autopilot: int, vehicle_type: int) -> bool:
        return autopilot == _MAV_AUTOPILOT_GENERIC and vehicle_type == _MAV_TYPE_QUADROTOR

    def param_names(self, axis: str) -> tuple[str, ...]:
        return tuple(hover_param_name(self.check_axis(axis), g.suffix) for g in HOVER_GAINS)

    def bounds(self, name: str) -> tuple[float, float]:
        spec = hover_spec(name)
        return (spec.lower, spec.upper) if spec is not None else (-math.inf, math.inf)

    def gains_to_params(self, axis: str, gains: Mapping[str, float]) -> dict[str, float]:
        self.check_axis(axis)
        return {hover_param_name(axis, g.suffix): float(gains[g.field]) for g in HOVER_GAINS if g.field in gains}

    def params_to_gains(self, axis: str, params: Mapping[str, float]) -> dict[str, float]:
        self.check_axis(axis)
        out = {}
        for g in HOVER_GAINS:
            name = hover_param_name(axis, g.suffix)
            if name in params:
                out[g.field] = float(params[name])
        return out

    def gains_from_design(self, axis: str, design: Any) -> dict[str, float]:
        self.check_axis(axis)
        pid = design.pid.to_dict()
        return {k: float(pid[k]) for k in _FIELDS}

    def controller(self, axis: str, gains: Mapping[str, float]) -> Any:
        from tuning import PID2DOF

        self.check_axis(axis)
        return PID2DOF(**{k: float(gains[k]) for k in _FIELDS if k in gains})
