"""The vehicle's parameter store: the contract's hover gains with this vehicle's defaults (docs/interfaces.md §3)."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from contract import HOVER_AXIS_PREFIX, HOVER_GAINS

# The parameter names, units and bounds are the contract's (contract.hover_params):
# the simulator and the assistant check against the same table.
AXES = tuple(HOVER_AXIS_PREFIX.values())  # RLL, PIT, YAW: the parameter-name prefixes

# Deliberately mediocre but stable defaults: on 0.1/s^2 e^{-0.12 s} PM 40 deg,
# GM 3.8, IAE_d = Ti/Kp = 0.133 rad*s/V against the paper's 0.015 (docs/sitl.md).
DEFAULT_GAINS = {
    "RLL": {"KP": 30.0, "TI": 4.0, "TD": 0.8, "BETA": 1.0, "GAMMA": 0.0, "N": 0.05, "ALPHA": 0.0, "TAU": 0.0},
    "PIT": {"KP": 30.0, "TI": 4.0, "TD": 0.8, "BETA": 1.0, "GAMMA": 0.0, "N": 0.05, "ALPHA": 0.0, "TAU": 0.0},
    # Yaw's b0 is half of roll's (0.05 rad/s^2/V): twice the Kp gives the same loop.
    "YAW": {"KP": 60.0, "TI": 4.0, "TD": 0.8, "BETA": 1.0, "GAMMA": 0.0, "N": 0.05, "ALPHA": 0.0, "TAU": 0.0},
}

# MAVLink param_id is at most 16 characters.
MAX_NAME_LEN = 16


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``name``, ``unit``, bounds ``lower`` .. ``upper`` (inclusive), ``default``."""

    name: str
    unit: str
    lower: float
    upper: float
    default: float


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


class ParamTable:
    """Ordered parameter store with bounds checks.

    ``set`` returns ``(accepted, stored_value)``: out-of-bounds or non-finite
    values are refused and the stored value stays.
    """

    def __init__(self):
        self.specs = [
            ParamSpec(f"HOV_{ax}_{g.suffix}", g.unit, g.lower, g.upper, DEFAULT_GAINS[ax][g.suffix])
            for ax in AXES
            for g in HOVER_GAINS
        ]
        self._index = {s.name: i for i, s in enumerate(self.specs)}
        self.values = [s.default for s in self.specs]

    def __len__(self) -> int:
        return len(self.specs)

    def index_of(self, name: str) -> int | None:
        """Index of ``name`` or None when unknown."""
        return self._index.get(name)

    def get(self, name: str) -> float:
        """Stored value of ``name``; KeyError when unknown."""
        return self.values[self._index[name]]

    def set(self, name: str, value: float) -> tuple[bool, float]:
        """Try to store ``value`` (float) under ``name``; KeyError when unknown."""
        i = self._index[name]
        spec = self.specs[i]
        # PARAM_SET carries float32: compare against the bounds as float32 too, or the
        # documented bound itself (e.g. float32(0.01) < 0.01) could never be set.
        if not isinstance(value, (int, float)) or not math.isfinite(value) or not (_f32(spec.lower) <= value <= _f32(spec.upper)):
            return False, self.values[i]
        self.values[i] = float(value)
        return True, self.values[i]

    def axis_gains(self, ax: str) -> dict[str, float]:
        """The eight gains of axis ``ax`` (``RLL``, ``PIT``, ``YAW``) by suffix."""
        return {g.suffix: self.get(f"HOV_{ax}_{g.suffix}") for g in HOVER_GAINS}
