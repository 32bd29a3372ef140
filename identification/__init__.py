"""Identification: plant model types, step-data readers, segmentation and fitting.

Imports nothing else of the project (see DESIGN.md).
"""

from identification.errors import IdentificationError, LogReadError, ModelError, NotIdentifiableError
from identification.models import IdentifiedAxis, PlantModel, Structure

__all__ = [
    "IdentificationError",
    "LogReadError",
    "ModelError",
    "NotIdentifiableError",
    "IdentifiedAxis",
    "PlantModel",
    "Structure",
]
