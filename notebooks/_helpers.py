"""What the two notebooks share: their size switch and a guided-render loop that keeps what
each learning iteration produced.

`jaxppg.guiding.integrator.render_ppg` returns only the final SD-tree. `guided_run` drives
the same cycle from the library's pieces (refine, a guided trace with vertex records,
`records.training_data`, `splat.record`, `alpha.train`, build) and hands each iteration's
batch (its records, the tree before and after they trained it) to a callback, so that a
notebook can keep the trees, the α of chosen leaves, or the records themselves. It traces
each iteration as one batch: its directions are all drawn with the α of the iteration's
start, where the integrator traces at most 2^17 paths per batch and so updates α between
the batches of a long iteration (the records train α in the same order and at the same
cadence either way).
"""
import os
from contextlib import contextmanager
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxppg import vecmath
from jaxppg.guiding import alpha, combine, refine, schedule, sdtree, splat
from jaxppg.guiding.integrator import recorded_vertices, selection_probabilities
from jaxppg.guiding.mixture import make_guide
from jaxppg.guiding.records import training_data
from jaxppg.render import film as film_ops
from jaxppg.render.camera import generate_rays
from jaxppg.render.driver import path_settings
from jaxppg.render.path import trace

# "small" (the test suite's quick run) or "full" (the size the committed outputs have)
SIZE = os.environ.get("JAXPPG_NOTEBOOK_SIZE", "full")
SMALL = SIZE == "small"
# capacities well above what these runs use (the defaults hold 2^19 D-tree nodes per pool)
CONFIG = sdtree.SDTreeConfig(spatial_capacity=2047, dir_capacity=1 << 16)


class Batch(NamedTuple):
    """What one traced batch of a learning iteration gives a callback."""
    iteration: int
    passes: int
    tree: sdtree.SDTree         # before the batch trained it (after refine)
    trained: sdtree.SDTree      # after splatting and training α
    data: object                # `records.Training` of the batch ([K·N] records)
    first_hit: np.ndarray       # [3, N] first non-delta vertex of each path (NaN: none)
    pixel: np.ndarray           # [N] the pixel of each path
    held_out: object            # `records.Training` of another batch traced with the trained
                                # tree and trained on by nothing (None unless asked for)


class Iteration(NamedTuple):
    tree: sdtree.SDTree         # after build: the sampling tree of the next iteration
    image: np.ndarray           # [H, W, 3] this iteration's estimate
    variance: np.ndarray        # [H, W, 3] its variance per pixel
    sigma2: float               # its variance estimate for the inverse-variance weights
    spp: int


@contextmanager
def _learning_rate(rate):
    """`alpha.optimizer` builds Adam with `alpha.LEARNING_RATE`: set it while tracing."""
    before = alpha.LEARNING_RATE
    alpha.LEARNING_RATE = rate
    try:
        yield
    finally:
        alpha.LEARNING_RATE = before


@partial(jax.jit, static_argnames=("loss", "rate"))
def train_alpha(payload, selection, loss="kl", rate=alpha.LEARNING_RATE):
    """`alpha.train` with Adam's learning rate ``rate`` (compiled once per loss and rate)."""
    with _learning_rate(rate):
        return alpha.train(payload, selection, loss)


def _first_non_delta(rec, n):
    """Position of each path's first recorded vertex that is not a delta lobe ``[3, n]``."""
    first = jnp.full((3, n), jnp.nan, jnp.float32)
    for i in reversed(range(rec.pdf.shape[0])):      # the earliest row wins
        here = rec.valid[i] & ~rec.delta[i]
        path = jnp.where(here, rec.path[i], n)
        first = first.at[:, path].set(rec.position[:, i], mode="drop")
    return first


@partial(jax.jit, static_argnums=(1, 2, 3, 4, 5))
def guided_pass(arrays, settings, params, width, height, passes, tree, tables, key, count, built):
    """``count`` ≤ ``passes`` passes of one spp traced with the guide as one batch: their
    radiance ``[3, passes·P]``, vertex records as training data, and first non-delta hits."""
    n = passes * width * height
    pixel = jnp.arange(n, dtype=jnp.int32) % (width * height)
    k_jitter, k_trace = jax.random.split(key)
    origin, direction = generate_rays(arrays.camera, width, height, pixel,
                                      vecmath.uniform(k_jitter, (2, n)))
    guide = make_guide(tree, selection_probabilities(tree, params), built, jnp.bool_(False), tables)
    radiance, _, rec = trace(arrays, settings, k_trace, origin, direction, guide, live=count * width * height)
    return radiance, training_data(rec, jnp.float32(1.0)), _first_non_delta(rec, n)


