"""Host-side BVH construction: binned SAH (Wald 2007), built breadth first by whole-array
numpy passes, into flattened, threaded arrays.

A node with ``n`` triangles and box surface area ``A`` is split along the axis and bin
boundary (``BINS`` equal-width bins of the centroid bounds per axis) minimising

    C_split = C_TRAV + (A_L n_L + A_R n_R) / A.

A node becomes a leaf when ``n <= leaf_size`` (4 by default: a leaf of ``c`` triangles
costs ``c`` traversal steps and no box test of its own; leaves of 1, 4 and 8 are compared
in ``benchmarks/traversal.py --full``). Nodes of at most ``SMALL`` = 8 triangles are split at
the centroid median of their widest axis (SAH down to 8 rather than 16 triangles traced
bounce rays ~7% faster on ~5k triangles; down to 4 was no faster), as are nodes where no
bin boundary separates two centroids.

All nodes of one depth are split together (:func:`_split_level`): their triangles are kept
grouped by node; per axis, ``ufunc.at`` passes over the keys ``BINS node + bin`` give every
bin's count and box, prefix and suffix scans over the bins every candidate's cost, and a
stable partition of each node's group moves its triangles to its children. That is O(T)
work per depth; the node boxes are united bottom up from the leaves at the end.

Layout: nodes in depth-first order with the first child at ``i + 1`` and a *miss link*
``skip[i]`` = the first node after ``i``'s subtree (``M`` = done). Traversal is then
stackless: at node ``i``, a ray that hits its box goes to ``i + 1`` (interior) and otherwise,
or after testing a leaf's triangles, to ``skip[i]``. Optionally eight such layouts, one per
sign pattern of the ray direction, put the nearer child first (front-to-back order). Leaves
own the contiguous range ``[first, first + count)`` of the reordered triangles; interior
nodes have ``count = 0``. Positions and links come from subtree sizes (:func:`_thread`).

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
_CHUNK = 2048       # nodes binned at once: their bins (BINS x 3 axes x 7 floats) stay in cache
_MERGE = 0.25       # most runs per triangle worth uniting before binning (see _merge_runs)
_FLOAT32_MAX = float(np.finfo(np.float32).max)


class FlatTree(NamedTuple):
    """Host arrays of a threaded BVH over ``T`` triangles with ``M`` nodes, stored in ``K``
    depth-first layouts (see :func:`build_tree`); node fields are ``[K, M, ...]``."""
    lo: np.ndarray      # float32 [K, M, 3] box min
    hi: np.ndarray      # float32 [K, M, 3] box max
    skip: np.ndarray    # int32 [K, M] miss link
    first: np.ndarray   # int32 [K, M] first triangle of a leaf
    count: np.ndarray   # int32 [K, M] triangles in a leaf, 0 for interior nodes
    order: np.ndarray   # int64 [T] triangle order: position k holds input triangle order[k]


class _Work(NamedTuple):
    """The nodes of one depth that are to be split, their triangles grouped by node.

    Per triangle (``W``): ``ids`` its input index, ``x`` float32 ``[6, W]`` its box ``lo``
    (rows 0-2) and ``hi`` (3-5). Per node (``S``, those of more than ``SMALL`` triangles
    first): ``n`` its triangle count, ``at`` its first position in the final order, ``node``
    its id.
    """
    ids: np.ndarray
    x: np.ndarray
    n: np.ndarray
    at: np.ndarray
    node: np.ndarray


class _Nodes(NamedTuple):
    """Node records by breadth-first id: children (-1 for leaves), split axis, leaf range."""
    lower: np.ndarray
    upper: np.ndarray
    axis: np.ndarray
    first: np.ndarray
    count: np.ndarray


def _area(lo, hi, scale):
    """Half the surface area of boxes (coordinate on axis 0) scaled by ``scale``; meaningless
    (not NaN-safe) for empty boxes."""
    e = (hi - lo) * scale
    return e[0] * e[1] + e[2] * (e[0] + e[1])


def _scan(f, a, reverse=False):
    """Inclusive prefix (or, ``reverse``, suffix) ``f``-reduction of ``a`` over axis -2."""
    out = np.empty_like(a)
    ks = range(BINS - 1, -1, -1) if reverse else range(BINS)
    out[..., ks[0], :] = a[..., ks[0], :]
    for p, k in zip(ks, ks[1:]):
        f(out[..., p, :], a[..., k, :], out=out[..., k, :])
    return out


def build_tree(p0, p1, p2, leaf_size=1, layouts=8):
    """Binned-SAH BVH over triangles ``p0, p1, p2 [T, 3]`` (T >= 1) as a :class:`FlatTree`.

    Layout ``k`` (``layouts`` = 1 or 8) is ordered for rays whose direction has negative
    components on the axes of the set bits of ``k``: at a node split along axis ``a`` it
    places the upper child first iff bit ``a`` is set, so a stackless traversal in that
    layout meets the nearer child first and closest hits cull the farther one sooner.
    """
    tri = np.asarray(np.stack([p0, p1, p2]), np.float32)      # [3, T, 3]
    lo, hi = (np.ascontiguousarray(f(tri, 0).T) for f in (np.min, np.max))     # [3, T]
    t = lo.shape[1]
    nodes = _Nodes(*(np.full(2 * t, -1, np.int64) for _ in range(3)),
                   np.zeros(2 * t, np.int64), np.zeros(2 * t, np.int64))
    order = np.arange(t)
    work = _Work(np.arange(t), np.concatenate([lo, hi]), np.array([t]),
                 np.zeros(1, np.int64), np.zeros(1, np.int64))
    if t <= leaf_size:
        nodes.count[0] = t
        work = work._replace(n=work.n[:0])
    m, levels = 1, []
    while len(work.n):
        levels.append(work.node)
        work, m = _split_level(work, nodes, order, m, leaf_size)
    nodes = _Nodes(*(f[:m] for f in nodes))
    box = _node_boxes(np.stack([r[order] for r in (*lo, *hi)]), nodes, levels)  # [6, M]
    seq, skip = _thread(nodes, levels, layouts)
    box = np.moveaxis(box[:, seq], 0, -1)                                    # [K, M, 6]
    return FlatTree(np.ascontiguousarray(box[..., :3]), np.ascontiguousarray(box[..., 3:]),
                    skip.astype(np.int32), nodes.first[seq].astype(np.int32),
                    nodes.count[seq].astype(np.int32), order)


def _split_level(work, nodes, order, m, leaf_size):
    """Split every node of ``work`` (recording it in ``nodes``; its children get ids from
    ``m`` on, lower child first) and write the triangles of leaf children to ``order``.

    A node of more than ``SMALL`` triangles takes its cheapest binned split (bins ``> k``
    on ``axis`` go to the upper child), ``_CHUNK`` nodes at a time; the others, and those
    where no bin boundary separates two centroids, split at the centroid median of their
    widest axis. Returns the next depth's work and the new node count.
    """
    n, x = work.n, work.x
    cen = x[:3] + x[3:]                                        # twice the box centre
    s, w = len(n), len(work.ids)
    start = np.cumsum(n) - n
    seg = np.repeat(np.arange(s), n)
    cmin = np.stack([np.minimum.reduceat(c, start) for c in cen])           # [3, S]
    ext = np.stack([np.maximum.reduceat(c, start) for c in cen]) - cmin.astype(np.float64)
    sb = np.count_nonzero(n > SMALL)                           # those come first
    wb = int(start[sb]) if sb < s else w
    nb = n[:sb]
    keys = _bin_keys(cen[:, :wb], seg[:wb] % _CHUNK, nb, cmin[:, :sb], ext[:, :sb])
    ends = np.r_[start[_CHUNK:sb:_CHUNK], wb]
    axis, k, cost = (np.concatenate(f) for f in zip(*(
        _best_splits(x[:, e0:e1], keys[:, e0:e1], nb[j * _CHUNK: (j + 1) * _CHUNK])
        for j, (e0, e1) in enumerate(zip(np.r_[0, ends[:-1]], ends)))))
    right = np.zeros(w, bool)
    chosen = keys.ravel()[np.repeat(axis * wb, nb) + np.arange(wb)]
    thr = BINS * (np.arange(sb) % _CHUNK) + k
    np.greater(chosen, np.repeat(thr, nb), out=right[:wb])
    median = np.concatenate([~np.isfinite(cost), np.ones(s - sb, bool)])
    axis = np.concatenate([axis, np.zeros(s - sb, np.int64)])
    axis[median] = np.argmax(ext[:, median], 0)
    _median_right(cen, seg, start, n, cmin, ext, axis, median, right)
    nodes.lower[work.node] = m + 2 * np.arange(s)
    nodes.upper[work.node] = m + 2 * np.arange(s) + 1
    nodes.axis[work.node] = axis
    return _partition(work, right, start, nodes, order, m, leaf_size), m + 2 * s


def _bin_keys(cen, seg, n, cmin, ext):
    """``int64 [3, W]``: ``BINS seg + b`` with ``b = min(floor(BINS (c - cmin) / ext),
    BINS - 1)`` the bin of each (doubled) centroid coordinate ``c`` in its node's bounds
    ``[cmin, cmin + ext]``."""
    with np.errstate(divide="ignore"):
        scale = np.where(ext > 0, BINS / ext, 0.0)
    scale = np.minimum(scale, _FLOAT32_MAX).astype(np.float32)
    keys = np.empty(cen.shape, np.int64)
    base = seg * BINS
    with np.errstate(over="ignore"):
        for a in range(3):
            b = cen[a] - np.repeat(cmin[a], n)
            b *= np.repeat(scale[a], n)
            np.minimum(b, BINS - 1, out=b)
            keys[a] = b
            keys[a] += base
    return keys


def _best_splits(x, keys, n):
    """``(axis, k, cost)`` per node of the cheapest split after bin ``k`` along ``axis``,
    cost ``inf`` where no boundary has triangles on both sides.

    Bin ``(a, k)`` of node ``j`` gets its triangle count and box from ``keys[a] = BINS j + k``;
    prefix scans over ``k`` give the lower side (bins ``<= k``) and the upper side (bins
    ``> k``), whose areas and counts give ``C_split``; the node's box is the union of its
    bins. Areas are taken in units of the node's largest extent (float32 range); runs of
    triangles in the same bins are united first (:func:`_merge_runs`).
    """
    s = len(n)
    x, keys, runs = _merge_runs(x, keys)
    cnt = np.stack([np.bincount(key, runs, s * BINS) for key in keys])
    blo = np.full((3, 3, s * BINS), np.inf, np.float32)        # [coordinate, axis, key]
    bhi = np.full((3, 3, s * BINS), -np.inf, np.float32)
    for a in range(3):
        for c in range(3):
            np.minimum.at(blo[c, a], keys[a], x[c])
            np.maximum.at(bhi[c, a], keys[a], x[3 + c])
    cnt = np.ascontiguousarray(cnt.reshape(3, s, BINS).transpose(0, 2, 1))   # [a, k, node]
    blo = np.ascontiguousarray(blo.reshape(3, 3, s, BINS).transpose(0, 1, 3, 2))
    bhi = np.ascontiguousarray(bhi.reshape(3, 3, s, BINS).transpose(0, 1, 3, 2))
    llo, lhi = _scan(np.minimum, blo), _scan(np.maximum, bhi)
    rlo, rhi = _scan(np.minimum, blo, True), _scan(np.maximum, bhi, True)
    size = (lhi[:, 0, -1] - llo[:, 0, -1]).max(0)              # [S]
    scale = np.minimum(1.0 / np.where(size > 0, size, np.inf), _FLOAT32_MAX).astype(np.float32)
    nl = _scan(np.add, cnt)[:, :-1].astype(np.float32)         # [axis, k, node]
    nr = n.astype(np.float32) - nl
    with np.errstate(invalid="ignore"):
        sides = _area(llo[:, :, :-1], lhi[:, :, :-1], scale) * nl
        sides += _area(rlo[:, :, 1:], rhi[:, :, 1:], scale) * nr
    area = np.maximum(_area(llo[:, 0, -1], lhi[:, 0, -1], scale), np.finfo(np.float32).tiny)
    cost = np.where((nl > 0) & (nr > 0), C_TRAV + sides / area, np.inf)
    cost = cost.reshape(3 * (BINS - 1), s)
    best = np.argmin(cost, 0)
    return best // (BINS - 1), best % (BINS - 1), cost[best, np.arange(s)]


def _merge_runs(x, keys):
    """``(x, keys, counts)`` with each run of consecutive triangles of equal keys on all
    three axes united into one box (min of ``lo``, max of ``hi``, and its length: the bins'
    boxes and counts are unchanged); ``counts`` None and nothing united where runs average
    fewer than ``1 / _MERGE`` triangles (in spatially coherent orders they are long near the
    root)."""
    w = keys.shape[1]
    new = np.ones(w, bool)
    np.any(keys[:, 1:] != keys[:, :-1], axis=0, out=new[1:])
    starts = np.flatnonzero(new)
    if len(starts) > _MERGE * w:
        return x, keys, None
    box = [np.minimum.reduceat(c, starts) for c in x[:3]]
    box += [np.maximum.reduceat(c, starts) for c in x[3:]]
    return np.stack(box), keys[:, starts], np.diff(np.r_[starts, w])


def _median_right(cen, seg, start, n, cmin, ext, axis, median, right):
    """Set ``right`` for the triangles of the ``median`` nodes: the upper ``n - n // 2`` of
    each node's centroids along ``axis`` (ties in triangle order)."""
    e = np.flatnonzero(median[seg])
    s = seg[e]
    a = axis[s]
    span = ext[a, s]
    frac = (cen.ravel()[a * cen.shape[1] + e] - cmin[a, s]) / np.where(span > 0, span, 1.0)
    srt = np.argsort(s + 0.5 * frac, kind="stable")            # by node, then centroid
    right[e[srt]] = e - start[s] >= n[s] // 2


