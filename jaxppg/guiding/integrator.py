"""The guided path tracer (`ppg`): iterative learning of the SD-tree and α (PPG-SPEC §2–§7).

Per iteration k: refine the SD-tree (split rule and D-tree rebuild), render 2^k passes of
`sppPerPass` samples per pixel, then build (the building trees become the sampling trees).
A learning pass is one compiled call (`learning_pass`) that traces the paths with guided
sampling, splats their vertex records into the building trees and trains α. The final
iteration learns nothing, so its passes are traced several at a time (`final_passes`, up to
`MAX_PATHS_PER_LAUNCH` paths) as one compacted wavefront without records. Iteration 0
samples the BSDF alone. The final image combines the iterations' images (`combine`), with
each iteration's variance estimate and weight in the stats. Compilation (of both pass
functions, refine and build) is timed apart from rendering.

NEE: `never`, `always`, or `kickstart` (on for the first 128 spp; records made while it is on
get statistical weight ½).
"""
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import JaxppgError
from ..render import film as film_ops
from ..render.camera import generate_rays
from ..render.driver import MAX_PATHS_PER_LAUNCH, path_settings, run_stats, sample_budget
from ..render.path import PathSettings, trace
from ..render.progress import Progress
from . import alpha, combine, refine, schedule, sdtree, splat
from .mixture import Guide
from .parameters import REFERENCE_NAMES, GuidingParameters
from .records import training_data

KICKSTART_SPP = 128
UNBOUNDED_RECORDED_VERTICES = 16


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


def _train(tree, data, key, built, params: GuidingParameters):
    tree, rejected = splat.record(tree, data.position, data.direction, data.irradiance,
                                   data.weight, key, params.spatial_filter, params.directional_filter)
    if params.bsdf_sampling_fraction_loss != "none":
        selection = data.selection._replace(weight=jnp.where(built, data.selection.weight, 0.0))
        theta, state = alpha.train(*tree.payload, selection, params.bsdf_sampling_fraction_loss)
        tree = sdtree.with_payload(tree, alpha.LeafState(theta, state))
    return tree, rejected


def _trace_guided(arrays, settings: PathSettings, params: GuidingParameters, width, height, spp,
                  tree, key, built, nee_on, live=None):
    """``spp`` guided samples per pixel (the first ``live`` paths of them when given):
    ``(radiance [3, spp·P], Tally, records)``."""
    num_pixels = width * height
    pixel = jnp.arange(spp * num_pixels, dtype=jnp.int32) % num_pixels
    k_jitter, k_trace = jax.random.split(key)
    origin, direction = generate_rays(arrays.camera, width, height, pixel,
                                      jax.random.uniform(k_jitter, (2, spp * num_pixels)))
    guide = Guide(tree=tree, alpha=selection_probabilities(tree, params), built=built, nee_on=nee_on)
    return trace(arrays, settings, k_trace, origin, direction, guide, live)


@partial(jax.jit, static_argnums=(1, 2, 3, 4))
def learning_pass(arrays, settings: PathSettings, params: GuidingParameters, width, height,
                  tree, film, key, built, nee_on, record_weight):
    """One pass of a learning iteration: sppPerPass paths per pixel traced with the guide,
    recorded into the building trees, and used to train α. Returns the new tree and film,
    the pass's `Tally` and the number of records rejected."""
    k_trace, k_splat = jax.random.split(key)
    radiance, tally, rec = _trace_guided(arrays, settings, params, width, height,
                                         params.spp_per_pass, tree, k_trace, built, nee_on)
    tree, rejected = _train(tree, training_data(rec, record_weight), k_splat, built, params)
    return tree, film_ops.accumulate(film, radiance), tally, rejected


@partial(jax.jit, static_argnums=(1, 2, 3, 4, 5))
def final_passes(arrays, settings: PathSettings, params: GuidingParameters, width, height, passes,
                 tree, film, key, count, built, nee_on):
    """The first ``count`` (≤ ``passes``, traced) passes of a batch of the final iteration,
    traced as one compacted wavefront without vertex records. Returns the film and `Tally`."""
    m = params.spp_per_pass
    radiance, tally, _ = _trace_guided(arrays, settings._replace(record_vertices=0), params, width,
                                       height, passes * m, tree, key, built, nee_on,
                                       live=count * m * width * height)
    return film_ops.accumulate(film, radiance, count * m), tally


