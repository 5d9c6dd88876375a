"""jaxppg: Practical Path Guiding (Müller et al. 2017, with the production improvements) in JAX."""
from .api import load_scene, render
from .errors import JaxppgError, SceneError
from .render.result import RenderResult

__all__ = ["load_scene", "render", "RenderResult", "JaxppgError", "SceneError"]