def _partition(work, right, start, nodes, order, m, leaf_size):
    """Move each node's triangles to its children (lower ones first, stable): children of
    at most ``leaf_size`` become leaves in ``order``, the others the next depth's work (those
    of more than ``SMALL`` triangles first).

    A triangle with ``u`` upper triangles before it (``base`` before its node's start) goes
    to place ``u - base`` of the upper child or ``e - start - (u - base)`` of the lower one.
    """
    n, w = work.n, len(work.ids)
    ex = np.cumsum(right, dtype=np.int32).astype(np.int64)
    ex -= right                                                # upper triangles before
    base = ex[start]
    up = ex[start + n - 1] + right[start + n - 1] - base
    sizes = np.stack([n - up, up], 1).ravel()                  # [2S] lower, upper child
    at = (work.at[:, None] + np.stack([np.zeros_like(n), n - up], 1)).ravel()
    leaf = sizes <= leaf_size
    leaves = np.flatnonzero(leaf)
    nodes.first[m + leaves], nodes.count[m + leaves] = at[leaves], sizes[leaves]
    kept = np.flatnonzero(~leaf)
    kept = np.concatenate([kept[sizes[kept] > SMALL], kept[sizes[kept] <= SMALL]])
    rank = np.concatenate([kept, leaves])                     # children in their new order
    cstart = np.empty_like(sizes)
    cstart[rank] = np.cumsum(sizes[rank]) - sizes[rank]
    lower = np.arange(w) - ex
    lower += np.repeat(cstart[0::2] - start + base, n)
    ex += np.repeat(cstart[1::2] - base, n)
    ex -= lower
    ex *= right
    lower += ex                                                # the destinations
    src = np.empty(w, np.int64)
    src[lower] = np.arange(w)
    wk = int(sizes[kept].sum())
    order[np.repeat(at[leaves] - cstart[leaves], sizes[leaves]) + np.arange(wk, w)] = \
        work.ids[src[wk:]]
    src = src[:wk]
    x = np.empty((6, wk), np.float32)
    for i in range(6):
        np.take(work.x[i], src, out=x[i])
    return _Work(work.ids[src], x, sizes[kept], at[kept], m + kept)


