"""Axis names and their MAVLink numbers (``PID_TUNING.axis``, the disturbance command's param1)."""

from __future__ import annotations

AXES: tuple[str, ...] = ("roll", "pitch", "yaw")
# PID_TUNING's axis field (PID_TUNING_AXIS: 1 roll, 2 pitch, 3 yaw) and the disturbance command's param1.
AXIS_NUMBER: dict[str, int] = {"roll": 1, "pitch": 2, "yaw": 3}
_AXIS_OF_NUMBER = {n: a for a, n in AXIS_NUMBER.items()}


def check_axis(axis: str) -> str:
    """Return ``axis`` if it is one of :data:`AXES`; ValueError naming the argument otherwise."""
    if axis not in AXIS_NUMBER:
        raise ValueError(f"axis must be one of {', '.join(AXES)}, got {axis!r}")
    return axis


def axis_from_number(number: int) -> str:
    """The axis name of a MAVLink axis number (1 roll, 2 pitch, 3 yaw); ValueError otherwise."""
    try:
        return _AXIS_OF_NUMBER[int(number)]
    except (KeyError, ValueError, TypeError):
        raise ValueError(f"axis number must be 1 (roll), 2 (pitch) or 3 (yaw), got {number!r}") from None
