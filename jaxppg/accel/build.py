"""Host-side BVH construction: binned SAH (Wald 2007) into flattened, threaded arrays.

A node with ``n`` triangles and box surface area ``A`` is split along the axis and bin
boundary (``BINS`` equal-width bins of the centroid bounds per axis) minimising

    C_split = C_TRAV + (A_L n_L + A_R n_R) / A.

A node becomes a leaf when ``n <= leaf_size`` (4 by default: a leaf of ``c`` triangles
costs ``c`` traversal steps and no box test of its own; leaves of 1, 4 and 8 are compared
in ``benchmarks/traversal.py --full``). Nodes of at most ``SMALL`` = 8 triangles are split at the
centroid median of their widest axis, as are nodes whose centroids coincide: numpy costs
~0.3 ms per binned split (measured on ~5k triangles: SAH down to 8 rather than 16 triangles
traces bounce rays ~7% faster and builds in 0.35 s instead of 0.26 s; down to 4 is no faster).

Layout: nodes in depth-first order with the first child at ``i + 1`` and a *miss link*
``skip[i]`` = the first node after ``i``'s subtree (``M`` = done). Traversal is then
stackless: at node ``i``, a ray that hits its box goes to ``i + 1`` (interior) and otherwise,
or after testing a leaf's triangles, to ``skip[i]``. Optionally eight such layouts, one per
sign pattern of the ray direction, put the nearer child first (front-to-back order). Leaves own the contiguous range
``[first, first + count)`` of the reordered triangles; interior nodes have ``count = 0``.

On the device (:func:`node_rows`) every node is one row of 16 floats: an interior node's
box, or one triangle's affine rows (a leaf of ``c`` triangles becomes ``c`` consecutive
rows, each linked to the next), so a traversal step gathers one row per packet.
"""
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from . import triangle
from .traverse import Accel

BINS = 16
C_TRAV = 1.0
SMALL = 8


class FlatTree(NamedTuple):
    """Host arrays of a threaded BVH over ``T`` triangles with ``M`` nodes, stored in ``K``
    depth-first layouts (see :func:`build_tree`); node fields are ``[K, M, ...]``."""
    lo: np.ndarray      # float32 [K, M, 3] box min
    hi: np.ndarray      # float32 [K, M, 3] box max
    skip: np.ndarray    # int32 [K, M] miss link
    first: np.ndarray   # int32 [K, M] first triangle of a leaf
    count: np.ndarray   # int32 [K, M] triangles in a leaf, 0 for interior nodes
    order: np.ndarray   # int64 [T] triangle order: position k holds input triangle order[k]


def _area(lo, hi):
    e = np.maximum(hi - lo, 0.0)
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


def _best_split(tlo, thi, cen):
    """``(cost, axis, threshold)`` of the best binned SAH split, cost ``inf`` if none.

    All three axes at once: bin ``axis * BINS + b`` collects the triangles whose centroid
    falls in bin ``b`` of that axis.
    """
    n = len(cen)
    cmin, cmax = cen.min(0), cen.max(0)
    ext = cmax - cmin
    scale = np.where(ext > 0, BINS / np.where(ext > 0, ext, 1.0), 0.0)
    b = np.minimum(((cen - cmin) * scale).astype(np.int64), BINS - 1) + BINS * np.arange(3)
    flat = b.ravel()
    cnt = np.bincount(flat, minlength=3 * BINS).reshape(3, BINS)
    blo = np.full((3 * BINS, 3), np.inf)
    bhi = np.full((3 * BINS, 3), -np.inf)
    np.minimum.at(blo, flat, np.repeat(tlo, 3, axis=0))
    np.maximum.at(bhi, flat, np.repeat(thi, 3, axis=0))
    blo, bhi = blo.reshape(3, BINS, 3), bhi.reshape(3, BINS, 3)
    # Left side = bins [0, k], right side = bins (k, BINS).
    llo, lhi = np.minimum.accumulate(blo, 1), np.maximum.accumulate(bhi, 1)
    rlo = np.minimum.accumulate(blo[:, ::-1], 1)[:, ::-1]
    rhi = np.maximum.accumulate(bhi[:, ::-1], 1)[:, ::-1]
    nl = np.cumsum(cnt, 1)[:, :-1]
    nr = n - nl
    area = max(_area(tlo.min(0), thi.max(0)), 1e-300)
    sides = _area(llo[:, :-1], lhi[:, :-1]) * nl + _area(rlo[:, 1:], rhi[:, 1:]) * nr
    cost = C_TRAV + sides / area
    cost = np.where((nl > 0) & (nr > 0), cost, np.inf)
    axis, k = np.unravel_index(int(np.argmin(cost)), cost.shape)
    thr = cmin[axis] + (k + 1) / scale[axis] if scale[axis] else 0.0
    return float(cost[axis, k]), int(axis), thr


