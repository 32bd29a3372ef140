"""Exceptions of the identification package (all subclass builtins)."""

__all__ = ["IdentificationError", "ModelError", "LogReadError", "NotIdentifiableError"]


class IdentificationError(ValueError):
    """Base class: the data or the request cannot give a model."""


class ModelError(IdentificationError):
    """A plant model's coefficients are invalid (the message names the argument)."""


class LogReadError(IdentificationError):
    """A log file is missing, truncated, of the wrong format or lacks the needed fields."""


class NotIdentifiableError(IdentificationError):
    """The data do not determine the model (no excitation, too short, saturated...)."""