def _final_batch(num_pixels, spp_per_pass, final_passes_planned=None):
    """Passes traced per call in the final iteration: as many as fit `MAX_PATHS_PER_LAUNCH`
    paths, and no more than the plan's final iteration has."""
    cap = max(1, MAX_PATHS_PER_LAUNCH // (num_pixels * spp_per_pass))
    return cap if final_passes_planned is None else max(1, min(cap, final_passes_planned))


class _Compiled:
    """A render's compiled functions: the two pass functions, compiled when first needed,
    and refine and build; the seconds spent compiling are kept apart from render time."""

    def __init__(self, scene, settings, params, tree, film, root, final_size):
        self.static = (settings, params, scene.width, scene.height)
        self.example = (scene.arrays, tree, film, root)
        self.final_size = final_size
        self.seconds = 0.0
        self._learning = self._final = None

    def _compile(self, fn, *args):
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        self.seconds += time.perf_counter() - t0
        return compiled

    def refinement(self, params: GuidingParameters):
        """Compile refine and build (jitted, cached by JAX) on a refinement of the empty tree."""
        t0 = time.perf_counter()
        tree = self.example[1]
        refined, _ = refine.refine(tree, 0, params.spp_per_pass, params.s_tree_threshold,
                                   params.d_tree_threshold)
        jax.block_until_ready(refine.build(refined))
        self.seconds += time.perf_counter() - t0

    def learning(self):
        if self._learning is None:
            arrays, tree, film, root = self.example
            self._learning = self._compile(learning_pass, arrays, *self.static, tree, film, root,
                                           jnp.asarray(False), jnp.asarray(False), jnp.float32(1.0))
        return self._learning

    def final(self):
        if self._final is None:
            arrays, tree, film, root = self.example
            self._final = self._compile(final_passes, arrays, *self.static, self.final_size, tree,
                                        film, root, jnp.int32(1), jnp.asarray(False), jnp.asarray(False))
        return self._final


def recorded_vertices(settings: PathSettings, params: GuidingParameters) -> int:
    """K: path vertices that sample a direction, max_depth − 1 (16 when unbounded)."""
    if params.max_recorded_vertices:
        return params.max_recorded_vertices
    if settings.max_depth < 0:
        return UNBOUNDED_RECORDED_VERTICES
    return max(1, settings.max_depth - 1)


def _tree_size(tree):
    leaves = int(jnp.sum(sdtree.is_leaf(tree)))
    return leaves, int(tree.sampling.count)


def render_ppg(scene, params: GuidingParameters, spp=None, seconds=None, nee="never", seed=0,
               progress=None, tree_config=None):
    """Render with the guided integrator (see `GuidedRender` for what it returns)."""
    if nee not in ("never", "always", "kickstart"):
        raise JaxppgError(f"--nee {nee}: choose never, always or kickstart")
    base = path_settings(scene, "never" if nee == "never" else "always")
    settings = base._replace(record_vertices=recorded_vertices(base, params))
    spp = sample_budget(scene, spp, seconds)
    width, height = scene.width, scene.height
    m = params.spp_per_pass
    config = tree_config or sdtree.SDTreeConfig()
    tree = sdtree.new(scene.bbox_min, scene.bbox_max, config)
    root = jax.random.key(seed)
    film = film_ops.empty_film(width * height)

    plan = None if seconds is not None else schedule.passes_per_iteration(spp, m)
    total_passes = None if plan is None else sum(plan)
    compiled = _Compiled(scene, settings, params, tree, film, root,
                         _final_batch(width * height, m, None if plan is None else plan[-1]))
    compiled.refinement(params)
    if plan is None or len(plan) > 1:
        compiled.learning()
    bar = progress if progress is not None else Progress(None if plan is None else total_passes * m, seconds)
    images, image_variances, spps, variances, iterations = [], [], [], [], []
    done_passes, rays, rejected, k = 0, 0, 0, 0
    t_start, compiled_before = time.perf_counter(), compiled.seconds
    elapsed = lambda: time.perf_counter() - t_start - (compiled.seconds - compiled_before)
    while True:
        if plan is not None:
            passes, final = plan[k], k == len(plan) - 1
        else:
            # time budget: the final iteration is the one after which a twice-as-long one
            # would not fit; it renders until the time is spent
            passes = 2 ** k
            final = done_passes > 0 and seconds - elapsed() < 3 * passes * elapsed() / done_passes
        t_iter = time.perf_counter()
        compile_before = compiled.seconds
        tree, refine_stats = refine.refine(tree, k, m, params.s_tree_threshold, params.d_tree_threshold)
        built = jnp.asarray(k > 0)
        film = film_ops.empty_film(width * height)
        tallies, p = [], 0

        def more():
            if final and plan is None:
                return p == 0 or elapsed() < seconds
            return p < passes

        while more():
            nee_on = nee == "always" or (nee == "kickstart" and (done_passes + 1) * m <= KICKSTART_SPP)
            key = jax.random.fold_in(root, done_passes)
            if final:
                step = compiled.final_size if plan is None else min(compiled.final_size, passes - p)
                film, tally = compiled.final()(scene.arrays, tree, film, key, jnp.int32(step),
                                               built, jnp.asarray(nee_on))
                if plan is None or bar.enabled:
                    film.samples.block_until_ready()   # the time check needs the work done
            else:
                step = 1
                record_weight = 0.5 if nee == "kickstart" and nee_on else 1.0
                tree, film, tally, rej = compiled.learning()(
                    scene.arrays, tree, film, key, built, jnp.asarray(nee_on), jnp.float32(record_weight))
                rejected += int(rej)
            tallies.append(tally)
            p += step
            done_passes += step
            bar.update(done_passes * m)
        if not final:
            tree = refine.build(tree)
        images.append(film_ops.mean(film))
        image_variances.append(film_ops.sample_variance(film) / jnp.maximum(film.samples, 1))
        spps.append(int(film.samples))
        variances.append(float(combine.iteration_variance(film)))
        leaves, nodes = _tree_size(tree)
        rays += sum(int(t.rays) for t in tallies)
        alpha_count = sum(int(t.vertices) for t in tallies)
        alpha_sum = sum(float(t.alpha_sum) for t in tallies)
        iter_seconds = time.perf_counter() - t_iter - (compiled.seconds - compile_before)
        iterations.append({"spp": spps[-1], "seconds": iter_seconds,
                           "variance": variances[-1] if np.isfinite(variances[-1]) else None,
                           "mean_bsdf_fraction": alpha_sum / alpha_count if alpha_count else None,
                           "stree_leaves": leaves, "dtree_nodes": nodes,
                           "stree_overflow": bool(refine_stats.spatial_overflow),
                           "dtree_overflow": bool(refine_stats.dir_overflow)})
        k += 1
        if final:
            break
        if params.sample_combination == "automatic" and plan is not None:
            left = sum(plan[k:])
            if schedule.stop_learning(variances, plan[:k], left):
                plan = plan[:k] + [left]
    image, variance, weights = combine.combine(jnp.stack(images), jnp.stack(image_variances),
                                               jnp.asarray(spps), jnp.asarray(variances),
                                               params.sample_combination)
    render_seconds = elapsed()
    bar.close()
    for it, w in zip(iterations, np.asarray(weights)):
        it["weight"] = float(w)
    stats = run_stats(scene, "ppg", settings, done_passes * m, compiled.seconds, render_seconds,
                      nee, seed, rays)
    stats.update(rejected_records=rejected, iterations=iterations,
                 parameters={name: getattr(params, field) for name, field in REFERENCE_NAMES.items()})
    as_image = lambda a: np.nan_to_num(np.asarray(film_ops.to_image(a, width, height)), posinf=0.0)
    return GuidedRender(image=as_image(image), variance=as_image(variance), stats=stats, tree=tree)
