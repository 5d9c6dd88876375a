"""Learning the BSDF selection probability α = sigmoid(θ) by gradient descent
(docs/algorithm.md §7).

A direction at a vertex in spatial leaf l is drawn from the mixture
p_final = α p_bsdf + (1 − α) p_guide. The KL divergence D(p_ideal ‖ p_final), with
p_ideal ∝ F = L·f·cos, has the one-sample gradient, for a direction drawn from density q,

    ∂D/∂α ≈ −(F / q) · (p_bsdf − p_guide) / p_final,

which is the gradient of the surrogate  −(F / q) · log p_final(α)  with F / q held fixed.
The variance objective ∫F²/p_final gives  (F² / q) / p_final(α)  likewise. So the objective
below is written as a function of θ, and `jax.grad` of it *is* that estimator
(docs/algorithm.md §7.4); the chain rule through the sigmoid supplies α(1 − α), and the
L2 term 0.005 θ² adds 0.01 θ.

α and 1 − α are formed as exp(log_sigmoid(±θ)), so their derivatives stay accurate where
α rounds to 0 or 1 in float32 (θ near the clamp ±20).
"""
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from .. import backend, vecmath

LOSSES = ("none", "kl", "var")
LEARNING_RATE = 0.01
L2_WEIGHT = 0.01
THETA_LIMIT = 20.0
# Largest per-leaf gradient magnitude passed to Adam; beyond it the second moment would
# overflow float32 (Adam's step hardly depends on the gradient's scale).
MAX_GRADIENT = 1e15
# Leaves trained side by side in one vectorised Adam step of `train` (a step costs about
# the same per leaf at any width, so narrow groups waste least on leaves with few records).
SLOTS = 32
TRAIN_SLICE = 1 << 17   # records sorted by leaf at once in `train`
# An Adam step is taken once a leaf's pending statistical weight exceeds this (the
# reference's batch size 1, compared strictly: one step per 2 records of weight 1).
BATCH_WEIGHT = 1.0
# Records of each leaf looked at per vectorised step of `train`: enough to complete a batch
# of records of weight ≥ ½ (kickstart's) in one step.
WINDOW = 3


class SelectionSamples(NamedTuple):
    """Training data for α: one row per recorded vertex (all ``[N]``)."""
    leaf: jnp.ndarray      # int32 spatial leaf of the vertex
    weight: jnp.ndarray    # statistical weight of the record
    product: jnp.ndarray   # F = L·f·cos (scalar, channel average), ≥ 0
    sample_pdf: jnp.ndarray  # q: density the direction was actually drawn from
    p_bsdf: jnp.ndarray
    p_guide: jnp.ndarray


def selection_probability(theta):
    """α = sigmoid(θ)."""
    return jax.nn.sigmoid(theta)


def mixture_pdf(theta, p_bsdf, p_guide):
    """p_final = α p_bsdf + (1 − α) p_guide, α = sigmoid(θ)."""
    return jnp.exp(jax.nn.log_sigmoid(theta)) * p_bsdf + jnp.exp(jax.nn.log_sigmoid(-theta)) * p_guide


def usable(samples: SelectionSamples):
    """Records that train: F > 0, q > 0, finite, with a positive density under some α."""
    s = samples
    finite = jnp.isfinite(s.product) & jnp.isfinite(s.sample_pdf) & jnp.isfinite(s.p_bsdf) & jnp.isfinite(s.p_guide)
    return finite & (s.product > 0) & (s.sample_pdf > 0) & (s.weight > 0) & (jnp.maximum(s.p_bsdf, s.p_guide) > 0)


