"""The Python entry points: ``load_scene`` and ``render``; arguments are checked here, with
messages in Python's terms, before any work starts."""
import math
import numbers
import warnings
from pathlib import Path

from .accel import resolve as resolve_accelerator
from .errors import JaxppgError
from .guiding import parameters
from .guiding.integrator import KICKSTART_SPP, render_ppg
from .render import devices as mesh_ops
from .render.driver import NEE_MODES, render_path
from .render.scene import Scene, build_scene
from .scene import load_description

BUNDLED_SCENES = Path(__file__).resolve().parent.parent / "scenes"
DEFAULT_SCENE = BUNDLED_SCENES / "cornell-box.xml"
INTEGRATORS = ("path", "ppg")


def load_scene(path=None, accel="auto", **defaults) -> Scene:
    """Load a Mitsuba 3 XML scene (the bundled Cornell box when ``path`` is None).

    ``accel``: the ray-query accelerator, ``auto`` (Embree on the CPU backend for scenes of
    more than 512 triangles when the ``embreex`` package is installed, else the JAX BVH),
    ``embree`` or ``bvh``.
    Other keyword arguments override the file's ``<default name=... value=...>``
    parameters, e.g. ``load_scene("box.xml", spp=16, res=64)``.
    """
    try:
        resolve_accelerator(accel)
    except ValueError as e:
        raise JaxppgError(str(e)) from None
    return build_scene(load_description(str(path or DEFAULT_SCENE), **defaults), accel)


def default_integrator(scene: Scene) -> str:
    """``ppg`` for a scene whose ``<integrator>`` is the reference's ``guided_path``, else ``path``."""
    return "ppg" if scene.description.integrator.type == "guided_path" else "path"


SEED_RANGE = (-2 ** 63, 2 ** 63)     # JAX's keys take a 64-bit integer seed


def _is_integer(value):
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def check_render_arguments(scene, spp, seconds, integrator, nee, seed, preset, params, devices=None):
    """Raise a `JaxppgError` naming the first argument of `render` that is unusable."""
    if not isinstance(scene, Scene):
        hint = " (load it with jaxppg.load_scene first)" if isinstance(scene, (str, Path)) else ""
        raise JaxppgError(f"scene={scene!r}: expected a Scene{hint}")
    if spp is not None and seconds is not None:
        raise JaxppgError(f"spp={spp!r}, seconds={seconds!r}: give one budget, not both")
    if spp is not None and not (_is_integer(spp) and spp >= 1):
        raise JaxppgError(f"spp={spp!r}: expected a whole number of samples per pixel, at least 1")
    if seconds is not None and not (isinstance(seconds, numbers.Real) and not isinstance(seconds, bool)
                                    and 0 < seconds < math.inf):
        raise JaxppgError(f"seconds={seconds!r}: expected a positive, finite number of seconds")
    if not (_is_integer(seed) and SEED_RANGE[0] <= seed < SEED_RANGE[1]):
        raise JaxppgError(f"seed={seed!r}: expected an integer in [-2**63, 2**63)")
    if integrator is not None and integrator not in INTEGRATORS:
        raise JaxppgError(f"integrator={integrator!r}: choose one of {', '.join(INTEGRATORS)}")
    if nee is not None and nee not in NEE_MODES:
        raise JaxppgError(f"nee={nee!r}: choose one of {', '.join(NEE_MODES)}")
    if preset is not None and preset not in parameters.PRESETS:
        raise JaxppgError(f"preset={preset!r}: choose one of {', '.join(parameters.PRESETS)}")
    if params is not None and not isinstance(params, dict):
        raise JaxppgError(f"params={params!r}: expected a dict of reference-named parameters")
    mesh_ops.check_devices(devices)


