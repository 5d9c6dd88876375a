"""Refinement between iterations (PPG-SPEC §2), inside the fixed capacities.

``refine`` ("before each iteration", the reference's ``resetSDTree``):

1. S-tree: every leaf whose building weight exceeds c · sqrt(2^k · sppPerPass / 4)
   (truncated to an integer as in the reference) splits; both children copy the parent's
   D-trees (they share the read-only sampling tree) and payload rows, and get half its
   building weight. Rounds repeat until no leaf is over the threshold. The children of the
   j-th splitting leaf of a round are allocated at ``s_count + 2 j`` (prefix sum); leaves
   that no longer fit stay leaves (``spatial_overflow``), as do leaves at
   :data:`~jaxppg.guiding.sdtree.MAX_SPATIAL_DEPTH` (``depth_limited``).
2. D-trees: every leaf's building tree is rebuilt from its sampling tree, level by level for
   all leaves at once. A quadrant at node depth d < 20 gets a child node when its energy
   fraction f = sum / (the tree's total) exceeds ρ; for an empty tree f = 4^-d. A new node
   that copies a sampling node takes that node's quadrant sums for the next level; a node
   below a sampling leaf quadrant of energy s gets s / 4 in each quadrant (so energetic leaf
   quadrants refine several levels at once). New nodes are numbered by prefix sums in
   breadth-first order, so when the pool is full the deepest level is cut, across all leaves
   (``dir_overflow``, ``dir_dropped``). Then all building sums and weights are zero.

``build`` ("after each iteration"): interior quadrant sums become the sums of their child
nodes (deepest level first) and the building trees, roots and weights become the sampling
ones. The building pool is left as it is (``refine`` overwrites it).
"""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .sdtree import MAX_DIR_DEPTH, MAX_SPATIAL_DEPTH, DTreePool, is_leaf


class RefineStats(NamedTuple):
    """What ``refine`` did (device scalars)."""
    threshold: jax.Array         # float32 spatial split threshold used
    splits: jax.Array            # int32 leaves split
    spatial_overflow: jax.Array  # bool a leaf over the threshold found no room
    depth_limited: jax.Array     # int32 leaves over the threshold at the maximum depth
    leaves: jax.Array            # int32 spatial leaves after refinement
    spatial_nodes: jax.Array     # int32 spatial nodes in use
    dir_nodes: jax.Array         # int32 building D-tree nodes in use
    dir_overflow: jax.Array      # bool some quadrant could not be subdivided for lack of room
    dir_dropped: jax.Array       # int32 quadrants left unsubdivided for lack of room


def split_threshold(iteration_k, spp_per_pass, s_tree_threshold):
    """The reference's ``(size_t)(sqrt(2^k · sppPerPass / 4) · sTreeThreshold)``."""
    return float(np.floor(np.sqrt(2.0 ** iteration_k * spp_per_pass / 4.0) * s_tree_threshold))


def refine(tree, iteration_k, spp_per_pass, s_tree_threshold=4000.0, d_tree_threshold=0.01):
    """Split the S-tree, rebuild the building D-trees and reset them: ``(tree, RefineStats)``.

    ``iteration_k`` (the iteration about to be rendered, as the reference's ``m_iter``),
    ``spp_per_pass`` and the thresholds are Python numbers: the split threshold is computed
    on the host like the reference's; the rest is one jitted call."""
    thr = split_threshold(iteration_k, spp_per_pass, s_tree_threshold)
    return _refine(tree, jnp.float32(thr), jnp.float32(d_tree_threshold))


@jax.jit
def _refine(tree, thr, rho):
    tree, splits, s_over = split_leaves(tree, thr)
    tree, d_dropped = rebuild_dtrees(tree, rho)
    leaf = is_leaf(tree)
    stats = RefineStats(
        threshold=thr, splits=splits, spatial_overflow=s_over,
        depth_limited=jnp.sum(_over(tree, thr, leaf)
                              & (tree.s_depth >= MAX_SPATIAL_DEPTH)).astype(jnp.int32),
        leaves=jnp.sum(leaf).astype(jnp.int32), spatial_nodes=tree.s_count,
        dir_nodes=tree.building.count, dir_overflow=d_dropped > 0, dir_dropped=d_dropped)
    return tree._replace(build_weight=jnp.zeros_like(tree.build_weight)), stats


def _over(tree, thr, leaf):
    return leaf & (tree.build_weight > thr)


