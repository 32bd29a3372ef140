"""The vehicles mavtune tunes: one package each (``hover``, ``arducopter``, ``px4``), behind :class:`VehicleProfile`.

A vehicle package holds its profile (parameter names, documented ranges, recognition from
``HEARTBEAT``), how it flies the tests, and how it maps a design onto its firmware. The profile
is the one factory the CLI and the session get a vehicle from
(:meth:`VehicleProfile.session_parts`); neither names a vehicle. :data:`PACKAGES` is the only
list of them: adding a vehicle is a package ``assistant/vehicles/<name>/`` whose ``__init__``
exports ``PROFILE`` (its :class:`VehicleProfile` subclass) and one name here
(docs/architecture.md, "Adding a vehicle").

``detect(autopilot, vehicle_type)`` picks the profile from a ``HEARTBEAT``; ``by_name(name)``
serves ``--vehicle NAME``.
"""

from __future__ import annotations

from importlib import import_module

from assistant.vehicles.base import ProfileError, SessionParts, VehicleProfile
from assistant.vehicles.tune_options import TUNE_OPTIONS, OptionRefused, TuneOption

__all__ = ["PACKAGES", "PROFILES", "ProfileError", "OptionRefused", "SessionParts", "TuneOption", "TUNE_OPTIONS",
           "VehicleProfile", "by_name", "detect", "profile_of_log"]

#: The vehicle packages, in the order detection tries them.
PACKAGES: tuple[str, ...] = ("hover", "arducopter", "px4")

# name -> profile class (each package's ``PROFILE``), in the order of PACKAGES.
PROFILES: dict[str, type[VehicleProfile]] = {}
for _package in PACKAGES:
    _cls = import_module(f"assistant.vehicles.{_package}").PROFILE
    PROFILES[_cls.name] = _cls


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


def profile_of_log(source: str) -> VehicleProfile | None:
    """The profile of the vehicle that wrote ``source``, or ``None``.

    An on-board log by its format (``.bin``: ArduCopter, ``.ulg``: PX4, ``.mcap``: hover); a MAVLink
    telemetry log (``.tlog``) by its vehicle's first ``HEARTBEAT``.
    """
    for cls in PROFILES.values():
        if cls.writes_log(str(source)):
            return cls()
    if str(source).lower().endswith(".tlog"):
        beat = _tlog_heartbeat(str(source))
        if beat is not None:
            for cls in PROFILES.values():
                if cls.matches(*beat):
                    return cls()
    return None


_MAV_TYPE_GCS = 6
_HEARTBEATS_READ = 50  # the vehicle's HEARTBEAT comes within its first few (1 Hz, among a GCS's)


def _tlog_heartbeat(path: str) -> tuple[int, int] | None:
    """``(autopilot, type)`` of the first non-GCS ``HEARTBEAT`` of a tlog; ``None`` when there is none."""
    from pymavlink import mavutil

    try:
        log = mavutil.mavlogfile(path, robust_parsing=True)
    except OSError:
        return None
    try:
        for _ in range(_HEARTBEATS_READ):
            msg = log.recv_match(type="HEARTBEAT")
            if msg is None:
                return None
            if int(msg.type) != _MAV_TYPE_GCS:
                return int(msg.autopilot), int(msg.type)
    finally:
        log.close()
    return None
