"""The guided path tracer (`ppg`): iterative learning of the SD-tree and α (docs/algorithm.md §8;
sampling §6, α §7, combination §9, NEE modes §10).

Per iteration k: refine the SD-tree (split rule and D-tree rebuild), render 2^k passes of
`sppPerPass` samples per pixel, then build (the building trees become the sampling trees).
Passes are traced several at a time, as one compacted wavefront per compiled call
(`render_passes`): in a learning iteration up to `MAX_LEARNING_PATHS` paths, whose vertex
records are splatted into the building trees and train α after the batch; the final
iteration learns nothing and traces up to `MAX_PATHS_PER_LAUNCH` paths without records. A
pass of more pixels than that is traced in tiles (`jaxppg.render.tiles`), one call each.
Iteration 0 samples the BSDF alone. The final image combines the latest iterations' images
(`combine`; the four it can weight are kept), with each iteration's variance estimate and
weight in the stats. Compilation (of both pass functions, refine, build, the iteration's
estimates and the combination) is timed apart from rendering; nothing else is compiled
inside the timed loop. A render stopped early (`interrupt.Stop`) keeps what it has
(docs/algorithm.md §9.4).

NEE: `never`, `always`, or `kickstart` (on for the first 128 spp; records made while it is on
get statistical weight ½).

Several devices (`jaxppg.render.devices`): a step's passes are split over the devices
(`split_passes`: each device traces them all on its piece of the pixels where the device
count divides the tiles, else its share of the passes), every device traces with the same, replicated tree and α, and the records
of all devices train them as one batch (`_train_on_devices`). The D-tree statistics are
reduced (``sum``: a psum of the building sums and weights, a fixed 16 B per D-tree node and
pool, 8 MB at the default capacity) rather than gathered (``gather``: 14 words per record
slot, K·lanes slots per device, 117 MB per device at a full learning call of 2^17 lanes and
K = 16, most of them empty, since fixed shapes cannot be compacted before the collective);
the reduction's volume does not grow with the paths or the devices, and the splat work is
split instead of repeated on every device. Measured (`benchmarks/scaling.py`, 4 forced host
devices of a 2-core CPU, a full learning call of 2^17 lanes per device): 2.6 s for ``sum``
(the psum and α's gather) against 8.6 s for ``gather``. α's training takes a step per few
records of a leaf, in record order, so it cannot be summed: its 6-word samples are gathered
(only when α is learned). The films are merged per iteration, so the variance estimates and
weights of the combination come from the whole image.
"""
import collections
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import distributed, vecmath
from ..errors import JaxppgError
from ..render import devices as mesh_ops
from ..render import film as film_ops
from ..render import interrupt, memory
from ..render import tiles as tile_ops
from ..render.camera import generate_rays
from ..render.driver import MAX_PATHS_PER_LAUNCH, path_settings, run_stats, sample_budget
from ..render.path import PathSettings, trace
from ..render.progress import Progress
from . import alpha, combine, refine, schedule, sdtree, splat
from .mixture import make_guide
from .parameters import REFERENCE_NAMES, GuidingParameters
from .records import training_data

KICKSTART_SPP = 128
# Paths traced per call of a learning iteration: its passes then share one α update (a few
# spp at the bundled scenes' size); the final iteration's batches are `MAX_PATHS_PER_LAUNCH`.
MAX_LEARNING_PATHS = 1 << 17
UNBOUNDED_RECORDED_VERTICES = 16
REDUCTIONS = ("sum", "gather")   # how a mesh's devices pool their records (`_train_on_devices`)


class GuidedRender(NamedTuple):
    image: np.ndarray      # [H, W, 3] combined image
    variance: np.ndarray   # [H, W, 3] its estimated variance per pixel and channel
    stats: dict
    tree: sdtree.SDTree    # the SD-tree after the last build


def selection_probabilities(tree, params: GuidingParameters):
    """α per spatial node: sigmoid(θ), or the fixed `bsdfSamplingFraction` when not learned."""
    theta = tree.payload.theta
    if params.bsdf_sampling_fraction_loss == "none":
        return jnp.full(theta.shape, params.bsdf_sampling_fraction, jnp.float32)
    return alpha.selection_probability(theta)


