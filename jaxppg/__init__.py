"""jaxppg: Practical Path Guiding (Müller et al. 2017, with the production improvements) in JAX."""
from .api import load_scene, render
from .errors import JaxppgError, SceneError

__all__ = ["load_scene", "render", "JaxppgError", "SceneError"]
