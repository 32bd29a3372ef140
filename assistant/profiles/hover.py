"""The hover rig (mavtune's own SITL): the paper's 2-DOF PID on board, one parameter per gain."""

from __future__ import annotations

import math
from typing import Any, Mapping

from assistant.profiles.base import VehicleProfile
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