def guided_run(scene, params, spp, seed=0, on_batch=None, learn_alpha=True, rate=alpha.LEARNING_RATE,
               held_out=False, config=CONFIG):
    """The guided integrator's learning cycle with NEE off (docs/algorithm.md §8.1) for ``spp`` samples per
    pixel at one sample per pass; every iteration learns (also the last). Returns the
    `Iteration` list; ``on_batch(Batch)`` sees every traced batch (with ``held_out``, also
    records of a second batch traced after the training with the same sampling tree)."""
    settings = path_settings(scene, "never")
    settings = settings._replace(record_vertices=recorded_vertices(settings, params))
    width, height = scene.width, scene.height
    plan = schedule.passes_per_iteration(spp, 1)
    batch = max(plan)
    tree = sdtree.new(scene.bbox_min, scene.bbox_max, config, alpha.new_leaf_state(config.spatial_capacity))
    root = jax.random.key(seed)
    out = []
    for k, passes in enumerate(plan):
        tree, _ = refine.refine(tree, k, 1, params.s_tree_threshold, params.d_tree_threshold)
        built = jnp.bool_(k > 0)
        tables = sdtree.sampling_tables(tree)
        k_pass, k_splat = jax.random.split(jax.random.fold_in(root, k))
        radiance, data, first = guided_pass(scene.arrays, settings, params, width, height, batch,
                                            tree, tables, k_pass, np.int32(passes), built)
        before = tree
        tree, _ = splat.record(tree, data.position, data.direction, data.irradiance, data.weight,
                               k_splat, params.spatial_filter, params.directional_filter,
                               data.selection.leaf)
        if learn_alpha and k > 0:
            tree = sdtree.with_payload(tree, train_alpha(tree.payload, data.selection,
                                                         params.bsdf_sampling_fraction_loss, rate))
        extra = None
        if held_out:
            extra = guided_pass(scene.arrays, settings, params, width, height, batch, tree, tables,
                                jax.random.fold_in(k_pass, 1), np.int32(passes), built)[1]
        if on_batch is not None:
            on_batch(Batch(k, passes, before, tree, data, np.asarray(first)[:, :passes * width * height],
                           np.arange(passes * width * height) % (width * height), extra))
        film = film_ops.accumulate(film_ops.empty_film(width * height), radiance[:, :passes * width * height])
        tree = refine.build(tree)
        image_variance = film_ops.sample_variance(film) / jnp.maximum(film.samples, 1)
        to_image = lambda a: np.asarray(film_ops.to_image(a, width, height))
        out.append(Iteration(tree, to_image(film_ops.mean(film)), to_image(image_variance),
                             float(combine.iteration_variance(film)), passes))
    return out


@jax.jit
def _leaf_alpha(tree, x):
    leaf = sdtree.leaf_index(tree, jnp.nan_to_num(x))[0]
    return jnp.where(jnp.isnan(x[0]), jnp.nan, alpha.selection_probability(tree.payload.theta[leaf])), leaf


def leaf_alpha(tree, x):
    """α = sigmoid(θ) of the leaves holding world points ``x [3, N]`` (NaN where x is), and the leaves."""
    a, leaf = _leaf_alpha(tree, jnp.asarray(x, jnp.float32))
    return np.asarray(a), np.asarray(leaf)


def per_pixel(values, pixel, width, height):
    """Mean of per-path ``values [N]`` over each pixel's paths (NaN values left out)."""
    ok = np.isfinite(values)
    total = np.bincount(pixel[ok], values[ok], width * height)
    count = np.bincount(pixel[ok], minlength=width * height)
    with np.errstate(invalid="ignore"):
        return (total / count).reshape(height, width)


