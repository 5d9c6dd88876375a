"""Rendering a scene with the path tracer: launches of m samples per pixel, timing, stats.

Each launch traces m·P paths (P pixels, m the largest divisor of the spp budget with
m·P ≤ `MAX_PATHS_PER_LAUNCH`) in one compiled call, or, when P alone exceeds that, one
sample for each pixel of one tile (`jaxppg.render.tiles`); the program is compiled once per
scene and configuration, and compile time is measured apart from render time (nothing is
compiled inside the timed loop: each launch's key is folded in the compiled call). The loop
waits for each launch while watching its `interrupt.Stop`.
"""
import time

import jax
import numpy as np

from .. import vecmath
from ..errors import JaxppgError
from . import film as film_ops
from . import interrupt, memory
from . import tiles as tile_ops
from .camera import generate_rays
from .path import PathSettings, trace
from .progress import Progress

MAX_PATHS_PER_LAUNCH = 1 << 18
NEE_MODES = ("never", "always", "kickstart")


def samples_per_launch(num_pixels: int, spp: int | None) -> int:
    """Largest m dividing ``spp`` (any power of two for a time budget) with m·P ≤ the cap
    (1 when P alone exceeds it: the image is then traced in tiles)."""
    cap = max(1, MAX_PATHS_PER_LAUNCH // num_pixels)
    if spp is None:
        return 1 << (cap.bit_length() - 1)
    return max(m for m in range(1, min(cap, spp) + 1) if spp % m == 0)


def path_settings(scene, nee: str) -> PathSettings:
    """The path integrator's settings from the scene's `<integrator>` and the NEE mode."""
    if nee not in ("never", "always"):
        raise JaxppgError(f"nee {nee!r}: the path integrator takes 'never' or 'always' "
                          "('kickstart' belongs to the guided integrator)")
    params = scene.description.integrator.params

    def get(names, default):
        return next((params[n] for n in names if n in params), default)

    # `path` spells them max_depth / rr_depth, the reference's `guided_path` maxDepth / rrDepth
    return PathSettings(max_depth=int(get(("max_depth", "maxDepth"), -1)),
                        rr_depth=int(get(("rr_depth", "rrDepth"), 5)),
                        hide_emitters=bool(get(("hide_emitters",), False)),
                        nee=nee == "always")


def _launch(arrays, settings, width, height, m, tiles, film, root, launch, tile):
    """Launch number ``launch`` on tile ``tile``: m samples for each of its pixels."""
    k_jitter, k_trace = jax.random.split(tile_ops.launch_key(tiles, root, launch, tile))
    pixel = tile_ops.pixel_indices(tiles, tile, m)
    origin, direction = generate_rays(arrays.camera, width, height, pixel,
                                      vecmath.uniform(k_jitter, (2, pixel.shape[0])))
    radiance, tally, _ = trace(arrays, settings, k_trace, origin, direction)
    return (film_ops.accumulate(film, radiance, first_pixel=tile * tiles.size, block=tiles.size),
            tally.rays)


_launch_jit = jax.jit(_launch, static_argnums=(1, 2, 3, 4, 5))


def sample_budget(scene, spp, seconds):
    """The spp to render: ``spp``, or the scene's ``sample_count`` when neither budget is
    given, or None for a time budget of ``seconds`` (both checked by `api.render`)."""
    if seconds is None and spp is None:
        return scene.description.spp
    return spp


def run_stats(scene, integrator, settings, samples, requested_spp, stop_reason, compile_seconds,
              render_seconds, nee, seed, rays):
    """The stats JSON fields common to both integrators (README.md, "Rendering").
    ``samples``: samples per pixel taken ``[P]``; ``requested_spp``: the spp budget (None for
    a time budget); ``stop_reason``: why the render ended early (None when it did not)."""
    return {
        "scene": scene.description.path, "integrator": integrator, "spp": int(samples.min()),
        "spp_requested": requested_spp, "partial": stop_reason is not None,
        "partial_reason": stop_reason,
        "width": scene.width, "height": scene.height, "compile_seconds": compile_seconds,
        "render_seconds": render_seconds, "paths": int(samples.sum(dtype=np.int64)),
        "paths_per_second": float(samples.sum(dtype=np.float64)) / max(render_seconds, 1e-9),
        "device": device_name(), "nee": nee, "seed": seed, "max_depth": settings.max_depth,
        "rr_depth": settings.rr_depth, "rays": rays, "triangles": scene.num_triangles,
        "accel": scene.arrays.accel.method,
    }


def device_name() -> str:
    dev = jax.devices()[0]
    return f"{dev.platform}:{dev.device_kind}"


def render_path(scene, spp=None, seconds=None, nee="always", seed=0, progress=None, stop=None):
    """Render with the ``path`` integrator. Returns ``(image [H, W, 3] float32, stats, film)``.

    Exactly one of ``spp`` (samples per pixel) and ``seconds`` (a time budget) is used;
    with neither, the scene's sampler ``sample_count``. When ``stop`` (an
    `interrupt.Stop`) is set, the render ends with the launches completed so far.
    """
    stop = stop if stop is not None else interrupt.Stop()
    settings = path_settings(scene, nee)
    spp = sample_budget(scene, spp, seconds)
    width, height = scene.width, scene.height
    m = samples_per_launch(width * height, None if seconds is not None else spp)
    tiles = tile_ops.tiles_for(width * height, m, MAX_PATHS_PER_LAUNCH)
    memory.check_fits(scene, memory.path_bytes(width * height, m * tiles.size))
    film = film_ops.empty_film(width * height)
    root = jax.random.key(seed)

    t0 = time.perf_counter()
    compiled = interrupt.in_thread(lambda: _launch_jit.lower(
        scene.arrays, settings, width, height, m, tiles, film, root, np.int32(0), np.int32(0)).compile(), stop)
    compile_seconds = time.perf_counter() - t0

    bar = progress if progress is not None else Progress(spp, seconds)
    t0 = time.perf_counter()
    launches, rays = 0, []
    while not stop:
        sample_batch, tile = divmod(launches, tiles.count)
        if seconds is None and sample_batch * m >= spp:
            break
        if seconds is not None and launches > 0 and time.perf_counter() - t0 >= seconds:
            break
        launched, launch_rays = compiled(scene.arrays, film, root, np.int32(sample_batch), np.int32(tile))
        if not interrupt.wait(launched.samples, stop):
            break
        film = launched
        rays.append(launch_rays)
        launches += 1
        bar.update(launches // tiles.count * m)
    if launches == 0:
        raise interrupt.NothingRendered(stop.reason)
    render_seconds = time.perf_counter() - t0
    bar.close()
    samples = np.asarray(film.samples)
    stats = run_stats(scene, "path", settings, samples, spp, stop.reason, compile_seconds,
                      render_seconds, nee, seed, int(sum(int(r) for r in rays)))
    image = np.asarray(film_ops.to_image(film_ops.mean(film), width, height))
    stats["rejected_samples"] = int(film.rejected)
    return image, stats, film