def render(scene: Scene, spp=None, seconds=None, integrator=None, nee=None, seed=0,
           preset=None, params=None, progress=None, stop=None, devices=None):
    """Render ``scene``; returns a `RenderResult`: the image ``[H, W, 3]`` (float32 numpy),
    its per-pixel variance, the stats dict, and for ppg the SD-tree and α.

    ``spp`` samples per pixel, or a time budget in ``seconds``; with neither, the scene's
    sampler ``sample_count``. ``integrator``: ``path`` or ``ppg`` (default: the scene's).
    ``nee``: ``never`` | ``always`` | ``kickstart`` (ppg only); default ``always`` for path,
    ``never`` for ppg (the paper's experiments). For ppg, ``preset`` (``paper`` |
    ``improved``) and ``params`` (reference names, e.g. ``{"sTreeThreshold": 4000}``) on top
    of the scene's ``guided_path`` block. ``progress``: a `Progress` bar, or None for one on
    a terminal. ``stop``: an `interrupt.Stop`; once it is set (e.g. from a signal handler or
    another thread), the render ends with what it has rendered and the stats say
    ``"partial": true`` (`interrupt.NothingRendered` if that is nothing). Non-finite samples
    (set to 0) are reported by a `RuntimeWarning` with their count and share. ``devices``:
    how many local devices (of each process) share the render, default all of them; 1 runs
    the one-device program (README.md, "Several devices and hosts").
    """
    check_render_arguments(scene, spp, seconds, integrator, nee, seed, preset, params, devices)
    integrator = integrator or default_integrator(scene)
    if integrator == "path":
        if preset or params:
            names = ", ".join(list(params or {}) + (["preset"] if preset else []))
            raise JaxppgError(f"{names}: guided-integrator settings need integrator ppg")
        _warn_unreached_lights(scene, nee or "always")
        result = render_path(scene, spp=spp, seconds=seconds, nee=nee or "always",
                             seed=seed, progress=progress, stop=stop, devices=devices)
        return result._replace(stats=_warn_rejected(result.stats))
    xml = scene.description.integrator.params if scene.description.integrator.type == "guided_path" else {}
    settings = parameters.resolve(preset, xml, params)
    nee = nee or str(xml.get("nee", "never"))
    _warn_unreached_lights(scene, nee)
    if spp is None and seconds is None and "budget" in xml:      # the reference's own budget
        kind = str(xml.get("budgetType", "spp"))
        if kind not in ("spp", "seconds"):
            raise JaxppgError(f"budgetType={kind!r}: choose spp or seconds")
        spp, seconds = (int(xml["budget"]), None) if kind == "spp" else (None, float(xml["budget"]))
    result = render_ppg(scene, settings, spp=spp, seconds=seconds, nee=nee, seed=seed,
                        progress=progress, stop=stop, devices=devices)
    return result._replace(stats=_warn_rejected(result.stats))


def _warn_unreached_lights(scene, nee):
    """Warn when the scene's point, spot and directional lights, which only next-event
    estimation reaches (no sampled direction hits a delta light), light nothing (``never``)
    or only the first passes (``kickstart``), as in Mitsuba 3 without emitter sampling."""
    lights = scene.description.delta_lights
    if not lights or nee not in ("never", "kickstart"):
        return
    kinds = ", ".join(sorted({light.kind for light in lights}))
    lit = "light nothing" if nee == "never" else f"light only the first {KICKSTART_SPP} spp"
    warnings.warn(f"the scene's {len(lights)} delta light(s) ({kinds}) are reached only by "
                  f"next-event estimation: with nee={nee!r} they {lit} (use nee='always')",
                  UserWarning, stacklevel=3)


def _warn_rejected(stats):
    """Warn when samples were non-finite (each was set to 0, which biases the image down)."""
    rejected = stats["rejected_samples"]
    if rejected:
        warnings.warn(f"{rejected} non-finite samples ({rejected / max(stats['paths'], 1):.2e} of "
                      f"all {stats['paths']}) were set to 0: the image is biased where they fell",
                      RuntimeWarning, stacklevel=3)
    return stats