def _splat(tree, data, key, params: GuidingParameters):
    """The records' weight and energy splatted into the building trees: ``(tree, rejected)``."""
    return splat.record(tree, data.position, data.direction, data.irradiance, data.weight, key,
                        params.spatial_filter, params.directional_filter, data.selection.leaf)


def _train_alpha(tree, selection, built, params: GuidingParameters):
    """α trained on the selection samples (none before the tree is built)."""
    if params.bsdf_sampling_fraction_loss == "none":
        return tree
    selection = selection._replace(weight=jnp.where(built, selection.weight, 0.0))
    return sdtree.with_payload(tree, alpha.train(tree.payload, selection, params.bsdf_sampling_fraction_loss))


def _train(tree, data, key, built, params: GuidingParameters):
    tree, rejected = _splat(tree, data, key, params)
    return _train_alpha(tree, data.selection, built, params), rejected


def _train_on_devices(tree, data, key, built, params: GuidingParameters, reduction: str):
    """Inside `shard_map`: every device's records train the (replicated) tree as one batch.

    ``sum``: each device splats its own records into zeroed building sums and weights, which
    are then summed over the devices (``psum``: splatting only adds, so this is the batch's
    splat); ``gather``: the records themselves are gathered and every device splats all of
    them. α's training is sequential (a step per few records of a leaf, in record order):
    its samples are gathered in device order and trained on every device, and device 0's
    result is kept everywhere (so the replicas stay equal where scatter-adds are not
    deterministic). Returns ``(tree, rejected records of all devices)``."""
    if reduction == "gather":
        everything = mesh_ops.gather_lanes(data)
        tree, rejected = _splat(tree, everything, mesh_ops.first_device(key), params)
    else:
        building, weight = tree.building, tree.build_weight
        own = tree._replace(building=building._replace(sums=jnp.zeros_like(building.sums)),
                            build_weight=jnp.zeros_like(weight))
        own, rejected = _splat(own, data, key, params)
        tree = tree._replace(
            building=building._replace(sums=building.sums + jax.lax.psum(own.building.sums, mesh_ops.AXIS)),
            build_weight=weight + jax.lax.psum(own.build_weight, mesh_ops.AXIS))
        rejected = jax.lax.psum(rejected, mesh_ops.AXIS)
    if params.bsdf_sampling_fraction_loss == "none":
        return tree, rejected
    tree = _train_alpha(tree, mesh_ops.gather_lanes(data.selection), built, params)
    return sdtree.with_payload(tree, mesh_ops.first_device(tree.payload)), rejected


def _trace_guided(arrays, settings: PathSettings, params: GuidingParameters, width, height, spp,
                  tree, key, built, nee_on, live=None, tables=None, lanes=None):
    """``spp`` guided samples for each pixel of ``lanes`` (a `tiles.Lanes`; default: the
    whole image), the first ``live`` paths of them when given: ``(radiance [3, spp·B],
    Tally, records)``; ``tables``: the tree's `sdtree.sampling_tables` (computed here when
    not given)."""
    if lanes is None:
        lanes = tile_ops.launch_lanes(tile_ops.Tiles(width * height, width * height), 0, spp)
    k_jitter, k_trace = jax.random.split(key)
    origin, direction = generate_rays(arrays.camera, width, height, lanes.pixel,
                                      vecmath.uniform(k_jitter, (2, lanes.pixel.shape[0]), lanes.ids))
    guide = make_guide(tree, selection_probabilities(tree, params), built, nee_on, tables)
    return trace(arrays, settings, k_trace, origin, direction, guide, live, lanes.ids)