def build_tree(p0, p1, p2, leaf_size=1, layouts=8):
    """Binned-SAH BVH over triangles ``p0, p1, p2 [T, 3]`` (T >= 1) as a :class:`FlatTree`.

    Layout ``k`` (``layouts`` = 1 or 8) is ordered for rays whose direction has negative
    components on the axes of the set bits of ``k``: at a node split along axis ``a`` it
    places the upper child first iff bit ``a`` is set, so a stackless traversal in that
    layout meets the nearer child first and closest hits cull the farther one sooner.
    """
    tri = np.stack([p0, p1, p2]).astype(np.float64)           # [3, T, 3]
    tlo, thi = tri.min(0), tri.max(0)
    cen = 0.5 * (tlo + thi)
    lo, hi, lower, upper, axes, first, count = [], [], [], [], [], [], []
    order = []
    stack = [(np.arange(tri.shape[1]), -1, False)]           # (triangles, parent, is upper)
    while stack:
        idx, parent, is_upper = stack.pop()
        node = len(lo)
        if parent >= 0:
            (upper if is_upper else lower)[parent] = node
        lo.append(tlo[idx].min(0))
        hi.append(thi[idx].max(0))
        lower.append(-1)
        upper.append(-1)
        n = len(idx)
        if n <= leaf_size:
            axes.append(0)
            first.append(len(order))
            count.append(n)
            order.extend(idx.tolist())
            continue
        cost, axis, thr = (_best_split(tlo[idx], thi[idx], cen[idx]) if n > SMALL
                           else (np.inf, 0, 0.0))
        if np.isfinite(cost):
            below = cen[idx, axis] < thr
            left, rest = idx[below], idx[~below]
        else:                       # small node or coincident centroids: median split
            c = cen[idx]
            axis = int(np.argmax(c.max(0) - c.min(0)))
            srt = idx[np.argsort(c[:, axis], kind="stable")]
            left, rest = srt[: n // 2], srt[n // 2:]
        axes.append(axis)
        first.append(0)
        count.append(0)
        stack.append((rest, node, True))
        stack.append((left, node, False))
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    first, count = np.asarray(first, np.int32), np.asarray(count, np.int32)
    flat = [_thread(k, lower, upper, axes, count) for k in range(layouts)]
    pos = np.stack([f[0] for f in flat])                      # [K, M] node at each position
    skip = np.stack([f[1] for f in flat]).astype(np.int32)
    return FlatTree(lo[pos], hi[pos], skip, first[pos], count[pos], np.asarray(order))


def _thread(k, lower, upper, axes, count):
    """Depth-first order of layout ``k`` (node ids by position) and its miss links."""
    m = len(count)
    seq = []
    stack = [0]
    while stack:
        node = stack.pop()
        seq.append(node)
        if count[node] == 0:
            near, far = ((upper[node], lower[node]) if (k >> axes[node]) & 1
                         else (lower[node], upper[node]))
            stack += [far, near]                              # near child at position i + 1
    at = np.empty(m, np.int64)
    at[seq] = np.arange(m)
    skip = np.full(m, m, np.int64)
    # The near child's miss link is the far child; the far child inherits its parent's.
    # Parents precede children, so one pass in position order fills every link.
    for i, node in enumerate(seq):
        if count[node] == 0:
            far = at[upper[node]] if at[upper[node]] != i + 1 else at[lower[node]]
            skip[i + 1] = far
            skip[far] = skip[i]
    return np.asarray(seq), skip


def node_rows(tree, tris):
    """``float32 [K (M' + 1), 16]`` device rows of ``tree`` (``K`` layouts of ``M'`` node rows
    and a done row; ``tris``: the :func:`triangle.affine_rows` in tree order).

    Interior node: box ``lo`` (columns 0-2), ``hi`` (3-5), zeros. Leaf: one row per triangle,
    its 14 columns that `triangle.intersect` reads (`triangle.TEST_COLUMNS`). Columns 14 and 15
    hold int32 bit patterns: the row to go to after a missed box or a tested triangle, and
    the triangle index (-1 for an interior node). Row ``M'`` is where traversal ends: a
    triangle row of zeros (its plane test never passes) linked to itself, so a finished
    packet needs no mask.
    """
    layouts = []
    for k in range(tree.skip.shape[0]):
        count, first = tree.count[k], tree.first[k]
        width = np.maximum(count, 1)
        start = np.concatenate([[0], np.cumsum(width)])        # start[M] = M' (done)
        rows = np.zeros((start[-1] + 1, triangle.ROWS), np.float32)
        ints = rows.view(np.int32)
        ints[-1, 14] = start[-1]                # the done row: never hits, links to itself
        inner = np.flatnonzero(count == 0)
        rows[start[inner], :3] = tree.lo[k, inner]
        rows[start[inner], 3:6] = tree.hi[k, inner]
        ints[start[inner], 14] = start[tree.skip[k, inner]]
        ints[start[inner], 15] = -1
        leaves = np.flatnonzero(count > 0)
        c = count[leaves]
        node = np.repeat(leaves, c)                             # the leaf of each row
        j = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)  # its triangle in the leaf
        r = start[node] + j
        rows[r, :triangle.TEST_COLUMNS] = tris[first[node] + j, :triangle.TEST_COLUMNS]
        ints[r, 14] = r + 1                  # a leaf's miss link is the next position too
        ints[r, 15] = first[node] + j
        layouts.append(rows)
    return np.concatenate(layouts)