def sample_objective(theta, samples: SelectionSamples, loss: str):
    """Per-record surrogate objective at per-record parameters ``theta[N]`` (0 where unusable)."""
    ok = usable(samples)
    q = jnp.where(ok, samples.sample_pdf, 1.0)
    f = jnp.where(ok, samples.product, 0.0)
    p = mixture_pdf(theta, samples.p_bsdf, samples.p_guide)
    p = jnp.where(ok & (p > 0), p, 1.0)
    if loss == "kl":
        value = -jax.lax.stop_gradient(f / q) * jnp.log(p)
    elif loss == "var":
        value = jax.lax.stop_gradient(f * f / q) / p
    else:
        raise ValueError(f"bsdfSamplingFractionLoss '{loss}': choose kl or var")
    return jnp.where(ok, value, 0.0)


def leaf_weights(samples: SelectionSamples, num_leaves: int):
    """Total statistical weight of the usable records of each leaf ``[L]``."""
    w = jnp.where(usable(samples), samples.weight, 0.0)
    return jax.ops.segment_sum(w, samples.leaf, num_segments=num_leaves)


def objective(theta, samples: SelectionSamples, loss: str):
    """Σ_l [ Σ_{i∈l} w_i J_i(θ_l) / Σ_{i∈l} w_i + ½·0.01·θ_l² ] over leaves with records.

    Its gradient with respect to θ_l is leaf l's weight-averaged gradient plus 0.01 θ_l.
    """
    num_leaves = theta.shape[0]
    per_record = sample_objective(theta[samples.leaf], samples, loss) * samples.weight
    total = jax.ops.segment_sum(per_record, samples.leaf, num_segments=num_leaves)
    weight = leaf_weights(samples, num_leaves)
    trained = weight > 0
    averaged = vecmath.divide_where(trained, total, weight)
    return jnp.sum(averaged + jnp.where(trained, 0.5 * L2_WEIGHT * theta * theta, 0.0))


def optimizer():
    """Adam(0.01, β = (0.9, 0.999), ε = 1e-8), applied per leaf (vmapped over θ[L])."""
    return optax.adam(LEARNING_RATE, b1=0.9, b2=0.999, eps=1e-8)


def init_state(num_leaves: int):
    """Per-leaf Adam state: its own step count and moments for every leaf."""
    return jax.vmap(optimizer().init)(jnp.zeros((num_leaves,), jnp.float32))


class LeafState(NamedTuple):
    """The SD-tree's per-leaf payload: θ, its Adam state and the records gathered since the
    leaf's last step (children inherit all of it on a split, as the reference copies its
    optimiser with the D-trees)."""
    theta: jnp.ndarray           # float32 [S]
    adam: Any                    # optax Adam state of every leaf: step counts [S] and moments [S]
    pending_gradient: jnp.ndarray  # float32 [S] Σ w·g of the records not yet stepped on
    pending_weight: jnp.ndarray    # float32 [S] their Σ w


def new_leaf_state(num_leaves: int) -> LeafState:
    """θ = 0 (α = ½), fresh Adam state and nothing pending for ``num_leaves`` spatial nodes."""
    zeros = jnp.zeros((num_leaves,), jnp.float32)
    return LeafState(theta=zeros, adam=init_state(num_leaves), pending_gradient=zeros, pending_weight=zeros)


def step(theta, state, samples: SelectionSamples, loss: str):
    """One Adam step on the whole batch (``state``: the Adam state) for every leaf that has
    usable records; the others keep θ and moments. Returns ``(theta, state, trained[L] bool)``."""
    trained = leaf_weights(samples, theta.shape[0]) > 0
    return (*_adam_step(theta, state, jax.grad(objective)(theta, samples, loss), trained), trained)


def _adam_step(theta, state, grad, trained):
    """Adam on the leaves where ``trained``; θ clamped, the other leaves keep θ and moments."""
    grad = _bounded(grad)
    updates, new_state = jax.vmap(optimizer().update)(grad, state)
    new_theta = jnp.clip(theta + updates, -THETA_LIMIT, THETA_LIMIT)
    keep = lambda new, old: jnp.where(trained.reshape(trained.shape + (1,) * (new.ndim - 1)), new, old)
    return jnp.where(trained, new_theta, theta), jax.tree.map(keep, new_state, state)