def _passes(arrays, settings: PathSettings, params: GuidingParameters, width, height, passes, tiles,
            tree, tables, film, root, first_pass, count, tile, built, nee_on, record_weight, train=_train,
            pieces=1, piece=0):
    """The first ``count`` (≤ ``passes``, traced) passes of a batch on tile ``tile`` of
    ``tiles`` (or on its piece ``piece`` of ``pieces``: `tiles.launch_lanes`), sppPerPass
    paths per pixel each, traced with the guide as one compacted wavefront, with the key
    `tiles.launch_key`(root, first_pass, tile) (first_pass: the number of passes done
    before). ``tables``: the tree's `sdtree.sampling_tables` (the sampling trees change only
    in refine and build, so an iteration computes them once for all its calls). In a
    learning iteration (``settings.record_vertices > 0``) their vertex records train the
    tree (``train``: `_train`, or on a mesh `_train_on_devices`; the pieces of a batch splat
    with keys of their own). Returns the tree, the film, the batch's `Tally` and the number
    of records rejected."""
    m = params.spp_per_pass
    k_trace, k_splat = jax.random.split(tile_ops.launch_key(tiles, root, first_pass, tile))
    if pieces > 1:
        k_splat = jax.random.fold_in(k_splat, piece)
    lanes = tile_ops.launch_lanes(tiles, tile, passes * m, pieces, piece)
    radiance, tally, rec = _trace_guided(arrays, settings, params, width, height, passes * m, tree,
                                         k_trace, built, nee_on, live=count * m * lanes.block,
                                         tables=tables, lanes=lanes)
    rejected = jnp.int32(0)
    if rec is not None:
        tree, rejected = train(tree, training_data(rec, record_weight), k_splat, built, params)
    film = film_ops.accumulate(film, radiance, count * m, first_pixel=lanes.first_pixel, block=lanes.block)
    return tree, film, tally, rejected


# ``tree`` is donated (its buffers become the returned tree's: without that, XLA copies
# every array of it, ~50 MB at the default capacities, on every call)
render_passes = jax.jit(_passes, static_argnums=(1, 2, 3, 4, 5, 6), donate_argnames=("tree",))


def _device_passes(arrays, tree, tables, films, root_data, first_pass, count, tile, built, nee_on,
                   record_weight, reduction, pieces, **static):
    """`_passes` on each device of a mesh, into its own film: device d traces ``count[d]``
    passes from ``first_pass[d]`` (``pieces`` 1), or piece d of them (``pieces`` = the
    devices); the records of all devices train the replicated tree together
    (`_train_on_devices` with ``reduction``); the tallies are summed."""
    piece = jax.lax.axis_index(mesh_ops.AXIS) if pieces > 1 else 0
    tree, film, tally, rejected = _passes(
        arrays, static["settings"], static["params"], static["width"], static["height"],
        static["passes"], static["tiles"], tree, tables, mesh_ops.local(films),
        jax.random.wrap_key_data(root_data), first_pass[0], count[0], tile, built, nee_on,
        record_weight, train=partial(_train_on_devices, reduction=reduction), pieces=pieces, piece=piece)
    tally = jax.tree.map(lambda a: jax.lax.psum(a, mesh_ops.AXIS), tally)
    return tree, mesh_ops.stacked(film), tally, rejected


def _devices_passes_jit(mesh, reduction, pieces, settings, params, width, height, passes, tiles):
    """`_device_passes` on ``mesh``, jitted (tree and films donated)."""
    shared, split = mesh_ops.SHARED, mesh_ops.SPLIT
    fn = partial(_device_passes, reduction=reduction, pieces=pieces, settings=settings, params=params,
                 width=width, height=height, passes=passes, tiles=tiles)
    return jax.jit(mesh_ops.on_mesh(mesh, fn, (shared, shared, shared, split, shared, split, split) + (shared,) * 4,
                                    (shared, split, shared, shared)), donate_argnums=(1, 3))


