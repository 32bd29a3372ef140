"""Identification: plant model types, step-data readers, segmentation and fitting.

Imports nothing else of the project but ``contract`` (see docs/architecture.md).
"""

from identification.data import StepData
from identification.errors import IdentificationError, LogReadError, ModelError, NotIdentifiableError
from identification.models import IdentifiedAxis, PlantModel, Structure

# The fitting and reading functions pull in scipy.stats and the log readers (seconds of import):
# loaded on first use, so that importing the model types (``mavtune design``) stays cheap.
_LAZY = {"fit_axis": "identification.fit", "model_response": "identification.fit",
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
    "PlantModel",
    "Structure",
    "StepData",
    "fit_axis",
    "model_response",
    "read_log",
    "find_steps",
]
