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
(docs/algorithm.md §9.4). Between iterations the render is a `GuidingState` (`_start`
makes it, `_iteration` advances it by one iteration, `_finish` combines it).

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
import dataclasses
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
from ..render.driver import MAX_PATHS_PER_LAUNCH, NEE_MODES, path_settings, run_stats, sample_budget
from ..render.path import PathSettings, trace
from ..render.progress import Progress
from ..render.result import RenderResult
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


def _new_tree(scene, config: sdtree.SDTreeConfig):
    """The SD-tree of a render's first iteration, its payload the α learner's state (θ = 0)."""
    return sdtree.new(scene.bbox_min, scene.bbox_max, config,
                      alpha.new_leaf_state(int(config.spatial_capacity)))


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


class PassConfig(NamedTuple):
    """Static (hashable): what shapes a compiled call of guided passes."""
    settings: PathSettings
    params: GuidingParameters
    width: int
    height: int
    passes: int                 # passes a call traces at most
    tiles: tile_ops.Tiles
    pieces: int = 1             # a mesh's devices trace pieces of each pass (`tiles.launch_lanes`)


class PassBatch(NamedTuple):
    """The traced inputs of a call: passes ``first_pass`` … ``first_pass + count − 1`` on
    tile ``tile``, and what they share (`_passes`)."""
    first_pass: jnp.ndarray     # int32: passes done before (on a mesh [N], one per device)
    count: jnp.ndarray          # int32 ≤ ``PassConfig.passes`` (on a mesh [N])
    tile: jnp.ndarray           # int32
    built: jnp.ndarray          # bool: the sampling trees hold a learned distribution
    nee_on: jnp.ndarray         # bool: next-event estimation (kickstart switches it)
    record_weight: jnp.ndarray  # float32: the records' statistical weight


def _passes(config: PassConfig, arrays, tree, tables, film, root, batch: PassBatch, train=_train, piece=0):
    """The first ``count`` passes of a batch on tile ``tile`` (or on its piece ``piece`` of
    ``pieces``: `tiles.launch_lanes`), sppPerPass paths per pixel each, traced with the
    guide as one compacted wavefront, with the key `tiles.launch_key`(root, first_pass,
    tile). ``tables``: the tree's `sdtree.sampling_tables` (the sampling trees change only
    in refine and build, so an iteration computes them once for all its calls). In a
    learning iteration (``settings.record_vertices > 0``) their vertex records train the
    tree (``train``: `_train`, or on a mesh `_train_on_devices`; the pieces of a batch splat
    with keys of their own). Returns the tree, the film, the batch's `Tally` and the number
    of records rejected."""
    params, m, pieces = config.params, config.params.spp_per_pass, config.pieces
    k_trace, k_splat = jax.random.split(tile_ops.launch_key(config.tiles, root, batch.first_pass, batch.tile))
    if pieces > 1:
        k_splat = jax.random.fold_in(k_splat, piece)
    lanes = tile_ops.launch_lanes(config.tiles, batch.tile, config.passes * m, pieces, piece)
    radiance, tally, rec = _trace_guided(arrays, config.settings, params, config.width, config.height,
                                         config.passes * m, tree, k_trace, batch.built, batch.nee_on,
                                         live=batch.count * m * lanes.block, tables=tables, lanes=lanes)
    rejected = jnp.int32(0)
    if rec is not None:
        tree, rejected = train(tree, training_data(rec, batch.record_weight), k_splat, batch.built, params)
    film = film_ops.accumulate(film, radiance, batch.count * m, first_pixel=lanes.first_pixel, block=lanes.block)
    return tree, film, tally, rejected


# ``tree`` is donated (its buffers become the returned tree's: without that, XLA copies
# every array of it, ~50 MB at the default capacities, on every call)
render_passes = jax.jit(_passes, static_argnums=(0,), donate_argnames=("tree",))