def _bounded(grad):
    """Gradients with NaN set to 0 and magnitudes clipped to `MAX_GRADIENT`."""
    return jnp.clip(jnp.where(jnp.isnan(grad), 0.0, grad), -MAX_GRADIENT, MAX_GRADIENT)


def record_gradients(theta, samples: SelectionSamples, loss: str):
    """Per record, ∂/∂θ of J(θ) + ½·0.01·θ² at the record's own ``theta`` (any shape, like
    the samples' fields): the one-sample gradient of docs/algorithm.md §7.4 plus the L2 term."""
    per_record = lambda th: jnp.sum(sample_objective(th, samples, loss) + 0.5 * L2_WEIGHT * th * th)
    return _bounded(jax.grad(per_record)(theta))


def _stable_order(key, num_keys: int):
    """``argsort(key)``, stable, for keys in [0, num_keys): as one sort of uint32 words
    (key << b) | index where both fit in 32 bits (6x faster on CPU than a two-array sort)."""
    n = key.shape[0]
    index_bits = max(1, (n - 1).bit_length())
    if (num_keys - 1).bit_length() + index_bits > 32:
        return jnp.argsort(key, stable=True)
    packed = (key.astype(jnp.uint32) << index_bits) | jnp.arange(n, dtype=jnp.uint32)
    return (jnp.sort(packed) & jnp.uint32((1 << index_bits) - 1)).astype(jnp.int32)