def _node_boxes(box, nodes, levels):
    """``float32 [6, M]`` node boxes (lo, hi) from the triangle boxes ``box [6, T]`` in tree
    order: a leaf's is the union over its range, an interior node's (bottom up) its
    children's union (the children of one depth's nodes are consecutive, in pairs)."""
    leaf = np.flatnonzero(nodes.count > 0)
    leaf = leaf[np.argsort(nodes.first[leaf])]                 # leaves tile [0, T)
    out = np.empty((6, len(nodes.count)), np.float32)
    for c in range(6):
        f = np.minimum if c < 3 else np.maximum
        out[c, leaf] = f.reduceat(box[c], nodes.first[leaf])
    for ids in reversed(levels):
        lower = slice(nodes.lower[ids[0]], nodes.upper[ids[-1]] + 1, 2)
        upper = slice(lower.start + 1, lower.stop, 2)
        out[:3, ids] = np.minimum(out[:3, lower], out[:3, upper])
        out[3:, ids] = np.maximum(out[3:, lower], out[3:, upper])
    return out


def _thread(nodes, levels, layouts):
    """``(seq, skip) [K, M]``: the node at each depth-first position of every layout and the
    miss link of that position.

    Subtree sizes bottom up, ``size(i) = 1 + size(lower) + size(upper)``; then top down in
    layout ``k``, with ``near`` the upper child iff bit ``axis(i)`` of ``k`` is set:
    ``pos(near) = pos(i) + 1``, ``pos(far) = pos(i) + 1 + size(near)``; the miss link of
    position ``pos(i)`` is ``pos(i) + size(i)`` (``M``, done, for the root).
    """
    m = len(nodes.count)
    size = np.ones(m, np.int64)
    for ids in reversed(levels):
        size[ids] += size[nodes.lower[ids]] + size[nodes.upper[ids]]
    seq, skip = np.empty((layouts, m), np.int64), np.empty((layouts, m), np.int64)
    for k in range(layouts):
        pos = np.zeros(m, np.int64)
        for ids in levels:
            flip = ((k >> nodes.axis[ids]) & 1).astype(bool)
            near = np.where(flip, nodes.upper[ids], nodes.lower[ids])
            far = np.where(flip, nodes.lower[ids], nodes.upper[ids])
            pos[near] = pos[ids] + 1
            pos[far] = pos[ids] + 1 + size[near]
        seq[k, pos] = np.arange(m)
        skip[k, pos] = pos + size
    return seq, skip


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
    k_layouts, m = tree.count.shape
    start = np.zeros((k_layouts, m + 1), np.int64)             # start[k, M] = M' (done)
    np.cumsum(np.maximum(tree.count, 1), 1, out=start[:, 1:])
    done = int(start[0, -1])
    out = np.zeros((k_layouts * (done + 1), triangle.ROWS), np.float32)
    record = np.dtype((np.void, 4 * triangle.ROWS))            # one whole row
    tris = np.ascontiguousarray(tris, np.float32).view(record)[:, 0]
    for k in range(k_layouts):
        rows = out[k * (done + 1): (k + 1) * (done + 1)]
        ints = rows.view(np.int32)
        count, first, at = tree.count[k], tree.first[k], start[k]
        ints[-1, 14] = done                     # the done row: never hits, links to itself
        inner = np.flatnonzero(count == 0)
        rows[at[inner], :6] = np.concatenate([tree.lo[k, inner], tree.hi[k, inner]], 1)
        ints[at[inner], 14] = at[tree.skip[k, inner]]
        ints[at[inner], 15] = -1
        leaves = np.flatnonzero(count > 0)
        c = count[leaves]
        node = np.repeat(leaves, c)                             # the leaf of each row
        j = np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)  # its triangle in the leaf
        r = at[node] + j
        rows.view(record)[r, 0] = tris[first[node] + j]
        ints[r, 14] = r + 1                  # a leaf's miss link is the next position too
        ints[r, 15] = first[node] + j
    return out


