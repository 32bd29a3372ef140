"""Vehicle profiles: what is specific to one kind of vehicle, behind :class:`VehicleProfile`.

``detect(autopilot, vehicle_type)`` picks the profile from a ``HEARTBEAT``;
``by_name(name)`` serves ``--vehicle NAME``. Adding a vehicle is one module with a
``VehicleProfile`` subclass and one line in :data:`PROFILES`.
"""

from __future__ import annotations

from assistant.profiles.base import ProfileError, VehicleProfile
from assistant.profiles.hover import HoverProfile
from assistant.profiles.arducopter import ArduCopterProfile

__all__ = ["PROFILES", "ProfileError", "VehicleProfile", "HoverProfile", "by_name", "detect"]

# name -> profile class, in the order detection tries them.
PROFILES: dict[str, type[VehicleProfile]] = {
    HoverProfile.name: HoverProfile,
    ArduCopterProfile.name: ArduCopterProfile,
}


def by_name(name: str) -> VehicleProfile:
    """The profile called ``name`` (``--vehicle``); ProfileError listing the known ones otherwise."""
    try:
        return PROFILES[name]()
    except KeyError:
        raise ProfileError(f"vehicle must be one of {', '.join(PROFILES)}, got {name!r}") from None


def detect(autopilot: int, vehicle_type: int) -> VehicleProfile:
    """The profile of a vehicle whose ``HEARTBEAT`` says ``autopilot`` (MAV_AUTOPILOT) and ``vehicle_type`` (MAV_TYPE).

    Raises
    ------
    ProfileError
        No profile knows this vehicle (the message says how to force one).
    """
    for cls in PROFILES.values():
        if cls.matches(int(autopilot), int(vehicle_type)):
            return cls()
    raise ProfileError(f"no vehicle profile for autopilot {autopilot} (MAV_AUTOPILOT), type {vehicle_type} (MAV_TYPE); "
                       f"choose one with --vehicle {{{','.join(PROFILES)}}}")
