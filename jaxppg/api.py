"""The Python entry points: ``load_scene`` and ``render``."""
from pathlib import Path

from .errors import JaxppgError
from .guiding import parameters
from .guiding.integrator import render_ppg
from .render.driver import render_path
from .render.scene import Scene, build_scene
from .scene import load_description

BUNDLED_SCENES = Path(__file__).resolve().parent.parent / "scenes"
DEFAULT_SCENE = BUNDLED_SCENES / "cornell-box.xml"
INTEGRATORS = ("path", "ppg")


def load_scene(path=None, **defaults) -> Scene:
    """Load a Mitsuba 3 XML scene (the bundled Cornell box when ``path`` is None).

    Keyword arguments override the file's ``<default name=... value=...>`` parameters,
    e.g. ``load_scene("box.xml", spp=16, res=64)``.
    """
    return build_scene(load_description(str(path or DEFAULT_SCENE), **defaults))


def default_integrator(scene: Scene) -> str:
    """``ppg`` for a scene whose ``<integrator>`` is the reference's ``guided_path``, else ``path``."""
    return "ppg" if scene.description.integrator.type == "guided_path" else "path"


def render(scene: Scene, spp=None, seconds=None, integrator=None, nee=None, seed=0,
           preset=None, params=None, progress=None):
    """Render ``scene``; returns ``(image [H, W, 3] float32 numpy array, stats dict)``.

    ``spp`` samples per pixel, or a time budget in ``seconds``; with neither, the scene's
    sampler ``sample_count``. ``integrator``: ``path`` or ``ppg`` (default: the scene's).
    ``nee``: ``never`` | ``always`` | ``kickstart`` (ppg only); default ``always`` for path,
    ``never`` for ppg (the paper's experiments). For ppg, ``preset`` (``paper`` |
    ``improved``) and ``params`` (reference names, e.g. ``{"sTreeThreshold": 4000}``) on top
    of the scene's ``guided_path`` block. ``progress``: a `Progress` bar, or None for one on
    a terminal.
    """
    integrator = integrator or default_integrator(scene)
    if integrator not in INTEGRATORS:
        raise JaxppgError(f"integrator '{integrator}': choose one of {', '.join(INTEGRATORS)}")
    if integrator == "path":
        if preset or params:
            names = ", ".join(list(params or {}) + (["preset"] if preset else []))
            raise JaxppgError(f"{names}: guided-integrator settings need integrator ppg")
        image, stats, _ = render_path(scene, spp=spp, seconds=seconds, nee=nee or "always",
                                      seed=seed, progress=progress)
        return image, stats
    xml = scene.description.integrator.params if scene.description.integrator.type == "guided_path" else {}
    settings = parameters.resolve(preset, xml, params)
    nee = nee or str(xml.get("nee", "never"))
    if spp is None and seconds is None and "budget" in xml:      # the reference's own budget
        kind = str(xml.get("budgetType", "spp"))
        if kind not in ("spp", "seconds"):
            raise JaxppgError(f"budgetType={kind!r}: choose spp or seconds")
        spp, seconds = (int(xml["budget"]), None) if kind == "spp" else (None, float(xml["budget"]))
    result = render_ppg(scene, settings, spp=spp, seconds=seconds, nee=nee, seed=seed,
                        progress=progress)
    return result.image, result.stats