BRUTE_MAX_TRIS = 512  # measured crossover of brute force vs BVH (benchmarks/traversal.py)
_AFFINE_BLOCK = 1 << 16  # triangles per affine_rows call: 2.4x faster than one call on 2M


def degenerate(p0, p1, p2):
    """``bool [T]``: zero area (every component of the float64 edge cross product
    ``(p1 - p0) x (p2 - p0)`` is 0 or NaN) or a non-finite vertex; such triangles never hit."""
    p0, p1, p2 = (np.ascontiguousarray(np.reshape(p, (-1, 3)).T, np.float64) for p in (p0, p1, p2))
    with np.errstate(invalid="ignore"):
        e1, e2 = p1 - p0, p2 - p0
    area = np.zeros(p0.shape[1], bool)
    with np.errstate(over="ignore", invalid="ignore"):
        for a in range(3):
            b, c = (a + 1) % 3, (a + 2) % 3
            area |= np.abs(e1[b] * e2[c] - e1[c] * e2[b]) > 0
    finite = np.isfinite(p0).all(0) & np.isfinite(p1).all(0) & np.isfinite(p2).all(0)
    return ~finite | ~area


def usable_triangles(p0, p1, p2):
    """``(p0, p1, p2, good, bad)``: the triangles as float32 ``[T, 3]`` and the indices of the
    non-degenerate ones (which an accelerator holds) and the degenerate ones (`degenerate`).
    Raises ``ValueError`` beyond 2^24 - 1 usable triangles (float32 hit records)."""
    p0, p1, p2 = (np.asarray(p, np.float32).reshape(-1, 3) for p in (p0, p1, p2))
    bad = degenerate(p0, p1, p2)
    good = np.flatnonzero(~bad)
    if len(good) >= 2 ** 24:
        raise ValueError(f"{len(good)} triangles: at most 2^24 - 1 are supported "
                         "(float32 hit records)")
    return p0, p1, p2, good, np.flatnonzero(bad)


