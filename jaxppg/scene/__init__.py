"""Mitsuba 3 XML scenes (with their includes) → host-side :class:`SceneDescription` (numpy
arrays)."""
from .description import (CameraDescription, DeltaLightDescription, IntegratorDescription,
                          SceneDescription, load_description)

__all__ = ["load_description", "SceneDescription", "CameraDescription", "IntegratorDescription",
           "DeltaLightDescription"]
