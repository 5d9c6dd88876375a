"""Checked plain values of a plugin's parameters (host side): rgb colours and finite floats.

Each raises ``ValueError`` naming the plugin type and the parameter; the scene loader adds
the file, line and element.
"""
import numpy as np


def rgb(type_name, name, value):
    """A Mitsuba spectrum parameter: an (r, g, b) tuple or a float meaning grey."""
    if isinstance(value, bool) or not isinstance(value, (int, float, tuple, list)):
        raise ValueError(f"{type_name}: parameter '{name}' must be an rgb or float value, "
                         f"got {value!r}")
    if isinstance(value, (tuple, list)):
        if len(value) != 3:
            raise ValueError(f"{type_name}: parameter '{name}' must have 3 components")
        colour = tuple(float(c) for c in value)
    else:
        colour = (float(value),) * 3
    if not all(np.isfinite(colour)):
        raise ValueError(f"{type_name}: parameter '{name}' must be finite, got {value!r}")
    return colour


def real(type_name, name, value):
    """A finite float parameter (an int is taken as a float, a bool is not)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{type_name}: parameter '{name}' must be a finite float, got {value!r}")
    return float(value)