def affine_table(p0, p1, p2, index):
    """`triangle.affine_rows` of triangles ``index`` in that order, ``float32 [len(index), 16]``."""
    tris = np.empty((len(index), triangle.ROWS), np.float32)
    for i in range(0, len(index), _AFFINE_BLOCK):        # float64 temporaries stay in cache
        k = index[i:i + _AFFINE_BLOCK]
        tris[i:i + len(k)] = triangle.affine_rows(p0[k], p1[k], p2[k])
    return tris


def build_bvh(p0, p1, p2, method=None, unroll=8, leaf_size=4, layouts=1, packet=8,
              slot_div=16, refill=12):
    """Build the :class:`~jaxppg.accel.traverse.Accel` of triangles ``p0, p1, p2 [T, 3]``.

    ``method``: ``"brute"``, ``"bvh"`` or ``None`` (brute force up to ``BRUTE_MAX_TRIS``
    triangles). Returns ``(accel, order)``: hits report ``prim = k`` for input triangle
    ``order[k]``. Degenerate triangles (see :func:`degenerate`) are placed last in ``order``
    and left out of the accelerator, so they never hit; ``T = 0`` gives an empty scene.
    """
    p0, p1, p2, good, bad = usable_triangles(p0, p1, p2)
    n = len(good)
    if method is None:
        method = "brute" if n <= BRUTE_MAX_TRIS else "bvh"
    if method not in ("brute", "bvh"):
        raise ValueError(f"unknown accelerator method {method!r} (use 'brute' or 'bvh')")
    tree = None
    if method == "bvh" and n:
        tree = build_tree(p0[good], p1[good], p2[good], leaf_size, layouts)
    local = np.arange(n) if tree is None else tree.order
    order = np.concatenate([good[local], bad]).astype(np.int64)
    tris = affine_table(p0, p1, p2, good[local])
    rows = np.zeros((0, triangle.ROWS), np.float32) if tree is None else node_rows(tree, tris)
    # max |coordinate| over the kept vertices: the root box holds their extremes
    box = ([tree.lo[0, 0], tree.hi[0, 0]] if tree is not None
           else [p0[good].ravel(), p1[good].ravel(), p2[good].ravel()])
    scale = float(np.abs(np.concatenate(box)).max()) if n else 0.0
    accel = Accel(jnp.asarray(tris), jnp.asarray(rows), jnp.asarray(scale, jnp.float32), method,
                  int(unroll), int(layouts), int(packet), int(slot_div), int(refill))
    return accel, order
