"""The ArduCopter vehicle profile: ``ATC_*`` parameter names, their documented ranges, recognition.

The flight, the tests and the design mapping are in :mod:`assistant.ardupilot_vehicle`
(vehicle and pipeline of the session) and :mod:`assistant.ardupilot_model` (the firmware's
controller and the mapping); this module stays light so that :mod:`assistant.profiles` can list it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from assistant.ardupilot_model import RANGES, _range_key, axis_from_params, param_names
from assistant.profiles.base import ProfileError, VehicleProfile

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
    description = "ArduCopter (ArduPilot multirotor): ATC_ANG_*_P -> ATC_RAT_*_P/I/D cascade, 400 Hz"
    structure = "foptd"
    concurrent_tests = True
    disturbance_injection = False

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
