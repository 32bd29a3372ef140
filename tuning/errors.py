"""Exceptions of the tuning package (all subclass ``ValueError``, so the CLI prints one line)."""

__all__ = ["TuningError", "SpecError", "InfeasibleError", "LmiSolveError", "NoFeasibleTError"]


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
