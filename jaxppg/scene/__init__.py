"""Mitsuba 3 XML scenes (version 3) → host-side :class:`SceneDescription` (numpy arrays)."""
from .description import (CameraDescription, IntegratorDescription, SceneDescription,
                          load_description)

__all__ = ["load_description", "SceneDescription", "CameraDescription", "IntegratorDescription"]
