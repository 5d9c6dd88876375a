"""Rendering a scene with the path tracer: launches of m samples per pixel, timing, stats.

Each launch traces m·P paths (P pixels, m the largest divisor of the spp budget with
m·P ≤ `MAX_PATHS_PER_LAUNCH`) in one compiled call, or, when P alone exceeds that, one
sample for each pixel of one tile (`jaxppg.render.tiles`); the program is compiled once per
scene and configuration, and compile time is measured apart from render time (nothing is
compiled inside the timed loop: each launch's key is folded in the compiled call). The loop
waits for each launch while watching its `interrupt.Stop`. On a mesh of N devices
(`jaxppg.render.devices`) a step runs launches first … first + N − 1, one per device, each
into the device's own film, and the launches left at the end (fewer than N) each run cut
into N pieces of pixels (`tiles.launch_lanes`); the films are merged at the end.
"""
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .. import distributed, vecmath
from ..errors import JaxppgError
from . import film as film_ops
from . import devices as mesh_ops
from . import interrupt, memory
from . import tiles as tile_ops
from .camera import generate_rays
from .path import PathSettings, trace
from .progress import Progress
from .result import RenderResult

MAX_PATHS_PER_LAUNCH = 1 << 18
NEE_MODES = ("never", "always", "kickstart")
UNBOUNDED_LAUNCHES = 2 ** 31 - 1   # the launch count of a time budget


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


def _launch(arrays, settings, width, height, m, tiles, film, root, launch, tile, active=None,
            pieces=1, piece=0):
    """Launch number ``launch`` on tile ``tile``: m samples for each of its pixels, or for
    those of its piece ``piece`` of ``pieces`` (`tiles.launch_lanes`); none where ``active``,
    traced, is False (a device with no launch left)."""
    k_jitter, k_trace = jax.random.split(tile_ops.launch_key(tiles, root, launch, tile))
    lanes = tile_ops.launch_lanes(tiles, tile, m, pieces, piece)
    n = lanes.pixel.shape[0]
    origin, direction = generate_rays(arrays.camera, width, height, lanes.pixel,
                                      vecmath.uniform(k_jitter, (2, n), lanes.ids))
    live = None if active is None else jnp.where(active, n, 0)
    radiance, tally, _ = trace(arrays, settings, k_trace, origin, direction, live=live, ids=lanes.ids)
    count = None if active is None else jnp.where(active, m, 0)
    return (film_ops.accumulate(film, radiance, count, first_pixel=lanes.first_pixel, block=lanes.block),
            tally.rays)


_launch_jit = jax.jit(_launch, static_argnums=(1, 2, 3, 4, 5))


def _device_launches(arrays, films, root_data, first, total, settings, width, height, m, tiles, pieces):
    """On each device of the mesh (index d), into its own film: launch ``first + d`` when it
    is one of the ``total`` launches of the render (``pieces`` 1), or piece d of launch
    ``first`` (``pieces`` = the devices)."""
    d = jax.lax.axis_index(mesh_ops.AXIS)
    launch = first + d if pieces == 1 else first
    film, rays = _launch(arrays, settings, width, height, m, tiles, mesh_ops.local(films),
                         jax.random.wrap_key_data(root_data), launch // tiles.count,
                         launch % tiles.count, launch < total, pieces, d if pieces > 1 else 0)
    return mesh_ops.stacked(film), jax.lax.psum(rays, mesh_ops.AXIS)


def launch_steps(total: int, devices: int, pieces: int):
    """The steps of a render of ``total`` launches on ``devices`` devices: ``(first, split)``
    pairs, a step running launches first … first + N − 1 (one per device), or, while fewer
    launches than devices are left and the launch can be cut (``pieces`` > 1), launch
    ``first`` split over all of them."""
    first = 0
    while first < total:
        split = pieces > 1 and total - first < devices
        yield first, split
        first += 1 if split else devices


