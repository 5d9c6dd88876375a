"""Refinement between iterations (docs/algorithm.md §3), inside the fixed capacities.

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

from .. import vecmath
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
    return _refine(tree, np.float32(thr), np.float32(d_tree_threshold))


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


REBUILD_CHUNK = 1 << 12   # nodes of one level handled per step of `rebuild_dtrees`


class _Rebuild(NamedTuple):
    """The building pool under construction (`rebuild_dtrees`), padded by one chunk: per
    node its children, parent slot, depth and corner, the sampling node it copies (``ref``,
    -1: none) with that node's quadrant sums and total, the nodes in use and the nodes that
    did not fit."""
    child: jnp.ndarray
    up: jnp.ndarray
    depth: jnp.ndarray
    corner: jnp.ndarray
    ref: jnp.ndarray
    ref_sums: jnp.ndarray
    total: jnp.ndarray
    count: jnp.ndarray
    dropped: jnp.ndarray


def _grow(samp, rho, chunk, lvl, lo, hi, st: _Rebuild) -> _Rebuild:
    """Quadrants of nodes [lo, lo + chunk) ∩ [lo, hi) at depth ``lvl`` whose energy fraction
    exceeds ``rho`` get children, copies of the sampling node's (or a quarter of the sums)."""
    d_cap, cap = samp.child.shape[0], st.child.shape[0]
    slot = jnp.tile(jnp.arange(4, dtype=jnp.int32), chunk)
    slot_offset = jnp.stack([slot & 1, slot >> 1]).astype(jnp.float32)   # quadrant corners, in sides
    parent = lo + jnp.repeat(jnp.arange(chunk, dtype=jnp.int32), 4)
    rows = lambda a: jax.lax.dynamic_slice_in_dim(a, lo, chunk)
    c_ref, c_sums, c_total = rows(st.ref), rows(st.ref_sums), rows(st.total)
    frac = vecmath.divide_where(c_total[:, None] > 0, c_sums, c_total[:, None], jnp.float32(0.25) ** lvl)
    want = (parent < hi) & (frac.reshape(-1) > rho)
    new = st.count + jnp.cumsum(want).astype(jnp.int32) - 1
    ok = want & (new < d_cap)
    tgt = jnp.where(ok, new, cap)
    rp = jnp.repeat(c_ref, 4)
    rc = jnp.where(rp >= 0, samp.child[jnp.maximum(rp, 0), slot], -1)
    new_sums = jnp.where((rc >= 0)[:, None], samp.sums[jnp.maximum(rc, 0)],
                         (0.25 * c_sums.reshape(-1))[:, None])
    c_child = jnp.where(ok, new, rows(st.child).reshape(-1)).reshape(chunk, 4)
    parent_corner = jnp.repeat(jax.lax.dynamic_slice_in_dim(st.corner, lo, chunk, axis=1), 4, axis=1)
    return _Rebuild(
        child=jax.lax.dynamic_update_slice_in_dim(st.child, c_child, lo, 0),
        up=st.up.at[tgt].set(4 * parent + slot, mode="drop"),
        depth=st.depth.at[tgt].set(lvl + 1, mode="drop"),
        corner=st.corner.at[:, tgt].set(parent_corner + slot_offset * vecmath.pow2(-lvl), mode="drop"),
        ref=st.ref.at[tgt].set(rc, mode="drop"),
        ref_sums=st.ref_sums.at[tgt].set(new_sums, mode="drop"),
        total=st.total.at[tgt].set(jnp.repeat(c_total, 4), mode="drop"),
        count=st.count + jnp.sum(ok).astype(jnp.int32),
        dropped=st.dropped + jnp.sum(want & ~ok).astype(jnp.int32))