def leaf_of(tree, point):
    """The spatial leaf holding one world point."""
    return int(sdtree.leaf_index(tree, jnp.asarray(point, jnp.float32).reshape(3, 1))[0][0])


def leaf_records(selection, leaf):
    """The usable α-training records of ``leaf``, in training order, as numpy arrays."""
    ok = np.asarray(alpha.usable(selection)) & (np.asarray(selection.leaf) == leaf)
    return alpha.SelectionSamples(*(np.asarray(a)[ok] for a in selection))


REPLAY_CHUNK = 2048


def replay(state, records, loss="kl", rate=alpha.LEARNING_RATE):
    """θ of one leaf after each of its ``records`` (`leaf_records`), trained one at a time by
    `alpha.train` from the leaf's ``state`` (a one-leaf `alpha.LeafState`): the reference's
    cadence, an Adam step whenever the pending weight exceeds 1. Returns ``(θ [n], stepped [n],
    final state)``; ``stepped``: an Adam step was taken at that record."""
    n = len(records.weight)
    chunks = max(1, -(-n // REPLAY_CHUNK))
    records = records._replace(leaf=np.zeros(n, np.int32))     # the one leaf of ``state``
    padded = alpha.SelectionSamples(*(np.pad(np.asarray(a), (0, chunks * REPLAY_CHUNK - n)) for a in records))
    thetas, steps = [], []
    for c in range(chunks):
        part = jax.tree.map(lambda a: jnp.asarray(a[c * REPLAY_CHUNK:(c + 1) * REPLAY_CHUNK]), padded)
        theta, stepped, state = _replay(state, part, loss, rate)
        thetas.append(np.asarray(theta))
        steps.append(np.asarray(stepped))
    return np.concatenate(thetas)[:n], np.concatenate(steps)[:n], state


@partial(jax.jit, static_argnames=("loss", "rate"))
def _replay(state, records, loss, rate):
    def one(st, r):
        st = alpha.train(st, alpha.SelectionSamples(*(jnp.reshape(a, (1,)) for a in r)), loss)
        return st, (st.theta[0], st.adam[0].count[0])

    with _learning_rate(rate):
        st, (theta, count) = jax.lax.scan(one, state, records)
    before = jnp.concatenate([state.adam[0].count, count[:-1]])
    return theta, count > before, st


def leaf_state(tree, leaf):
    """The one-leaf `alpha.LeafState` of ``leaf`` (θ, Adam moments and count, pending sums)."""
    return jax.tree.map(lambda a: a[leaf:leaf + 1], tree.payload)


def objective_scan(records, grid, loss="kl"):
    """The objective of ``records`` at each α of ``grid`` without the L2 term, as a function
    of α and up to a constant: Σ w (F/q)(−log p_final(α)) (KL) or Σ w (F²/q) / p_final(α)
    (variance), over Σ w, then divided by its range (0 at the minimum, 1 at the maximum)."""
    r = jax.tree.map(lambda a: np.asarray(a, np.float64), records)
    p = grid[:, None] * r.p_bsdf[None, :] + (1 - grid[:, None]) * r.p_guide[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        if loss == "kl":
            j = -(r.weight * r.product / r.sample_pdf * np.log(p)).sum(1)
        else:
            j = (r.weight * r.product ** 2 / r.sample_pdf / p).sum(1)
    j = j / r.weight.sum()
    return (j - j.min()) / max(j.max() - j.min(), 1e-300)


def optimum(records, grid, loss="kl"):
    """The α of ``grid`` that minimises `objective_scan` (NaN without records)."""
    if len(records.weight) == 0:
        return np.nan
    return float(grid[np.nanargmin(objective_scan(records, grid, loss))])


def leaf_boxes(tree):
    """The spatial leaves ``[L]`` and their world boxes ``lo [L, 3]``, ``hi [L, 3]``."""
    leaves = np.nonzero(np.asarray(sdtree.is_leaf(tree)))[0]
    lo = np.asarray(tree.cube_lo) + float(tree.cube_size) * np.asarray(tree.s_lo)[:, leaves].T
    hi = np.asarray(tree.cube_lo) + float(tree.cube_size) * np.asarray(tree.s_hi)[:, leaves].T
    return leaves, lo, hi