def split_leaves(tree, thr):
    """Split leaves over ``thr`` until none is: ``(tree, splits, overflow)``."""
    s_cap = tree.s_child.shape[0]
    idx = jnp.arange(s_cap, dtype=jnp.int32)

    def body(st):
        t, splits, overflow, _ = st
        want = _over(t, thr, is_leaf(t)) & (t.s_depth < MAX_SPATIAL_DEPTH)
        rank = jnp.cumsum(want) - 1
        c0 = t.s_count + 2 * rank
        can = want & (c0 + 2 <= s_cap)
        t0 = jnp.where(can, c0, s_cap)
        t1 = jnp.where(can, c0 + 1, s_cap)
        axis = t.s_depth % 3
        sel = jnp.arange(3)[:, None] == axis[None, :]
        mid = 0.5 * (t.s_lo + t.s_hi)
        hi0 = jnp.where(sel, mid, t.s_hi)
        lo1 = jnp.where(sel, mid, t.s_lo)

        def pair(a, v0, v1):
            return a.at[..., t0].set(v0, mode="drop").at[..., t1].set(v1, mode="drop")

        def copy(a):
            return a.at[t0].set(a, mode="drop").at[t1].set(a, mode="drop")

        half = 0.5 * t.build_weight
        t = t._replace(
            s_child=pair(jnp.where(can, c0, t.s_child), -1, -1),
            s_parent=pair(t.s_parent, idx, idx),
            s_depth=pair(t.s_depth, t.s_depth + 1, t.s_depth + 1),
            s_lo=pair(t.s_lo, t.s_lo, lo1),
            s_hi=pair(t.s_hi, hi0, t.s_hi),
            s_count=t.s_count + 2 * jnp.sum(can).astype(jnp.int32),
            samp_root=copy(t.samp_root), build_root=copy(t.build_root),
            samp_weight=copy(t.samp_weight), build_weight=pair(t.build_weight, half, half),
            payload=jax.tree.map(copy, t.payload))
        return t, splits + jnp.sum(can).astype(jnp.int32), overflow | jnp.any(want & ~can), jnp.any(can)

    tree, splits, overflow, _ = jax.lax.while_loop(
        lambda st: st[3], body, (tree, jnp.int32(0), jnp.bool_(False), jnp.bool_(True)))
    return tree, splits, overflow


def rebuild_dtrees(tree, rho):
    """Building D-trees from the sampling ones by the energy-fraction rule: ``(tree, dropped)``."""
    samp = tree.sampling
    d_cap = samp.child.shape[0]
    leaf = is_leaf(tree)
    rank = (jnp.cumsum(leaf) - 1).astype(jnp.int32)
    build_root = jnp.where(leaf, rank, 0)
    r = jnp.where(leaf, rank, d_cap)
    src_sums = samp.sums[tree.samp_root]
    ref = jnp.full((d_cap,), -1, jnp.int32).at[r].set(tree.samp_root, mode="drop")
    ref_sums = jnp.zeros((d_cap, 4), jnp.float32).at[r].set(src_sums, mode="drop")
    total = jnp.zeros((d_cap,), jnp.float32).at[r].set(jnp.sum(src_sums, axis=1), mode="drop")
    depth = jnp.zeros((d_cap,), jnp.int32).at[r].set(1, mode="drop")
    child = jnp.full((d_cap, 4), -1, jnp.int32)
    up = jnp.full((d_cap,), -1, jnp.int32)
    count = jnp.sum(leaf).astype(jnp.int32)
    flat = jnp.arange(4 * d_cap, dtype=jnp.int32)
    parent, slot = flat // 4, flat % 4

    def level(lvl, st):
        child, up, depth, ref, ref_sums, total, count, dropped = st
        frac = jnp.where(total[:, None] > 0,
                         ref_sums / jnp.where(total > 0, total, 1.0)[:, None],
                         jnp.float32(0.25) ** lvl)
        want = ((depth == lvl)[:, None] & (frac > rho)).reshape(-1)
        new = count + jnp.cumsum(want).astype(jnp.int32) - 1
        ok = want & (new < d_cap)
        tgt = jnp.where(ok, new, d_cap)
        rp = ref[parent]
        rc = jnp.where(rp >= 0, samp.child[jnp.maximum(rp, 0), slot], -1)
        c_sums = jnp.where((rc >= 0)[:, None], samp.sums[jnp.maximum(rc, 0)],
                           (0.25 * ref_sums.reshape(-1))[:, None])
        child = jnp.where(ok, new, child.reshape(-1)).reshape(d_cap, 4)
        up = up.at[tgt].set(flat, mode="drop")
        depth = depth.at[tgt].set(lvl + 1, mode="drop")
        ref = ref.at[tgt].set(rc, mode="drop")
        ref_sums = ref_sums.at[tgt].set(c_sums, mode="drop")
        total = total.at[tgt].set(total[parent], mode="drop")
        count = count + jnp.sum(ok).astype(jnp.int32)
        dropped = dropped + jnp.sum(want & ~ok).astype(jnp.int32)
        return child, up, depth, ref, ref_sums, total, count, dropped

    st = (child, up, depth, ref, ref_sums, total, count, jnp.int32(0))
    child, up, depth, _, _, _, count, dropped = jax.lax.fori_loop(1, MAX_DIR_DEPTH, level, st)
    pool = DTreePool(child=child, sums=jnp.zeros((d_cap, 4), jnp.float32), up=up, depth=depth,
                     count=count)
    return tree._replace(building=pool, build_root=build_root), dropped


@jax.jit
def build(tree):
    """Sum the building trees up to their roots; they become the sampling trees."""
    pool = tree.building
    d_cap = pool.child.shape[0]

    def level(j, sums):
        lvl = MAX_DIR_DEPTH - j          # child depth, deepest first
        tgt = jnp.where(pool.depth == lvl, pool.up, 4 * d_cap)
        tgt = jnp.where(tgt >= 0, tgt, 4 * d_cap)
        return sums.reshape(-1).at[tgt].set(jnp.sum(sums, axis=1), mode="drop").reshape(d_cap, 4)

    sums = jax.lax.fori_loop(0, MAX_DIR_DEPTH - 1, level, pool.sums)
    return tree._replace(sampling=pool._replace(sums=sums), samp_root=tree.build_root,
                         samp_weight=tree.build_weight)