def rebuild_dtrees(tree, rho):
    """Building D-trees from the sampling ones by the energy-fraction rule: ``(tree, dropped)``.

    New nodes are numbered level by level, so a level's nodes are one index range
    ``[lo, hi)``; each level is handled in steps of `REBUILD_CHUNK` of its nodes (`_grow`),
    and the cost follows the nodes in use, not the capacity."""
    samp = tree.sampling
    d_cap = samp.child.shape[0]
    chunk = min(REBUILD_CHUNK, d_cap)
    leaf = is_leaf(tree)
    rank = (jnp.cumsum(leaf) - 1).astype(jnp.int32)
    r = jnp.where(leaf, rank, d_cap)
    src_sums = samp.sums[tree.samp_root]
    cap = d_cap + chunk     # padded so that a chunk read at the end stays in bounds
    st = _Rebuild(child=jnp.full((cap, 4), -1, jnp.int32), up=jnp.full((cap,), -1, jnp.int32),
                  depth=jnp.zeros((cap,), jnp.int32).at[r].set(1, mode="drop"),
                  corner=jnp.zeros((2, cap), jnp.float32),
                  ref=jnp.full((cap,), -1, jnp.int32).at[r].set(tree.samp_root, mode="drop"),
                  ref_sums=jnp.zeros((cap, 4), jnp.float32).at[r].set(src_sums, mode="drop"),
                  total=jnp.zeros((cap,), jnp.float32).at[r].set(jnp.sum(src_sums, axis=1), mode="drop"),
                  count=jnp.sum(leaf).astype(jnp.int32), dropped=jnp.int32(0))

    def level(lvl, carry):
        lo, st = carry
        hi = st.count                    # the nodes at depth lvl are [lo, count)
        steps = (hi - lo + chunk - 1) // chunk
        st = jax.lax.fori_loop(0, steps, lambda j, st: _grow(samp, rho, chunk, lvl, lo + j * chunk, hi, st), st)
        return hi, st

    _, st = jax.lax.fori_loop(1, MAX_DIR_DEPTH, level, (jnp.int32(0), st))
    pool = DTreePool(child=st.child[:d_cap], sums=jnp.zeros((d_cap, 4), jnp.float32), up=st.up[:d_cap],
                     depth=st.depth[:d_cap], corner=st.corner[:, :d_cap], count=st.count)
    return tree._replace(building=pool, build_root=jnp.where(leaf, rank, 0)), st.dropped


LEVEL_CHUNK = 1 << 12   # nodes of one level handled per step of `_per_level`


def _per_level(pool, first, last, update, sums):
    """``sums`` after ``update(nodes, sums)`` for the nodes of each depth lvl = first,
    …, last (either direction), ``LEVEL_CHUNK`` nodes ``[chunk]`` at a time (beyond the level:
    the index ``d_cap``). A building pool's nodes in use are numbered level by level
    (`rebuild_dtrees`), so each level is one index range and the cost follows the nodes in
    use, not the capacity."""
    d_cap = pool.child.shape[0]
    chunk = min(LEVEL_CHUNK, d_cap)
    key = jnp.where(jnp.arange(d_cap) < pool.count, pool.depth, MAX_DIR_DEPTH + 1)
    starts = jnp.searchsorted(key, jnp.arange(MAX_DIR_DEPTH + 2), side="left").astype(jnp.int32)
    step = 1 if last >= first else -1

    def level(i, sums):
        lvl = first + step * i
        lo, hi = starts[lvl], starts[lvl + 1]

        def part(j, sums):
            nodes = lo + j * chunk + jnp.arange(chunk, dtype=jnp.int32)
            return update(jnp.where(nodes < hi, nodes, d_cap), sums)

        return jax.lax.fori_loop(0, (hi - lo + chunk - 1) // chunk, part, sums)

    return jax.lax.fori_loop(0, abs(last - first) + 1, level, sums)


@jax.jit
def push_down(pool):
    """Spread the energy held by inner quadrants (splat's box filter leaves a wholly covered
    quadrant's share there) uniformly over their subtrees: top down, each of a child node's
    four quadrants gets ¼ of its parent quadrant's sum. Returns the pool with all energy in
    leaf quadrants (inner quadrants 0); the total is unchanged."""
    def inherit(nodes, sums):
        parent = pool.up.at[nodes].get(mode="fill", fill_value=-1)
        pending = jnp.where(parent >= 0, sums.reshape(-1)[jnp.maximum(parent, 0)], 0.0)
        return sums.at[nodes].add(jnp.broadcast_to(0.25 * pending[:, None], (nodes.shape[0], 4)),
                                  mode="drop")

    sums = _per_level(pool, 2, MAX_DIR_DEPTH, inherit, pool.sums)
    return pool._replace(sums=jnp.where(pool.child >= 0, 0.0, sums))


@jax.jit
def build(tree):
    """Sum the building trees up to their roots (after `push_down`); they become the
    sampling trees."""
    pool = push_down(tree.building)
    d_cap = pool.child.shape[0]

    def sum_up(nodes, sums):                # a node's total goes to its parent quadrant
        parent = pool.up.at[nodes].get(mode="fill", fill_value=-1)
        total = jnp.sum(sums.at[nodes].get(mode="fill", fill_value=0.0), axis=1)
        tgt = jnp.where(parent >= 0, parent, 4 * d_cap)
        return sums.reshape(-1).at[tgt].set(total, mode="drop").reshape(d_cap, 4)

    sums = _per_level(pool, MAX_DIR_DEPTH, 2, sum_up, pool.sums)
    return tree._replace(sampling=pool._replace(sums=sums), samp_root=tree.build_root,
                         samp_weight=tree.build_weight)
