"""Exceptions of the tuning package (all subclass ``ValueError``, so the CLI prints one line)."""

import math

__all__ = ["TuningError", "SpecError", "InfeasibleError", "LmiSolveError", "NoFeasibleTError", "positive_number"]


class TuningError(ValueError):
    """Base class: the request cannot give a controller or an index."""


class SpecError(TuningError):
    """A specification (reference model, T, margins, gains) is invalid; the message names the argument."""


class InfeasibleError(TuningError):
    """The LMI of Theorem 1 is infeasible for this controller and delta (no robustness certificate)."""


class LmiSolveError(TuningError):
    """The semidefinite solver failed or returned an unverified solution."""


class NoFeasibleTError(TuningError):
    """No filter parameter T in the searched range meets the robustness constraints."""


def positive_number(name: str, value, requirement: str | None = None) -> float:
    """``value`` as a finite float > 0, else :class:`SpecError` naming ``name``.

    ``requirement`` is the out-of-range message (default ``"<name> must be > 0"``).
    """
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise SpecError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(out) or out <= 0.0:
        raise SpecError(f"{requirement or f'{name} must be > 0'}, got {out!r}")
    return out
