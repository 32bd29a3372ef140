"""Identification: plant model types, step-data readers, segmentation and fitting.

Imports nothing else of the project (docs/interfaces.md).
"""

from identification.data import StepData
from identification.exceptions import IdentificationError, LogReadError, ModelError, NotIdentifiableError
from identification.fit import default_structure, fit_axis, model_response
from identification.models import DisturbanceStep, IdentifiedAxis, PlantModel, Structure
from identification.readers import read_log
from identification.segment import find_steps

__all__ = [
    "IdentificationError",
    "LogReadError",
    "ModelError",
    "NotIdentifiableError",
    "IdentifiedAxis",
    "DisturbanceStep",
    "default_structure",
    "PlantModel",
    "Structure",
    "StepData",
    "fit_axis",
    "model_response",
    "read_log",
    "find_steps",
]
