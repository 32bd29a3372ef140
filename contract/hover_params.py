"""The hover rig's gain parameters: the one table of names, units and bounds.

Per axis ``<AX>`` in ``RLL, PIT, YAW`` the controller of the paper's eq. (16)-(17)
with the derivative filter of eq. (38) has eight parameters ``HOV_<AX>_<SUFFIX>``.
The simulator refuses a ``PARAM_SET`` outside these bounds (inclusive, compared
as float32); the assistant checks a design against the same table before pushing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

from contract.axes import AXES, check_axis


@dataclass(frozen=True)
class HoverGainSpec:
    """One gain of the hover controller.

    Attributes
    ----------
    suffix : str
        Parameter name suffix (``KP`` in ``HOV_RLL_KP``).
    field : str
        The controller field it sets (``tuning.PID2DOF`` attribute: ``Kp``...).
    unit : str
        Unit of the value (``V/rad``, ``s`` or ``-``).
    lower, upper : float
        Inclusive bounds the vehicle accepts.
    """

    suffix: str
    field: str
    unit: str
    lower: float
    upper: float


# In parameter index order (the simulator's PARAM_VALUE indices follow it).
HOVER_GAINS: tuple[HoverGainSpec, ...] = (
    HoverGainSpec("KP", "Kp", "V/rad", 0.0, 2000.0),
    HoverGainSpec("TI", "Ti", "s", 0.01, 1000.0),
    HoverGainSpec("TD", "Td", "s", 0.0, 10.0),
    HoverGainSpec("BETA", "beta", "-", 0.0, 5.0),
    HoverGainSpec("GAMMA", "gamma", "-", 0.0, 5.0),
    HoverGainSpec("N", "N", "-", 0.001, 10.0),
    HoverGainSpec("ALPHA", "alpha", "s", 0.0, 5.0),
    HoverGainSpec("TAU", "tau", "s", 0.0, 5.0),
)
HOVER_AXIS_PREFIX: dict[str, str] = {"roll": "RLL", "pitch": "PIT", "yaw": "YAW"}
_SPEC_OF_SUFFIX = {s.suffix: s for s in HOVER_GAINS}


def hover_param_name(axis: str, suffix: str) -> str:
    """``HOV_<AX>_<SUFFIX>`` of ``axis`` (``roll``...) and ``suffix`` (``KP``...)."""
    if suffix not in _SPEC_OF_SUFFIX:
        raise ValueError(f"suffix must be one of {', '.join(_SPEC_OF_SUFFIX)}, got {suffix!r}")
    return f"HOV_{HOVER_AXIS_PREFIX[check_axis(axis)]}_{suffix}"


def hover_param_names(axes: Iterable[str] = AXES) -> list[str]:
    """Every ``HOV_<AX>_*`` name of ``axes``, axis by axis in index order."""
    return [hover_param_name(a, s.suffix) for a in axes for s in HOVER_GAINS]


def hover_spec(name: str) -> HoverGainSpec | None:
    """The spec of parameter ``name`` (``HOV_RLL_KP``...), or None if it is not a hover gain."""
    parts = name.split("_")
    if len(parts) != 3 or parts[0] != "HOV" or parts[1] not in HOVER_AXIS_PREFIX.values():
        return None
    return _SPEC_OF_SUFFIX.get(parts[2])
