"""The tune options, defined once: name, meaning, generic default; each vehicle honours or refuses them.

:data:`TUNE_OPTIONS` is the one table ``mavtune tune``/``demo`` build their parser from and every
vehicle profile is checked against (``tests/test_vehicle_options.py``): a vehicle either honours an
option the user gave, or refuses it with a one-line reason (:class:`OptionRefused`) naming the
option and the vehicle. A vehicle may have its own *default* for an option (ArduCopter steps
10 deg, the hover rig 5 deg: :attr:`VehicleProfile.tune_defaults`), but a value the user gave is
never replaced by another.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["TuneOption", "TUNE_OPTIONS", "OptionRefused", "option", "GENERIC_DEFAULTS", "PER_AXIS", "axis_options"]


class OptionRefused(ValueError):
    """A tune option the user gave that this vehicle cannot honour (the message names both, and why)."""


@dataclass(frozen=True)
class TuneOption:
    """One tune option.

    Attributes
    ----------
    flag : str
        The command-line flag (``--ms-max``).
    dest : str
        Its key in the options mapping (``ms_max``).
    default : object
        Generic default, used where the vehicle has none of its own (``None``: unset).
    unit : str
        Unit of the value, for messages (``""`` when it has none).
    """

    flag: str
    dest: str
    default: Any
    unit: str = ""


#: Every option of ``mavtune tune`` (and ``demo``) that reaches a vehicle or a session.
TUNE_OPTIONS: tuple[TuneOption, ...] = (
    TuneOption("--axes", "axes", "roll,pitch,yaw"),
    TuneOption("--no-fly", "no_fly", False),
    TuneOption("--land-between", "land_between", False),
    TuneOption("--pilot-on-sticks", "pilot_on_sticks", False),
    TuneOption("--settling", "settling", 3.0, "s"),
    TuneOption("--delta", "delta", 1.0),
    TuneOption("--T", "T", "auto", "s"),
    TuneOption("--method", "method", None),
    TuneOption("--no-robust", "robust", True),
    TuneOption("--amplitude-deg", "amplitude_deg", 5.0, "deg"),
    TuneOption("--disturbance", "disturbance", -2.0),
    TuneOption("--disturbance-test", "disturbance_test", "injection"),
    TuneOption("--envelope-deg", "envelope_deg", 20.0, "deg"),
    TuneOption("--sequential", "sequential", False),
    TuneOption("--force", "force", False),
    TuneOption("--pm-min", "pm_min", 30.0, "deg"),
    TuneOption("--dm-min", "dm_min", None, "s"),
    TuneOption("--gm-min", "gm_min", 2.0),
    TuneOption("--ms-max", "ms_max", 1.4),
    TuneOption("--noise-max", "noise_max", None),
    TuneOption("--max-prediction-error", "max_prediction_error", 0.25),
    TuneOption("--prefer", "prefer", "balanced"),
    TuneOption("--rate", "rate", 100.0, "Hz"),
    TuneOption("--timeout", "timeout", None, "s"),
    TuneOption("--connect-timeout", "connect_timeout", 10.0, "s"),
    TuneOption("--restore-budget", "restore_budget", 40.0, "s"),
    TuneOption("--dry-run", "dry_run", False),
    TuneOption("--yes", "yes", False),
)

_BY_DEST = {o.dest: o for o in TUNE_OPTIONS}

#: dest -> generic default.
GENERIC_DEFAULTS: Mapping[str, Any] = {o.dest: o.default for o in TUNE_OPTIONS}


def option(dest: str) -> TuneOption:
    """The :class:`TuneOption` stored under ``dest``; KeyError naming it otherwise."""
    try:
        return _BY_DEST[dest]
    except KeyError:
        raise KeyError(f"no tune option {dest!r}") from None


#: The bounds that may be given per axis (``--ms-max roll=2.2,pitch=2.5``): ``options[dest + "_axes"]``.
PER_AXIS = ("ms_max", "noise_max")


def axis_options(options: Mapping[str, Any], axis: str) -> dict[str, Any]:
    """``options`` as ``axis`` runs with them: its own ``--ms-max``/``--noise-max`` where given per axis (then given)."""
    out = dict(options)
    given = set(options.get("given", ()))
    for dest in PER_AXIS:
        per = options.get(dest + "_axes") or {}
        if axis in per:
            out[dest] = float(per[axis])
            given.add(dest)
    out["given"] = frozenset(given)
    return out