BRUTE_MAX_TRIS = 512  # measured crossover of brute force vs BVH (benchmarks/traversal.py)


def degenerate(p0, p1, p2):
    """``bool [T]``: zero area (in float64) or a non-finite vertex; such triangles never hit."""
    p0, p1, p2 = (np.asarray(p, np.float64) for p in (p0, p1, p2))
    n = np.cross(p1 - p0, p2 - p0)
    finite = np.isfinite(p0).all(1) & np.isfinite(p1).all(1) & np.isfinite(p2).all(1)
    return ~finite | ~(np.abs(np.nan_to_num(n)).max(1) > 0)


def build_bvh(p0, p1, p2, method=None, unroll=8, leaf_size=4, layouts=1, packet=8,
              slot_div=16, refill=12):
    """Build the :class:`~jaxppg.accel.traverse.Accel` of triangles ``p0, p1, p2 [T, 3]``.

    ``method``: ``"brute"``, ``"bvh"`` or ``None`` (brute force up to ``BRUTE_MAX_TRIS``
    triangles). Returns ``(accel, order)``: hits report ``prim = k`` for input triangle
    ``order[k]``. Degenerate triangles (see :func:`degenerate`) are placed last in ``order``
    and left out of the accelerator, so they never hit; ``T = 0`` gives an empty scene.
    """
    p0, p1, p2 = (np.asarray(p, np.float32).reshape(-1, 3) for p in (p0, p1, p2))
    bad = degenerate(p0, p1, p2)
    good = np.flatnonzero(~bad)
    n = len(good)
    if method is None:
        method = "brute" if n <= BRUTE_MAX_TRIS else "bvh"
    if n >= 2 ** 24:
        raise ValueError(f"{n} triangles: at most 2^24 - 1 are supported (float32 hit records)")
    if method not in ("brute", "bvh"):
        raise ValueError(f"unknown accelerator method {method!r} (use 'brute' or 'bvh')")
    tree = None
    if method == "bvh" and n:
        tree = build_tree(p0[good], p1[good], p2[good], leaf_size, layouts)
    local = np.arange(n) if tree is None else tree.order
    order = np.concatenate([good[local], np.flatnonzero(bad)]).astype(np.int64)
    k = good[local]
    tris = (triangle.affine_rows(p0[k], p1[k], p2[k]) if n
            else np.zeros((0, triangle.ROWS), np.float32))
    rows = np.zeros((0, triangle.ROWS), np.float32) if tree is None else node_rows(tree, tris)
    verts = np.concatenate([p0[good], p1[good], p2[good]])
    scale = float(np.abs(verts).max()) if n else 0.0
    accel = Accel(jnp.asarray(tris), jnp.asarray(rows), jnp.asarray(scale, jnp.float32), method,
                  int(unroll), int(layouts), int(packet), int(slot_div), int(refill))
    return accel, order