class _Launcher:
    """The compiled launch step of a render: one launch on one device, or on a mesh of N
    devices N launches at once (`jaxppg.render.devices`), each into the device's own film;
    when fewer than N of its ``total`` launches are left at the end, one launch cut into N
    pieces (`launch_steps`)."""

    def __init__(self, scene, settings, m, tiles, mesh, root, total):
        self.mesh, self.arrays, self.root, self.pieces = mesh, scene.arrays, root, 1
        film = film_ops.empty_film(scene.width * scene.height)
        example = (scene.arrays, settings, scene.width, scene.height, m, tiles)
        if mesh is None:
            self.film = film
            self.lowered = {False: lambda: _launch_jit.lower(*example, film, root, np.int32(0), np.int32(0))}
            return
        self.arrays = mesh_ops.replicated(mesh, scene.arrays)
        self.root = mesh_ops.replicated(mesh, jax.random.key_data(root))
        self.film = mesh_ops.per_device(mesh, film)
        self.pieces = tile_ops.pieces_for(tiles, mesh.size)
        static = dict(settings=settings, width=scene.width, height=scene.height, m=m, tiles=tiles)

        def step(pieces):
            return jax.jit(mesh_ops.on_mesh(mesh, partial(_device_launches, pieces=pieces, **static),
                                            (mesh_ops.SHARED, mesh_ops.SPLIT, mesh_ops.SHARED, mesh_ops.SHARED,
                                             mesh_ops.SHARED), (mesh_ops.SPLIT, mesh_ops.SHARED)),
                           donate_argnums=(1,))

        arguments = (self.arrays, self.film, self.root, np.int32(0), np.int32(0))
        # the programs the steps use: whole steps while N launches are left, pieces after
        n, cut = mesh.size, self.pieces > 1
        splits = {split for split, used in ((False, total >= n or not cut), (True, cut and total % n > 0))
                  if used}
        self.lowered = {split: partial(lambda pieces: step(pieces).lower(*arguments),
                                       self.pieces if split else 1) for split in splits}
        self.merge = jax.jit(mesh_ops.on_mesh(mesh, lambda f: mesh_ops.merge_films(mesh_ops.local(f)),
                                             (mesh_ops.SPLIT,), mesh_ops.SHARED))

    def compile(self, stop):
        """Compile the steps (and the films' merge) in a worker thread (`interrupt.in_thread`)."""
        def work():
            self.compiled = {split: lowered().compile() for split, lowered in self.lowered.items()}
            if self.mesh is not None:
                self.merged = self.merge.lower(self.film).compile()
        interrupt.in_thread(work, stop)

    def steps(self, total):
        """The render's `launch_steps`."""
        return launch_steps(total, mesh_ops.size(self.mesh), self.pieces)

    def __call__(self, film, first, total, tiles, split):
        """Launches ``first`` … ``first + N − 1`` of the ``total``, or launch ``first`` in
        pieces (``split``): ``(film, rays)``."""
        if self.mesh is None:
            sample_batch, tile = divmod(first, tiles.count)
            return self.compiled[False](self.arrays, film, self.root, np.int32(sample_batch), np.int32(tile))
        return self.compiled[split](self.arrays, film, self.root, np.int32(first), np.int32(total))

    def result(self, film) -> film_ops.Film:
        """The render's film (the devices' films merged)."""
        return film if self.mesh is None else self.merged(film)


def sample_budget(scene, spp, seconds):
    """The spp to render: ``spp``, or the scene's ``sample_count`` when neither budget is
    given, or None for a time budget of ``seconds`` (both checked by `api.render`)."""
    if seconds is None and spp is None:
        return scene.description.spp
    return spp


def run_stats(scene, integrator, settings, samples, requested_spp, stop_reason, compile_seconds,
              render_seconds, nee, seed, rays, mesh=None):
    """The stats JSON fields common to both integrators (README.md, "Rendering").
    ``samples``: samples per pixel taken ``[P]``; ``requested_spp``: the spp budget (None for
    a time budget); ``stop_reason``: why the render ended early (None when it did not);
    ``mesh``: the devices it ran on (`jaxppg.render.devices`; None: one)."""
    return {
        "scene": scene.description.path, "integrator": integrator, "spp": int(samples.min()),
        "spp_requested": requested_spp, "partial": stop_reason is not None,
        "partial_reason": stop_reason,
        "width": scene.width, "height": scene.height, "compile_seconds": compile_seconds,
        "render_seconds": render_seconds, "paths": int(samples.sum(dtype=np.int64)),
        "paths_per_second": float(samples.sum(dtype=np.float64)) / max(render_seconds, 1e-9),
        "device": device_name(), "nee": nee, "seed": seed, "max_depth": settings.max_depth,
        "rr_depth": settings.rr_depth, "rays": rays, "triangles": scene.num_triangles,
        "accel": scene.arrays.accel.method, "devices": mesh_ops.size(mesh),
        "processes": jax.process_count(),
    }