def train(state: LeafState, samples: SelectionSamples, loss: str) -> LeafState:
    """Train on a batch's records at the reference's cadence (its ``AdamOptimizer.append``).

    Each leaf takes its usable records in order, adding w·g (g: `record_gradients` at the
    leaf's current θ) and w to its pending sums; once the pending weight exceeds
    `BATCH_WEIGHT` it takes one Adam step on Σ w·g / Σ w and starts again from zero (records
    of weight 1: a step per 2 records, of weight ½: per 3). What is still pending at the end
    of the batch stays in the state for the next one.

    Vectorised, the records are grouped by leaf and the leaves that have records ordered by
    their count, busiest first, then trained ``SLOTS`` at a time: a vectorised step looks at
    the next `WINDOW` records of every leaf of the group, consumes them up to the one that
    completes a batch, and steps where one did. A group runs for its busiest leaf's steps
    (which the S-tree's split rule keeps to a few thousand per pass), so the work is about
    SLOTS x (steps of the busiest leaf of each group). What differs from the reference is
    only that a batch's directions were all drawn with the α of the batch's start. More than
    ``TRAIN_SLICE`` records are packed usable ones first (most records of a pass are not:
    no light found, or no vertex) and trained slice after slice, the slices without usable
    records skipped (sorting them all at once costs more than proportionally on the CPU).
    """
    n = samples.leaf.shape[0]
    if n <= TRAIN_SLICE:
        return _train_slice(state, samples, loss)
    ok = usable(samples)
    slices = -(-n // TRAIN_SLICE)
    # usable records first, in record order; a slice gathers its own (past the usable ones,
    # the padding repeats record 0, unusable or already trained: it is marked unusable)
    order = jnp.pad(vecmath.live_first(ok), (0, slices * TRAIN_SLICE - n))
    live = jnp.sum(ok)

    def trained(st, index):
        at = jax.lax.dynamic_slice_in_dim(order, index * TRAIN_SLICE, TRAIN_SLICE)
        records = jax.tree.map(lambda a: backend.take(a, at), samples)
        beyond = index * TRAIN_SLICE + jnp.arange(TRAIN_SLICE) >= live
        return _train_slice(st, records._replace(weight=jnp.where(beyond, 0.0, records.weight)), loss)

    def one(st, index):
        return jax.lax.cond(index * TRAIN_SLICE < live, trained, lambda st, _: st, st, index), None

    return jax.lax.scan(one, state, jnp.arange(slices))[0]


def _pack(fields):
    """``[SLOTS]`` arrays of 32-bit types as the rows of one float32 array (integers by their
    bits): a training step's whole state as one loop-carried array, so that XLA on CPU writes
    it with few kernels (it runs each carried array's update as a kernel of its own)."""
    return jnp.stack([jax.lax.bitcast_convert_type(f, jnp.float32) for f in fields])


def _unpack(packed, like):
    """The arrays `_pack` packed, with the dtypes of ``like``."""
    return [jax.lax.bitcast_convert_type(row, f.dtype) for row, f in zip(packed, like)]


def _train_slice(state: LeafState, samples: SelectionSamples, loss: str) -> LeafState:
    """`train` on records sorted at once."""
    num_leaves, num_records = state.theta.shape[0], samples.leaf.shape[0]
    ok = usable(samples)
    key = jnp.where(ok, samples.leaf, num_leaves)           # unusable records sort last
    order = _stable_order(key, num_leaves + 1)
    # the float fields as one [5, N] table: XLA on CPU copies separate large loop-invariant
    # arrays into the loop below on every step (measured 5x slower per step)
    table = jnp.stack(samples[1:])[:, order]
    counts = jax.ops.segment_sum(ok.astype(jnp.int32), samples.leaf, num_segments=num_leaves)
    starts = jnp.cumsum(counts) - counts
    groups = -(-num_leaves // SLOTS)
    busiest = jnp.pad(jnp.argsort(-counts, stable=True), (0, groups * SLOTS - num_leaves),
                      constant_values=num_leaves)           # padding lanes: no leaf
    get = lambda a, leaves: a.at[leaves].get(mode="fill", fill_value=0)
    ahead = jnp.arange(WINDOW)[:, None]

    def group(g, state):
        leaves = jax.lax.dynamic_slice_in_dim(busiest, g * SLOTS, SLOTS)
        count, start = get(counts, leaves), get(starts, leaves)

        def one(packed):
            *fields, taken = _unpack(packed, like)
            st = jax.tree.unflatten(treedef, fields)
            present = taken + ahead < count                  # [WINDOW, SLOTS]
            index = jnp.minimum(start + taken + ahead, num_records - 1)
            window = SelectionSamples(jnp.broadcast_to(leaves, index.shape), *table[:, index])
            w = jnp.where(present, window.weight, 0.0)
            grad = record_gradients(jnp.broadcast_to(st.theta, index.shape), window, loss)
            weight = st.pending_weight + jnp.cumsum(w, axis=0)
            full = present & (weight > BATCH_WEIGHT)
            stepped = jnp.any(full, axis=0)
            used = jnp.where(stepped, jnp.argmax(full, axis=0) + 1, jnp.sum(present, axis=0))
            within = ahead < used
            gradient = st.pending_gradient + jnp.sum(jnp.where(within, w * grad, 0.0), axis=0)
            weight = st.pending_weight + jnp.sum(jnp.where(within, w, 0.0), axis=0)
            theta, adam = _adam_step(st.theta, st.adam, gradient / jnp.where(stepped, weight, 1.0), stepped)
            st = LeafState(theta, adam, jnp.where(stepped, 0.0, gradient), jnp.where(stepped, 0.0, weight))
            return _pack([*jax.tree.leaves(st), taken + used])

        local = jax.tree.map(lambda a: get(a, leaves), state)
        fields, treedef = jax.tree.flatten(local)
        like = [*fields, jnp.zeros(SLOTS, jnp.int32)]
        packed = jax.lax.while_loop(lambda c: jnp.any(_unpack(c, like)[-1] < count), one, _pack(like))
        local = jax.tree.unflatten(treedef, _unpack(packed, like)[:-1])
        return jax.tree.map(lambda a, b: a.at[leaves].set(b, mode="drop"), state, local)

    trained_leaves = jnp.sum(counts > 0)
    return jax.lax.fori_loop(0, (trained_leaves + SLOTS - 1) // SLOTS, group, state)
