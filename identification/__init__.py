"""Identification: plant model types, step-data readers, segmentation and fitting.

Imports nothing else of the project but ``contract`` (see docs/architecture.md).
"""

from identification.data import StepData
from identification.errors import IdentificationError, LogReadError, ModelError, NotIdentifiableError
from identification.fit import fit_axis, model_response
from identification.models import IdentifiedAxis, PlantModel, Structure
from identification.readers import read_log
from identification.segment import find_steps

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