def device_name() -> str:
    dev = jax.devices()[0]
    return f"{dev.platform}:{dev.device_kind}"


def render_path(scene, spp=None, seconds=None, nee="always", seed=0, progress=None, stop=None,
                devices=None) -> RenderResult:
    """Render with the ``path`` integrator (a `RenderResult` without tree and α).

    Exactly one of ``spp`` (samples per pixel) and ``seconds`` (a time budget) is used;
    with neither, the scene's sampler ``sample_count``. When ``stop`` (an
    `interrupt.Stop`) is set, the render ends with the launches completed so far.
    ``devices``: local devices per process (default: all; `jaxppg.render.devices`); the
    image traces the same paths on any number of them.
    """
    film, stats = path_film(scene, spp, seconds, nee, seed, progress, stop, devices)
    film = film_ops.Film(*map(mesh_ops.fetch, film))
    as_image = lambda pixels: np.asarray(film_ops.to_image(pixels, scene.width, scene.height))
    return RenderResult(as_image(film.mean), as_image(film_ops.variance_of_mean(film)), stats)


def path_film(scene, spp=None, seconds=None, nee="always", seed=0, progress=None, stop=None,
              devices=None):
    """`render_path`'s film (per-pixel sample counts and moments, `jaxppg.render.film`) and
    stats."""
    stop = stop if stop is not None else interrupt.Stop()
    settings = path_settings(scene, nee)
    spp = sample_budget(scene, spp, seconds)
    width, height = scene.width, scene.height
    m = samples_per_launch(width * height, None if seconds is not None else spp)
    tiles = tile_ops.tiles_for(width * height, m, MAX_PATHS_PER_LAUNCH)
    memory.check_fits(scene, memory.path_bytes(width * height, m * tiles.size))
    mesh = mesh_ops.mesh(devices)
    # the launches of an spp budget (m divides it); a time budget launches until it is spent
    total = UNBOUNDED_LAUNCHES if seconds is not None else spp // m * tiles.count
    launcher = _Launcher(scene, settings, m, tiles, mesh, jax.random.key(seed), total)
    film = launcher.film

    t0 = time.perf_counter()
    launcher.compile(stop)
    compile_seconds = time.perf_counter() - t0

    bar = progress if progress is not None else Progress(spp, seconds)
    t0 = time.perf_counter()
    launches, rays, cut = 0, [], None
    for first, split in launcher.steps(total):
        if distributed.agree(bool(stop)):
            cut = distributed.stop_reason(stop)
            break
        if distributed.agree(seconds is not None and first > 0 and time.perf_counter() - t0 >= seconds):
            break
        launched, launch_rays = launcher(film, first, total, tiles, split)
        if not interrupt.wait(launched.samples, distributed.own_stop(stop)):
            cut = stop.reason
            break
        film = launched
        rays.append(launch_rays)
        launches = min(first + (1 if split else mesh_ops.size(mesh)), total)
        bar.update(launches // tiles.count * m)
    if launches == 0:
        raise interrupt.NothingRendered(cut)
    film = launcher.result(film)
    jax.block_until_ready(film)
    render_seconds = time.perf_counter() - t0
    bar.close()
    samples = mesh_ops.fetch(film.samples)
    stats = run_stats(scene, "path", settings, samples, spp, cut, compile_seconds,
                      render_seconds, nee, seed, int(sum(int(mesh_ops.fetch(r)) for r in rays)), mesh)
    stats["rejected_samples"] = int(mesh_ops.fetch(film.rejected))
    return film, stats