def split_passes(step: int, devices: int, pieces: int):
    """A step of ``step`` passes over the devices: ``(first [N], count [N])``. Cut into
    pieces (``pieces`` = N), every device traces all of them on its piece of the pixels;
    else device d takes ⌈step / N⌉ consecutive passes from d·⌈step / N⌉ on (the last ones
    fewer or none)."""
    if pieces > 1:
        return np.zeros(devices, np.int32), np.full(devices, step, np.int32)
    share = -(-step // devices)
    first = np.arange(devices, dtype=np.int32) * share
    return first, np.clip(step - first, 0, share).astype(np.int32)


def _batch_size(num_pixels, spp_per_pass, max_paths, planned=None):
    """Passes traced per call: as many as fit ``max_paths`` paths, and no more than
    ``planned`` (the passes of the iterations that use this batch size) when known."""
    cap = max(1, max_paths // (num_pixels * spp_per_pass))
    return cap if planned is None else max(1, min(cap, planned))


class _Estimate(NamedTuple):
    """An iteration's estimates for the combination (`_iteration_estimates`)."""
    image: jnp.ndarray       # [3, P]
    variance: jnp.ndarray    # [3, P] variance of the image
    samples: jnp.ndarray     # [P] samples per pixel
    sigma2: jnp.ndarray      # [] σ², `combine.iteration_variance`


def _iteration_estimates(film):
    """An iteration's `_Estimate`: pixel estimates, their variance (sample variance / N),
    the samples per pixel and its variance estimate σ² (`combine.iteration_variance`)."""
    return _Estimate(film_ops.mean(film), film_ops.sample_variance(film) / jnp.maximum(film.samples, 1),
                     film.samples, combine.iteration_variance(film))


def _tree_size(tree):
    """Spatial leaves and sampling D-tree nodes in use."""
    return jnp.sum(sdtree.is_leaf(tree)), tree.sampling.count


def _recorded_weight(tree):
    """Statistical weight recorded into the building trees (Σ over the spatial leaves)."""
    return jnp.sum(jnp.where(sdtree.is_leaf(tree), tree.build_weight, 0.0))


class _Compiled:
    """A render's compiled functions, each compiled when first needed (ahead of time, for
    the example arguments' shapes) and the seconds spent compiling kept apart from render
    time: `render_passes` for the learning and for the final iteration, refine and build,
    the sampling tables, an iteration's estimates, the tree's size and the combination of n
    iterations. Compilation runs in a worker thread (`interrupt.in_thread`); before the
    render starts, a `Stop` ends it with `interrupt.NothingRendered`.

    On a ``mesh`` (`jaxppg.render.devices`) the passes run on every device at once
    (`_device_passes`, the tree's statistics reduced by ``reduction``), each device with a
    film of its own (merged by `merged` for the iteration's estimates); the tree and the
    other arguments are replicated."""

    def __init__(self, scene, settings, params, tree, film, root, learning_size, final_size, tiles,
                 mesh=None, reduction="sum"):
        self.scene, self.settings, self.params = scene, settings, params
        self.mesh, self.reduction = mesh, reduction
        self.arrays, self.root = scene.arrays, root
        # a mesh's devices trace the pieces of every batch when they divide its tiles
        self.pieces = 1 if mesh is None else min(tile_ops.pieces_for(t, mesh.size) for t in tiles.values())
        if mesh is not None:
            self.arrays = mesh_ops.replicated(mesh, scene.arrays)
            self.root = mesh_ops.replicated(mesh, jax.random.key_data(root))
            tree, film = mesh_ops.replicated(mesh, (tree, film))
        self.example = (tree, film)
        self.size = {True: learning_size, False: final_size}
        self.tiles = tiles
        self.seconds = 0.0
        self._stop = None
        self._functions = {}

    def place(self, tree):
        """The tree where the passes read it (replicated on a mesh)."""
        return tree if self.mesh is None else mesh_ops.replicated(self.mesh, tree)

    def empty_film(self):
        """An empty film (one per device on a mesh)."""
        film = film_ops.empty_film(self.scene.width * self.scene.height)
        return film if self.mesh is None else mesh_ops.per_device(self.mesh, film)

    def _ahead(self, name, lowered):
        """The executable of ``lowered()`` (a `jax.stages.Lowered`), compiled once per ``name``."""
        if name not in self._functions:
            self._functions[name] = self._timed(lambda: lowered().compile())
        return self._functions[name]

    def _timed(self, work):
        t0 = time.perf_counter()
        result = interrupt.in_thread(work, self._stop)
        self.seconds += time.perf_counter() - t0
        return result

    def before_rendering(self, learning: bool, iterations, stop):
        """Compile what the render calls, before its clock starts: compiling while the device
        works would hide that work from the clock (compile time is subtracted). The
        combination is compiled here when the number of ``iterations`` it combines is known."""
        self._stop = stop
        self.refinement()
        if learning:
            self.passes(learning=True)
        self.passes(learning=False)
        self.tables()
        self.estimates()
        self.tree_size()
        self.recorded_weight()
        if self.mesh is not None:
            self.merged()
        if iterations is not None:
            self.combination(iterations, self.params.sample_combination)
        self._stop = None

    def refinement(self):
        """Compile refine and build (jitted, cached by JAX) on a refinement of the empty tree."""
        params = self.params
        self._timed(lambda: jax.block_until_ready(refine.build(refine.refine(
            self.example[0], 0, params.spp_per_pass, params.s_tree_threshold, params.d_tree_threshold)[0])))

    def passes(self, learning: bool):
        """`render_passes` of a learning (vertex records kept) or the final iteration (on a
        mesh: `_device_passes`)."""
        settings = self.settings if learning else self.settings._replace(record_vertices=0)
        scene, (tree, film) = self.scene, self.example
        static = (settings, self.params, scene.width, scene.height, self.size[learning] * self.pieces,
                  self.tiles[learning])
        tables = mesh_ops.shapes_like(jax.eval_shape(sdtree.sampling_tables, tree), tree)
        flags = (np.bool_(False), np.bool_(False), np.float32(1.0))
        if self.mesh is None:
            return self._ahead(("passes", learning), lambda: render_passes.lower(
                scene.arrays, *static, tree, tables, film, self.root,
                np.int32(0), np.int32(1), np.int32(0), *flags))
        first, count = (mesh_ops.split_array(self.mesh, a) for a in split_passes(1, self.mesh.size, self.pieces))
        return self._ahead(("passes", learning), lambda: _devices_passes_jit(
            self.mesh, self.reduction, self.pieces, *static).lower(
                self.arrays, tree, tables, self.empty_film(), self.root, first, count, np.int32(0), *flags))

    def run_passes(self, learning, tree, tables, film, done_passes, step, tile, built, nee_on, record_weight):
        """``step`` passes from ``done_passes`` on, on tile ``tile``: on one device, or
        split over the mesh's devices (`split_passes`): ``(tree, film, tally, rejected)``."""
        flags = (built, np.bool_(nee_on), np.float32(record_weight))
        if self.mesh is None:
            return self.passes(learning)(self.arrays, tree, tables, film, self.root, np.int32(done_passes),
                                         np.int32(step), np.int32(tile), *flags)
        first, count = split_passes(step, self.mesh.size, self.pieces)
        first, count = (mesh_ops.split_array(self.mesh, a) for a in (first + done_passes, count))
        return self.passes(learning)(self.arrays, tree, tables, film, self.root, first, count,
                                     np.int32(tile), *flags)

    def merged(self):
        """The devices' films merged (`jaxppg.render.devices.merge_films`)."""
        merge = mesh_ops.on_mesh(self.mesh, lambda f: mesh_ops.merge_films(mesh_ops.local(f)),
                                 (mesh_ops.SPLIT,), mesh_ops.SHARED)
        return self._ahead("merged", lambda: jax.jit(merge).lower(self.empty_film()))

    def iteration_film(self, film):
        """The iteration's whole film (the devices' films merged on a mesh)."""
        return film if self.mesh is None else self.merged()(film)

    def tables(self):
        """`sdtree.sampling_tables` of the tree."""
        return self._ahead("tables", lambda: sdtree.sampling_tables.lower(self.example[0]))

    def estimates(self):
        return self._ahead("estimates", lambda: jax.jit(_iteration_estimates).lower(self.example[1]))

    def tree_size(self):
        return self._ahead("tree size", lambda: jax.jit(_tree_size).lower(self.example[0]))

    def recorded_weight(self):
        return self._ahead("recorded weight", lambda: jax.jit(_recorded_weight).lower(self.example[0]))

    def combination(self, n, mode):
        """`combine.combine` of n iterations' `_Estimate`s."""
        film = self.example[1]
        stacked = lambda estimates: combine.combine(
            *(jnp.stack(field) for field in zip(*estimates)), mode)
        example = _Estimate(film.mean, film.mean, film.samples, np.float32(0))
        return self._ahead(("combination", n, mode), lambda: jax.jit(stacked).lower([example] * n))


def _samples_taken(iterations, kept):
    """Samples per pixel over all iterations ``[P]``: the kept iterations' counts plus the
    spp of the older ones (complete, so the same in every pixel)."""
    older = sum(it["spp"] for it in iterations[:len(iterations) - len(kept)])
    return older + sum(np.asarray(e.samples) for e in kept)


def recorded_vertices(settings: PathSettings, params: GuidingParameters) -> int:
    """K: path vertices that sample a direction, max_depth − 1 (16 when unbounded)."""
    if params.max_recorded_vertices:
        return params.max_recorded_vertices
    if settings.max_depth < 0:
        return UNBOUNDED_RECORDED_VERTICES
    return max(1, settings.max_depth - 1)


def render_ppg(scene, params: GuidingParameters, spp=None, seconds=None, nee="never", seed=0,
               progress=None, tree_config=None, stop=None, devices=None, reduction="sum"):
    """Render with the guided integrator (see `GuidedRender` for what it returns).

    When ``stop`` (an `interrupt.Stop`) is set, or a time budget runs out before the final
    iteration, the render ends with what it has: the completed iterations and the running
    one's samples, combined by inverse variance per pixel, and the stats say ``partial``.
    ``devices``: local devices per process (default: all; `jaxppg.render.devices`): a step
    of passes is split over them and their records train the tree together (``reduction``:
    ``sum`` or ``gather``, `_train_on_devices`).
    """
    if nee not in ("never", "always", "kickstart"):
        raise JaxppgError(f"nee {nee!r}: choose never, always or kickstart")
    stop = stop if stop is not None else interrupt.Stop()
    base = path_settings(scene, "never" if nee == "never" else "always")
    settings = base._replace(record_vertices=recorded_vertices(base, params))
    spp = sample_budget(scene, spp, seconds)
    width, height = scene.width, scene.height
    num_pixels, m = width * height, params.spp_per_pass
    config = tree_config or sdtree.SDTreeConfig()
    tiles = {True: tile_ops.tiles_for(num_pixels, m, MAX_LEARNING_PATHS),
             False: tile_ops.tiles_for(num_pixels, m, MAX_PATHS_PER_LAUNCH)}
    tree_bytes = sum(a.size * a.dtype.itemsize for a in jax.tree.leaves(
        jax.eval_shape(lambda: sdtree.new(scene.bbox_min, scene.bbox_max, config))))
    memory.check_fits(scene, memory.guided_bytes(num_pixels, MAX_PATHS_PER_LAUNCH, tree_bytes,
                                                 combine.INVERSEVAR_ITERATIONS))
    tree = sdtree.new(scene.bbox_min, scene.bbox_max, config)
    root = jax.random.key(seed)
    film = film_ops.empty_film(num_pixels)
    mesh = mesh_ops.mesh(devices)
    if reduction not in REDUCTIONS:
        raise JaxppgError(f"reduction {reduction!r}: choose one of {', '.join(REDUCTIONS)}")

    plan = None if seconds is not None else schedule.passes_per_iteration(spp, m)
    total_passes = None if plan is None else sum(plan)
    compiled = _Compiled(scene, settings, params, tree, film, root,
                         _batch_size(num_pixels, m, MAX_LEARNING_PATHS,
                                     None if plan is None else max(plan[:-1], default=1)),
                         _batch_size(num_pixels, m, MAX_PATHS_PER_LAUNCH,
                                     None if plan is None else plan[-1]), tiles, mesh, reduction)
    compiled.before_rendering(learning=plan is None or len(plan) > 1,
                              iterations=None if plan is None else min(len(plan), combine.INVERSEVAR_ITERATIONS),
                              stop=stop)
    bar = progress if progress is not None else Progress(None if plan is None else total_passes * m, seconds)
    # the latest iterations' estimates (those the combination can weight), σ² of all
    kept = collections.deque(maxlen=combine.INVERSEVAR_ITERATIONS)
    variances, iterations = [], []
    done_passes, rays, rejected, rejected_samples, k, cut = 0, 0, [], 0, 0, None
    t_start, compiled_before = time.perf_counter(), compiled.seconds
    elapsed = lambda: time.perf_counter() - t_start - (compiled.seconds - compiled_before)
    tree = compiled.place(tree)
    kickstart_passes = KICKSTART_SPP // m if nee == "kickstart" else 0
    while cut is None:
        if plan is not None:
            passes, final = plan[k], k == len(plan) - 1
        else:
            # time budget: the final iteration is the one after which a twice-as-long one
            # would not fit; it renders until the time is spent
            passes = 2 ** k
            final = distributed.agree(done_passes > 0 and seconds - elapsed() < 3 * passes * elapsed() / done_passes)
        t_iter = time.perf_counter()
        compile_before = compiled.seconds
        tree, refine_stats = refine.refine(tree, k, m, params.s_tree_threshold, params.d_tree_threshold)
        built = np.bool_(k > 0)
        tables = compiled.tables()(tree)
        film = compiled.empty_film()
        batch_tiles = tiles[not final]
        tallies, p = [], 0

        def time_spent():
            return distributed.agree(seconds is not None and elapsed() >= seconds)

        def more():
            if final and plan is None:
                return p == 0 or not time_spent()
            return p < passes

        while cut is None and more():
            # a batch's passes share NEE on/off (kickstart) and, learning, the α they sample with
            nee_on = nee == "always" or done_passes < kickstart_passes
            step = compiled.size[not final] * mesh_ops.size(mesh)
            if plan is not None or not final:
                step = min(step, passes - p)
            if 0 < kickstart_passes - done_passes:
                step = min(step, kickstart_passes - done_passes)
            record_weight = 0.5 if nee == "kickstart" and nee_on else 1.0
            for tile in range(batch_tiles.count):
                if distributed.agree(bool(stop)):
                    cut = distributed.stop_reason(stop)
                elif time_spent() and not final and done_passes > 0:
                    cut = "time budget"     # a learning iteration ran past the budget
                if cut is not None or (final and p > 0 and time_spent()):
                    break
                tree, launched, tally, rej = compiled.run_passes(
                    not final, tree, tables, film, done_passes, step, tile, built, nee_on, record_weight)
                if not interrupt.wait(launched.samples, distributed.own_stop(stop)):
                    cut = stop.reason
                    break
                film = launched
                rejected.append(rej)
                tallies.append(tally)
            if cut is None:
                p += step
                done_passes += step
                bar.update(done_passes * m)
        if not tallies:
            break
        recorded = float(compiled.recorded_weight()(tree)) if not final else 0.0
        if not final and cut is None:
            tree = refine.build(tree)
        film = compiled.iteration_film(film)
        kept.append(compiled.estimates()(film))
        variances.append(float(kept[-1].sigma2))
        leaves, nodes = map(int, compiled.tree_size()(tree))
        rays += sum(int(t.rays) for t in tallies)
        rejected_samples += int(film.rejected)
        alpha_count = sum(int(t.vertices) for t in tallies)
        alpha_sum = sum(float(t.alpha_sum) for t in tallies)
        iter_seconds = time.perf_counter() - t_iter - (compiled.seconds - compile_before)
        iterations.append({"spp": int(np.asarray(film.samples).min()), "seconds": iter_seconds,
                           "variance": variances[-1] if np.isfinite(variances[-1]) else None,
                           "mean_bsdf_fraction": alpha_sum / alpha_count if alpha_count else None,
                           "stree_leaves": leaves, "dtree_nodes": nodes, "recorded_weight": recorded,
                           "stree_overflow": bool(refine_stats.spatial_overflow),
                           "dtree_overflow": bool(refine_stats.dir_overflow)})
        k += 1
        if final:
            break
        if params.sample_combination == "automatic" and plan is not None:
            left = sum(plan[k:])
            if schedule.stop_learning(variances, plan[:k], left):
                plan = plan[:k] + [left]
    if not kept:
        raise interrupt.NothingRendered(cut)
    # a render cut short combines what it has by inverse variance, whatever the mode
    mode = params.sample_combination if cut is None else "inversevar"
    combination = compiled.combination(len(kept), mode)
    image, variance, weights = combination(list(kept))
    jax.block_until_ready((image, variance))
    render_seconds = elapsed()
    bar.close()
    weights = np.asarray(weights).mean(axis=1)
    for i, it in enumerate(iterations):
        j = i - (len(iterations) - len(kept))
        it["weight"] = float(weights[j]) if j >= 0 else 0.0
    stats = run_stats(scene, "ppg", settings, _samples_taken(iterations, kept), spp, cut, compiled.seconds,
                      render_seconds, nee, seed, rays, mesh)
    stats.update(rejected_samples=rejected_samples, rejected_records=sum(int(r) for r in rejected),
                 iterations=iterations,
                 parameters={name: getattr(params, field) for name, field in REFERENCE_NAMES.items()})
    as_image = lambda a: np.nan_to_num(np.asarray(film_ops.to_image(a, width, height)), posinf=0.0)
    return GuidedRender(image=as_image(image), variance=as_image(variance), stats=stats, tree=tree)
