"""Identification: plant model types, step-data readers, segmentation and fitting.

Imports nothing else of the project but ``contract`` (see docs/architecture.md).
"""

from identification.data import StepData
from identification.exceptions import IdentificationError, LogReadError, ModelError, NotIdentifiableError
from identification.box import box_b0_interval
from identification.models import DisturbanceStep, IdentifiedAxis, PlantModel, Structure

# The fitting and reading functions pull in scipy.stats and the log readers (seconds of import):
# loaded on first use, so that importing the model types (``mavtune design``) stays cheap.
_LAZY = {"fit_axis": "identification.fit", "model_response": "identification.fit",
         "default_structure": "identification.fit",
         "read_log": "identification.readers", "find_steps": "identification.segment"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'identification' has no attribute {name!r}")


__all__ = [
    "IdentificationError",
    "LogReadError",
    "ModelError",
    "NotIdentifiableError",
    "IdentifiedAxis",
    "DisturbanceStep",
    "PlantModel",
    "Structure",
    "StepData",
    "box_b0_interval",
    "default_structure",
    "fit_axis",
    "model_response",
    "read_log",
    "find_steps",
]
