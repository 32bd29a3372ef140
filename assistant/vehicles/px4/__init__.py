"""PX4 multicopters: the SIH peer, parameters, the flight, the ULog, the rate-plant fit."""

from assistant.vehicles.px4.flight import (
    DISTURB_ROTORS,
    HOLD_MODE,
    OFFBOARD_MODE,
    Px4EnvelopeError,
    Px4Flight,
    Px4FlightError,
    Px4Plan,
    Px4Record,
    Px4Telemetry,
    Px4Test,
    custom_mode,
)
from assistant.vehicles.px4.ident import SIH, RateFit, SihPhysics, expected_fit, fit_rate, torque_step_equivalent
from assistant.vehicles.px4.parameters import (
    CONTEXT,
    PARAMS,
    TUNED,
    Px4Param,
    axis_params,
    bounds,
    check_params,
    firmware_defaults,
    is_integer,
    is_px4_multirotor,
    param_names,
)
from assistant.vehicles.px4.peer import BOOT_PARAMS, Px4NotFound, Px4Peer, Px4PeerError, find_px4, free_instance
from assistant.vehicles.px4.ulog import LogDownload, Px4LogError, download_latest, read_records

__all__ = [
    "BOOT_PARAMS", "CONTEXT", "DISTURB_ROTORS", "HOLD_MODE", "OFFBOARD_MODE", "PARAMS", "SIH", "TUNED",
    "LogDownload", "Px4EnvelopeError", "Px4Flight", "Px4FlightError", "Px4LogError", "Px4NotFound", "Px4Param",
    "Px4Peer", "Px4PeerError", "Px4Plan", "Px4Record", "Px4Telemetry", "Px4Test", "RateFit", "SihPhysics",
    "axis_params", "bounds", "check_params", "custom_mode", "download_latest", "expected_fit", "find_px4",
    "firmware_defaults", "fit_rate", "free_instance", "is_integer", "is_px4_multirotor", "param_names", "read_records", "torque_step_equivalent",
]
