"""Quaternion <-> Euler angles in MAVLink's convention (``[w, x, y, z]``, ZYX Euler, rad)."""

from __future__ import annotations

import math
from typing import Iterable


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> list[float]:
    """Quaternion ``[w, x, y, z]`` of ZYX Euler angles ``roll, pitch, yaw`` in rad."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def euler_from_quaternion(q: Iterable[float]) -> tuple[float, float, float]:
    """ZYX Euler angles ``(roll, pitch, yaw)`` in rad of a quaternion ``[w, x, y, z]``.

    The quaternion is normalised first. Raises ValueError if it is non-finite or
    (near) zero, so that a corrupted message can never become an attitude.
    """
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError("quaternion is degenerate or non-finite")
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