def _device_passes(config: PassConfig, reduction, arrays, tree, tables, films, root_data, batch: PassBatch):
    """`_passes` on each device of a mesh, into its own film: device d traces ``count[d]``
    passes from ``first_pass[d]`` (``pieces`` 1), or piece d of them (``pieces`` = the
    devices); the records of all devices train the replicated tree together
    (`_train_on_devices` with ``reduction``); the tallies are summed."""
    piece = jax.lax.axis_index(mesh_ops.AXIS) if config.pieces > 1 else 0
    own = batch._replace(first_pass=batch.first_pass[0], count=batch.count[0])
    tree, film, tally, rejected = _passes(config, arrays, tree, tables, mesh_ops.local(films),
                                          jax.random.wrap_key_data(root_data), own,
                                          train=partial(_train_on_devices, reduction=reduction), piece=piece)
    tally = jax.tree.map(lambda a: jax.lax.psum(a, mesh_ops.AXIS), tally)
    return tree, mesh_ops.stacked(film), tally, rejected


def _devices_passes_jit(mesh, reduction, config: PassConfig):
    """`_device_passes` on ``mesh``, jitted (tree and films donated)."""
    shared, split = mesh_ops.SHARED, mesh_ops.SPLIT
    batch = PassBatch(first_pass=split, count=split, tile=shared, built=shared, nee_on=shared,
                      record_weight=shared)
    return jax.jit(mesh_ops.on_mesh(mesh, partial(_device_passes, config, reduction),
                                    (shared, shared, shared, split, shared, batch),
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
    return _Estimate(film_ops.mean(film), film_ops.variance_of_mean(film),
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

    def config(self, learning: bool) -> PassConfig:
        """The `PassConfig` of a learning (vertex records kept) or the final iteration."""
        settings = self.settings if learning else self.settings._replace(record_vertices=0)
        return PassConfig(settings, self.params, self.scene.width, self.scene.height,
                          self.size[learning] * self.pieces, self.tiles[learning], self.pieces)

    def passes(self, learning: bool):
        """`render_passes` of a learning or the final iteration (on a mesh: `_device_passes`)."""
        tree, film = self.example
        tables = mesh_ops.shapes_like(jax.eval_shape(sdtree.sampling_tables, tree), tree)
        config, batch = self.config(learning), self._batch(0, 1, 0, False, False, 1.0)
        if self.mesh is None:
            return self._ahead(("passes", learning), lambda: render_passes.lower(
                config, self.arrays, tree, tables, film, self.root, batch))
        return self._ahead(("passes", learning), lambda: _devices_passes_jit(self.mesh, self.reduction, config).lower(
            self.arrays, tree, tables, self.empty_film(), self.root, batch))

    def _batch(self, done_passes, step, tile, built, nee_on, record_weight) -> PassBatch:
        """The `PassBatch` of ``step`` passes from ``done_passes`` on, on tile ``tile`` (on a
        mesh split over its devices: `split_passes`)."""
        first, count = np.int32(done_passes), np.int32(step)
        if self.mesh is not None:
            first, count = split_passes(step, self.mesh.size, self.pieces)
            first, count = (mesh_ops.split_array(self.mesh, a) for a in (first + done_passes, count))
        return PassBatch(first_pass=first, count=count, tile=np.int32(tile), built=np.bool_(built),
                         nee_on=np.bool_(nee_on), record_weight=np.float32(record_weight))

    def run_passes(self, learning, tree, tables, film, done_passes, step, tile, built, nee_on, record_weight):
        """``step`` passes from ``done_passes`` on, on tile ``tile``: on one device, or
        split over the mesh's devices (`split_passes`): ``(tree, film, tally, rejected)``."""
        return self.passes(learning)(self.arrays, tree, tables, film, self.root,
                                     self._batch(done_passes, step, tile, built, nee_on, record_weight))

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


class _Run(NamedTuple):
    """What stays fixed through one guided render."""
    scene: object
    params: GuidingParameters
    settings: PathSettings
    nee: str
    seed: int
    spp: object                 # the spp budget (None: a time budget)
    seconds: object             # the time budget (None: an spp budget)
    compiled: _Compiled
    tiles: dict                 # learning (True) and final (False) iterations' `tiles.Tiles`
    mesh: object
    kickstart_passes: int       # passes traced with NEE on (``kickstart``)
    stop: interrupt.Stop
    bar: object
    elapsed: object             # render seconds so far (compilation left out)


@dataclasses.dataclass
class GuidingState:
    """A guided render between iterations: the SD-tree, the plan of passes per iteration
    (None: a time budget; the automatic stop shortens it), the latest iterations' estimates
    (those the combination can weight), σ² and the stats of every iteration, and counts."""
    tree: sdtree.SDTree
    plan: object
    kept: collections.deque
    variances: list = dataclasses.field(default_factory=list)
    iterations: list = dataclasses.field(default_factory=list)
    done_passes: int = 0
    rays: int = 0
    rejected: list = dataclasses.field(default_factory=list)
    rejected_samples: int = 0
    cut: object = None          # why the render ended early (None: it did not)


def _start(scene, params: GuidingParameters, spp, seconds, nee, seed, progress, tree_config, stop,
           devices, reduction):
    """Check the options, plan and compile the render: ``(run, state)``."""
    if nee not in NEE_MODES:
        raise JaxppgError(f"nee {nee!r}: choose one of {', '.join(NEE_MODES)}")
    stop = stop if stop is not None else interrupt.Stop()
    base = path_settings(scene, "never" if nee == "never" else "always")
    settings = base._replace(record_vertices=recorded_vertices(base, params))
    spp = sample_budget(scene, spp, seconds)
    num_pixels, m = scene.width * scene.height, params.spp_per_pass
    config = tree_config or sdtree.SDTreeConfig()
    tiles = {True: tile_ops.tiles_for(num_pixels, m, MAX_LEARNING_PATHS),
             False: tile_ops.tiles_for(num_pixels, m, MAX_PATHS_PER_LAUNCH)}
    tree_bytes = sum(a.size * a.dtype.itemsize for a in jax.tree.leaves(
        jax.eval_shape(lambda: _new_tree(scene, config))))
    memory.check_fits(scene, memory.guided_bytes(num_pixels, MAX_PATHS_PER_LAUNCH, tree_bytes,
                                                 combine.INVERSEVAR_ITERATIONS))
    tree = _new_tree(scene, config)
    mesh = mesh_ops.mesh(devices)
    if reduction not in REDUCTIONS:
        raise JaxppgError(f"reduction {reduction!r}: choose one of {', '.join(REDUCTIONS)}")
    plan = None if seconds is not None else schedule.passes_per_iteration(spp, m)
    compiled = _Compiled(scene, settings, params, tree, film_ops.empty_film(num_pixels), jax.random.key(seed),
                         _batch_size(num_pixels, m, MAX_LEARNING_PATHS,
                                     None if plan is None else max(plan[:-1], default=1)),
                         _batch_size(num_pixels, m, MAX_PATHS_PER_LAUNCH,
                                     None if plan is None else plan[-1]), tiles, mesh, reduction)
    compiled.before_rendering(learning=plan is None or len(plan) > 1,
                              iterations=None if plan is None else min(len(plan), combine.INVERSEVAR_ITERATIONS),
                              stop=stop)
    bar = progress if progress is not None else Progress(None if plan is None else sum(plan) * m, seconds)
    t_start, compiled_before = time.perf_counter(), compiled.seconds
    elapsed = lambda: time.perf_counter() - t_start - (compiled.seconds - compiled_before)
    run = _Run(scene, params, settings, nee, seed, spp, seconds, compiled, tiles, mesh,
               KICKSTART_SPP // m if nee == "kickstart" else 0, stop, bar, elapsed)
    state = GuidingState(tree=compiled.place(tree), plan=plan,
                         kept=collections.deque(maxlen=combine.INVERSEVAR_ITERATIONS))
    return run, state


def _iteration_size(run: _Run, state: GuidingState, k: int):
    """Iteration k's ``(passes, final)``: from the plan; with a time budget 2^k passes, and
    final when a twice-as-long iteration after it would not fit (it then renders until
    the time is spent)."""
    if state.plan is not None:
        return state.plan[k], k == len(state.plan) - 1
    elapsed, done = run.elapsed(), state.done_passes
    return 2 ** k, distributed.agree(done > 0 and run.seconds - elapsed < 3 * 2 ** k * elapsed / done)


def _time_spent(run: _Run) -> bool:
    return distributed.agree(run.seconds is not None and run.elapsed() >= run.seconds)


def _trace_iteration(run: _Run, state: GuidingState, tree, tables, film, passes, final, built):
    """An iteration's passes, in steps of as many as a call (on every device) takes, and
    over the tiles: ``(tree, film, tallies)``. Ends early, setting ``state.cut``, when a
    stop is requested or a learning iteration runs past the time budget."""
    m, nee, compiled = run.params.spp_per_pass, run.nee, run.compiled
    tallies, p = [], 0

    def more():
        if final and state.plan is None:
            return p == 0 or not _time_spent(run)
        return p < passes

    while state.cut is None and more():
        # a batch's passes share NEE on/off (kickstart) and, learning, the α they sample with
        nee_on = nee == "always" or state.done_passes < run.kickstart_passes
        step = compiled.size[not final] * mesh_ops.size(run.mesh)
        if state.plan is not None or not final:
            step = min(step, passes - p)
        if 0 < run.kickstart_passes - state.done_passes:
            step = min(step, run.kickstart_passes - state.done_passes)
        record_weight = 0.5 if nee == "kickstart" and nee_on else 1.0
        for tile in range(run.tiles[not final].count):
            if distributed.agree(bool(run.stop)):
                state.cut = distributed.stop_reason(run.stop)
            elif _time_spent(run) and not final and state.done_passes > 0:
                state.cut = "time budget"     # a learning iteration ran past the budget
            if state.cut is not None or (final and p > 0 and _time_spent(run)):
                break
            tree, launched, tally, rejected = compiled.run_passes(
                not final, tree, tables, film, state.done_passes, step, tile, built, nee_on, record_weight)
            if not interrupt.wait(launched.samples, distributed.own_stop(run.stop)):
                state.cut = run.stop.reason
                break
            film = launched
            state.rejected.append(rejected)
            tallies.append(tally)
        if state.cut is None:
            p += step
            state.done_passes += step
            run.bar.update(state.done_passes * m)
    return tree, film, tallies


def _iteration(run: _Run, state: GuidingState, k: int) -> bool:
    """Iteration k (refine, trace, build), its estimates kept and its stats recorded;
    False when it traced nothing (the render was cut before it began)."""
    compiled, params = run.compiled, run.params
    passes, final = _iteration_size(run, state, k)
    t_iter, compile_before = time.perf_counter(), compiled.seconds
    tree, refine_stats = refine.refine(state.tree, k, params.spp_per_pass, params.s_tree_threshold,
                                       params.d_tree_threshold)
    tree, film, tallies = _trace_iteration(run, state, tree, compiled.tables()(tree), compiled.empty_film(),
                                           passes, final, np.bool_(k > 0))
    state.tree = tree
    if not tallies:
        return False
    recorded = float(compiled.recorded_weight()(tree)) if not final else 0.0
    if not final and state.cut is None:
        state.tree = refine.build(tree)
    film = compiled.iteration_film(film)
    state.kept.append(compiled.estimates()(film))
    state.variances.append(float(state.kept[-1].sigma2))
    leaves, nodes = map(int, compiled.tree_size()(state.tree))
    state.rays += sum(int(t.rays) for t in tallies)
    state.rejected_samples += int(film.rejected)
    alpha_count = sum(int(t.vertices) for t in tallies)
    alpha_sum = sum(float(t.alpha_sum) for t in tallies)
    variance = state.variances[-1]
    state.iterations.append({
        "spp": int(np.asarray(film.samples).min()),
        "seconds": time.perf_counter() - t_iter - (compiled.seconds - compile_before),
        "variance": variance if np.isfinite(variance) else None,
        "mean_bsdf_fraction": alpha_sum / alpha_count if alpha_count else None,
        "stree_leaves": leaves, "dtree_nodes": nodes, "recorded_weight": recorded,
        "stree_overflow": bool(refine_stats.spatial_overflow), "dtree_overflow": bool(refine_stats.dir_overflow)})
    return not final


def _automatic_stop(run: _Run, state: GuidingState, k: int):
    """``automatic`` combination: after k iterations, the next one becomes the final one
    (all the passes left) when learning did not pay for its samples (`schedule.stop_learning`)."""
    if run.params.sample_combination == "automatic" and state.plan is not None:
        left = sum(state.plan[k:])
        if schedule.stop_learning(state.variances, state.plan[:k], left):
            state.plan = state.plan[:k] + [left]


def _finish(run: _Run, state: GuidingState) -> RenderResult:
    """The kept iterations combined (by inverse variance when the render was cut short,
    whatever the mode), and the render's stats."""
    if not state.kept:
        raise interrupt.NothingRendered(state.cut)
    params, scene = run.params, run.scene
    mode = params.sample_combination if state.cut is None else "inversevar"
    image, variance, weights = run.compiled.combination(len(state.kept), mode)(list(state.kept))
    jax.block_until_ready((image, variance))
    render_seconds = run.elapsed()
    run.bar.close()
    weights = np.asarray(weights).mean(axis=1)
    older = len(state.iterations) - len(state.kept)
    for i, it in enumerate(state.iterations):
        it["weight"] = float(weights[i - older]) if i >= older else 0.0
    stats = run_stats(scene, "ppg", run.settings, _samples_taken(state.iterations, state.kept), run.spp,
                      state.cut, run.compiled.seconds, render_seconds, run.nee, run.seed, state.rays, run.mesh)
    stats.update(rejected_samples=state.rejected_samples, rejected_records=sum(int(r) for r in state.rejected),
                 iterations=state.iterations,
                 parameters={name: getattr(params, field) for name, field in REFERENCE_NAMES.items()})
    as_image = lambda a: np.nan_to_num(np.asarray(film_ops.to_image(a, scene.width, scene.height)), posinf=0.0)
    return RenderResult(image=as_image(image), variance=as_image(variance), stats=stats, tree=state.tree,
                        alpha=np.asarray(selection_probabilities(state.tree, params)))


def render_ppg(scene, params: GuidingParameters, spp=None, seconds=None, nee="never", seed=0,
               progress=None, tree_config=None, stop=None, devices=None, reduction="sum"):
    """Render with the guided integrator: a `RenderResult` with its SD-tree and α.

    When ``stop`` (an `interrupt.Stop`) is set, or a time budget runs out before the final
    iteration, the render ends with what it has: the completed iterations and the running
    one's samples, combined by inverse variance per pixel, and the stats say ``partial``.
    ``devices``: local devices per process (default: all; `jaxppg.render.devices`): a step
    of passes is split over them and their records train the tree together (``reduction``:
    ``sum`` or ``gather``, `_train_on_devices`).
    """
    run, state = _start(scene, params, spp, seconds, nee, seed, progress, tree_config, stop, devices,
                        reduction)
    k = 0
    while state.cut is None and _iteration(run, state, k):
        k += 1
        _automatic_stop(run, state, k)
    return _finish(run, state)
