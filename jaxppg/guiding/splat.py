"""Recording (splatting) samples into the building D-trees, with the spatial and directional filters.

A record (x, ω, value, weight) adds statistical weight ``weight`` to a leaf and energy
``value · weight`` to a leaf quadrant of its building D-tree (``value`` is the reference's
"irradiance", local radiance / p_final). Filters, each domain on its own:

* ``nearest``: the leaf (quadrant) containing the point.
* ``box``: a footprint the size of that leaf (quadrant), centred on the point, spread over
  the leaves (quadrants) it overlaps in proportion to overlap volume (area) / footprint
  volume (area). Spatially both weight and energy are spread; directionally the energy
  (the weight belongs to the spatial leaf).
* ``stochastic``: the point jittered uniformly inside the same footprint, then ``nearest``.
  Its expected splat equals ``box`` exactly, borders included.

Border rule (the same for ``box`` and ``stochastic``, so their expectations agree, and
conserving weight and energy): the footprint is translated to lie inside the domain, the
scene cube spatially and [0, 1] in u directionally (always possible, a leaf is never larger
than the domain), and it wraps periodically in v (φ). The reference instead drops the part
of a box footprint outside the cube or square, and clamps a jittered point into the cube.

Cost with fixed shapes. ``nearest`` and ``stochastic`` are one or two fixed-shape descents
(while loops over depth). Directional ``box``: the footprint is as large as the leaf
quadrant at ω, so it overlaps at most a 2 x 2 block of cells of that side, one of them that
leaf quadrant; one descent per other cell (bounded by the depth) ends in a leaf quadrant at
least as large as the cell, which takes its overlap at once, or in the cell itself refined
further. Only those, partly covered, are walked: depth first and stacklessly (child pointers
down, parent pointers up), a ``lax.while_loop`` over ``WALK_LANES`` lanes fed from a queue
of such cells that the whole splat fills (a lane whose walk ends takes its next cell). A
walk step enters a node (splatting at once into all its overlapped leaf quadrants) or leaves
it; a quadrant that the footprint covers wholly gets its energy as one sum, which holds for
the quadrant's whole subtree (spread uniformly over it: `refine.push_down`, before the
build), so the walk enters only the nodes the footprint's border crosses. Spatial ``box``
first descends to the deepest node that contains the whole footprint and walks its subtree
the same way; one step visits a node (splatting into it if it is an overlapped leaf) or
climbs one level, and a step that reaches a leaf runs the directional filter for the whole
batch (masked), so ``box``/``box`` costs about the product. Each loop runs for the largest
step count of its lanes, each step O(lanes) work; a footprint overlaps at most the nodes of
its tree, so the walks always end.
The valid records are packed once, those carrying energy first, and splatted
`backend.SPLAT_CHUNK` at a time, weight and energy together; a chunk (or a spatial walk step)
without energy skips the directional filter, so records of paths that found no light cost a
leaf lookup (none when the caller passes the leaves) and a weight scatter.

Records with a non-finite position, direction, value, weight or energy, a negative value or a
negative weight change nothing and are counted as rejected. A weight of exactly 0 marks an
unused lane (ignored, not counted). A value of 0 adds weight but no energy, as in the
reference (the S-tree refinement counts samples, not energy).
"""
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import backend, vecmath
from ..errors import JaxppgError
from .directions import ONE_MINUS, to_square
from .sdtree import MAX_DIR_DEPTH, leaf_grid, leaf_of, leaf_quadrant, to_cube

FILTERS = ("nearest", "stochastic", "box")
WALK_LANES = 1 << 12  # directional box-filter walks run at once
# lower-corner offsets of the four quadrants (u bit, v bit), in units of the quadrant side
_QUADRANT_BITS = np.array([[0.0, 1.0, 0.0, 1.0], [0.0, 0.0, 1.0, 1.0]], np.float32)


def _overlap(a0, a1, b0, b1):
    return jnp.maximum(0.0, jnp.minimum(a1, b1) - jnp.maximum(a0, b0))


def _dir_leaf(pool, root, uv, depth_limit=MAX_DIR_DEPTH):
    """The quadrant holding ``uv`` of the deepest node at most ``depth_limit`` deep (by default
    the leaf quadrant): ``(node, quadrant, depth of the node)``; its side is 2^-depth."""
    slot = leaf_quadrant(pool, root, uv, depth_limit)
    node = slot >> 2
    return node, slot & 3, pool.depth[node]


def _side(depth):
    return vecmath.pow2(-depth)   # 2^-depth


def _add_quadrant(sums, node, q, energy, active):
    """Scatter-add ``energy`` into ``sums[node, q]`` where ``active`` (others dropped; all
    four broadcast to one shape)."""
    node = jnp.where(active, node, sums.shape[0])
    return sums.at[node, q].add(jnp.where(active, energy, 0.0), mode="drop")


def _dir_footprint(uv, size):
    """Lower corner of the directional footprint: kept inside in u, free (wrapping) in v."""
    fu = jnp.clip(uv[0] - 0.5 * size, 0.0, 1.0 - size)
    return jnp.stack([fu, uv[1] - 0.5 * size])


def _dir_cells(pool, root, uv, f, depth, own):
    """The 2 x 2 block of cells of side s = 2^-depth (the footprint's own level) that the
    footprint ``[f, f + s]²`` can overlap, as ``[4, N]`` lanes: the overlap area, and the
    deepest node quadrant containing the cell — ``(node, q, child)``: a leaf
    quadrant as large as the cell or larger (``child < 0``), or the cell itself, refined
    (``child ≥ 0``). The cell holding ``uv`` is its leaf quadrant ``own = (node, q)``; the
    other three are found by descents bounded by the depth."""
    s = _side(depth)
    first = jnp.floor(f / s)                                           # the block's first cell
    cell = first[:, None, :] + _QUADRANT_BITS[:, :, None]              # [2, 4, N], exact
    lo = cell * s
    area = _overlap(f[0], f[0] + s, lo[0], lo[0] + s) * _overlap(f[1], f[1] + s, lo[1], lo[1] + s)
    at = (jnp.floor(uv / s) - first).astype(jnp.int32)                 # uv's cell in the block
    mine = at[0] + 2 * at[1]
    others = (mine[None, :] + jnp.arange(1, 4, dtype=jnp.int32)[:, None]) & 3    # [3, N]
    other = first[:, None, :] + jnp.stack([others & 1, others >> 1]).astype(jnp.float32)
    lo = other * s
    centre = jnp.stack([lo[0], lo[1] - jnp.floor(lo[1])]) + 0.5 * s    # v wrapped into [0, 1)
    centre = jnp.clip(centre.reshape(2, -1), 0.0, ONE_MINUS)            # (u > 1: no overlap)
    node, q, _ = _dir_leaf(pool, jnp.tile(root, 3), centre, jnp.tile(depth, 3))
    ch = pool.child[node, q]
    # row k of the block: the own cell, or the other cell j = (k − mine − 1) mod 4
    row = (jnp.arange(4, dtype=jnp.int32)[:, None] - mine[None, :] - 1) & 3     # [4, N]
    pick = lambda a, mine_value: jnp.where(row == 3, mine_value[None, :], jnp.where(
        row == 0, a[0][None, :], jnp.where(row == 1, a[1][None, :], a[2][None, :])))
    three = lambda a: a.reshape(3, -1)
    return (area, pick(three(node), own[0]), pick(three(q), own[1]),
            pick(three(ch), jnp.full_like(own[0], -1)))


class WalkQueue(NamedTuple):
    """Cells of directional box footprints refined below the footprint's level, waiting for
    their walk (`_dir_walk`): the first ``count`` columns of ``cells``. A splat collects them
    over all its chunks and walks them together: a walk loop runs for its longest walk, so
    walking once per splat, not once per chunk, pays that tail once."""
    cells: jnp.ndarray     # float32 [5, Q]: the cell's node (int32 bits), the footprint's lower
    #                        corner (u, v) and side s, the record's energy
    count: jnp.ndarray     # [] int32


def _empty_queue(capacity):
    return WalkQueue(jnp.zeros((5, capacity), jnp.float32), jnp.int32(0))


def _enqueue(pool, queue, walk, start, corner, side, energy):
    """Append the lanes where ``walk`` holds (``[M]`` each, ``corner [2, M]``; M at most the
    queue's capacity) to ``queue``, walking those it holds first if they would not fit:
    ``(pool, queue)``. The lanes are written to their columns by one scatter that drops the
    others."""
    n = jnp.sum(walk, dtype=jnp.int32)
    capacity = queue.cells.shape[1]
    pool, queue = jax.lax.cond(queue.count + n > capacity, _flush, lambda p, q: (p, q), pool, queue)
    lane = jnp.arange(walk.shape[0], dtype=jnp.int32)
    at = jnp.where(walk, queue.count + backend.running_count(walk) - 1, capacity + lane)
    columns = jnp.concatenate([jax.lax.bitcast_convert_type(start, jnp.float32)[None], corner,
                               side[None], energy[None]])
    cells = queue.cells.at[:, at].set(columns, mode="drop", unique_indices=True)
    return pool, WalkQueue(cells, queue.count + n)


def _flush(pool, queue):
    """Walk every queued cell: ``(pool, queue emptied)``."""
    sums = jax.lax.cond(queue.count > 0, _dir_walk, lambda pool, queue: pool.sums, pool, queue)
    return pool._replace(sums=sums), queue._replace(count=jnp.int32(0))


def _dir_walk(pool, queue):
    """The building sums with the parts of the queued footprints inside their cells splatted:
    for each queued cell (node ``start``, of the footprint's side s), the part of the
    footprint ``[corner, corner + s]²`` inside the node's subtree. Each is a stackless
    depth-first walk that enters only the nodes the footprint partly overlaps, one step per
    node entered or left. Entering a node splats into all its overlapped leaf quadrants and
    all its wholly covered inner quadrants at once (the latter hold it for their subtree, see
    `refine.push_down`); then the walk descends into the first partly overlapped child node at
    a slot >= `slot`, or leaves the node (to the parent, resuming after this node's slot).

    ``WALK_LANES`` = W walks run at once: lane l walks cells l, l + W, l + 2 W, …, taking the
    next in the step after its walk ends, so the loop runs about (its cells) / W steps plus
    a long walk's (most walks end on entering the cell's node). A lane's state is its cell in
    the queue and one int32, 16 node + 2 slot + entered (−1: free), the node's square coming
    from the pool's corners and depths."""
    count = queue.count
    lanes = min(WALK_LANES, queue.cells.shape[1])

    def footprint(cell):
        """Per lane: the walk's start node, the corner of its footprint (v taken within 1/2
        of the cell: the copy of v's wrap there, so that no wrap is left), side and energy."""
        start_bits, fu, fv, s, energy = backend.take(queue.cells, cell)
        start = jax.lax.bitcast_convert_type(start_bits, jnp.int32)
        return start, jnp.stack([fu, fv + jnp.round(pool.corner[1, start] - fv)]), s, energy

    def quadrants(node, f, s):
        """Per quadrant of the lane's node (``[4, N]`` each): overlap, child, wholly covered."""
        lo = backend.take(pool.corner, node)
        h = vecmath.pow2(-pool.depth[node])                        # quadrant side
        ov_u = [_overlap(f[0], f[0] + s, lo[0] + i * h, lo[0] + (i + 1) * h) for i in (0, 1)]
        ov_v = [_overlap(f[1], f[1] + s, lo[1] + i * h, lo[1] + (i + 1) * h) for i in (0, 1)]
        ov = jnp.stack([ov_u[k & 1] * ov_v[k >> 1] for k in range(4)])
        covered = jnp.stack([(ov_u[k & 1] >= h) & (ov_v[k >> 1] >= h) for k in range(4)])  # exact: dyadic
        return ov, pool.child[node].T, covered

    def body(st):
        sums, code, cell = st
        take = (code < 0) & (cell + lanes < count)
        cell = jnp.where(take, cell + lanes, cell)
        start, f_lane, s_lane, e_lane = backend.once(footprint, cell)
        code = jnp.where(take, 16 * start, code)
        done = code < 0
        node, slot, entered = jnp.maximum(code, 0) >> 4, (code >> 1) & 7, (code & 1) == 1
        ov, ch, covered = quadrants(node, f_lane, s_lane)
        emit = (~done & ~entered)[None, :] & (ov > 0) & ((ch < 0) | covered)
        sums = _add_quadrant(sums, node[None, :], jnp.arange(4)[:, None],
                             e_lane * ov / (s_lane * s_lane), emit)
        cand = (ov > 0) & (ch >= 0) & ~covered & (jnp.arange(4)[:, None] >= slot[None, :])
        has = jnp.any(cand, axis=0) & ~done
        nxt = jnp.take_along_axis(ch, jnp.argmax(cand, axis=0)[None, :], axis=0)[0]
        up = pool.up[node]
        rise = ~done & ~has & (node != start)
        code = jnp.where(has, 16 * nxt, jnp.where(rise, 16 * (up >> 2) + 2 * ((up & 3) + 1) + 1, -1))
        return sums, code, cell

    busy = lambda st: jnp.any(st[1] >= 0) | jnp.any(st[2] + lanes < count)
    init = (pool.sums, jnp.full(lanes, -1, jnp.int32), jnp.arange(lanes, dtype=jnp.int32) - lanes)
    return jax.lax.while_loop(busy, body, init)[0]


def _dir_box(pool, queue, root, uv, energy, active):
    """Exact box filter in the square. The footprint has the side s of the leaf quadrant at
    ``uv``, so it overlaps at most a 2 x 2 block of cells of side s. One bounded descent per
    cell finds the quadrant holding it: a leaf quadrant (or the cell, wholly covered) gets
    the overlap at once; only a cell refined below its level and partly covered needs a walk
    of its subtree, which is queued (`WalkQueue`). A walk's length is set by how much finer
    the neighbouring cells are, not by the depth. Returns ``(pool, queue)``."""
    own_node, own_q, depth = _dir_leaf(pool, root, uv)
    s = _side(depth)
    f = _dir_footprint(uv, s)
    # once: XLA would recompute the cells inside each consumer (splat, walk mask, queue)
    area, node, q, ch = backend.once(_dir_cells, pool, root, uv, f, depth, (own_node, own_q))
    covered = area >= s * s
    pool = pool._replace(sums=_add_quadrant(pool.sums, node, q, energy * area / (s * s),
                                            active & (area > 0) & ((ch < 0) | covered)))
    walk = (active & (area > 0) & (ch >= 0) & ~covered).reshape(-1)    # [4N] cell lanes
    tile = lambda a: jnp.tile(a, 4)
    return _enqueue(pool, queue, walk, ch.reshape(-1), jnp.tile(f, (1, 4)), tile(s), tile(energy))


def _dir_record(pool, queue, root, uv, energy, active, directional_filter, key):
    """Splat ``energy`` at square coordinates ``uv`` into the D-trees at ``root``:
    ``(pool, queue)`` (the box filter queues walks, see `WalkQueue`)."""
    if directional_filter == "box":
        return _dir_box(pool, queue, root, uv, energy, active)
    if directional_filter == "stochastic":
        s = _side(_dir_leaf(pool, root, uv)[2])
        f = _dir_footprint(uv, s)
        j = f + s * vecmath.uniform(key, uv.shape)
        uv = jnp.stack([jnp.clip(j[0], 0.0, ONE_MINUS),
                        jnp.clip(j[1] - jnp.floor(j[1]), 0.0, ONE_MINUS)])
    node, q, _ = _dir_leaf(pool, root, uv)
    return pool._replace(sums=_add_quadrant(pool.sums, node, q, energy, active)), queue


def _leaf_record(tree, queue, leaf, uv, energy, weight, active, directional_filter, key):
    """Where ``active``: add ``weight`` to spatial ``leaf`` and, where ``energy`` is positive,
    splat it into the leaf's building D-tree: ``(tree, queue)``."""
    s_cap = tree.s_child.shape[0]
    tree = tree._replace(build_weight=tree.build_weight.at[jnp.where(active, leaf, s_cap)].add(
        jnp.where(active, weight, 0.0), mode="drop"))
    carries = active & (energy > 0)
    building, queue = jax.lax.cond(jnp.any(carries), lambda pool, queue: _dir_record(
        pool, queue, tree.build_root[leaf], uv, energy, carries, directional_filter, key),
        lambda pool, queue: (pool, queue), tree.building, queue)
    return tree._replace(building=building), queue


def _leaf_extent(tree, leaf):
    return backend.take(tree.s_hi, leaf) - backend.take(tree.s_lo, leaf)


def _spatial_footprint(p, ext):
    """Lower corner of the spatial footprint, translated to lie inside the unit cube."""
    return jnp.clip(p - 0.5 * ext, 0.0, 1.0 - ext)


def _jittered(tree, p, leaf, key):
    """The stochastic spatial filter's point: ``p`` moved uniformly within the footprint
    (the size of its ``leaf``, kept inside the cube)."""
    # once: in a kernel with the gathers, XLA on CPU would run the arithmetic as scalar code
    ext = backend.once(_leaf_extent, tree, leaf)
    return jnp.clip(_spatial_footprint(p, ext) + ext * vecmath.uniform(key, p.shape), 0.0, ONE_MINUS)


def _spatial_box(tree, queue, p, leaf, uv, energy, weight, active, directional_filter, key):
    """Exact box filter over the S-tree leaves (``leaf`` holds ``p``): stackless depth-first
    walk, nested D-tree splats: ``(tree, queue)``."""
    n = p.shape[1]
    ext = _leaf_extent(tree, leaf)
    f0 = _spatial_footprint(p, ext)
    f1 = f0 + ext
    inv_vol = 1.0 / (ext[0] * ext[1] * ext[2])

    def body0(st):                     # descending lanes are at depth i: scalar axis
        node, go, i, _ = st
        ch = tree.s_child[node]
        axis = i % 3
        mid = 0.5 * (tree.s_lo[axis, node] + tree.s_hi[axis, node])
        c = ch + (p[axis] >= mid)
        inside = jnp.all((f0 >= tree.s_lo[:, c]) & (f1 <= tree.s_hi[:, c]), axis=0)
        go = go & (ch >= 0) & inside
        return jnp.where(go, c, node), go, i + 1, jnp.any(go)

    start = jax.lax.while_loop(lambda st: st[3], body0,
                               (jnp.zeros(n, jnp.int32), active, jnp.int32(0), jnp.bool_(True)))[0]

    def cond(st):
        return jnp.any(~st[4])

    def body(st):
        t, queue, node, climb, done, it = st
        lo, hi = t.s_lo[:, node], t.s_hi[:, node]
        ov = jnp.prod(_overlap(f0, f1, lo, hi), axis=0)
        ch = t.s_child[node]
        visit = ~done & ~climb
        descend = visit & (ov > 0) & (ch >= 0)
        emit = visit & (ov > 0) & (ch < 0)
        frac = ov * inv_vol
        t, queue = _leaf_record(t, queue, node, uv, energy * frac, weight * frac, emit,
                                directional_filter, jax.random.fold_in(key, it))
        # after visiting `node` without descending (or on climbing into it): its sibling, or up
        leave = (visit & ~descend) | (~done & climb)
        at_start = node == start
        first = (node & 1) == 1
        to_sibling = leave & ~at_start & first
        to_parent = leave & ~at_start & ~first
        # climbing: `node` is finished; a climb step moves to the parent and marks it finished
        nxt = jnp.where(descend, ch, jnp.where(to_sibling, node + 1,
                                               jnp.where(to_parent, t.s_parent[node], node)))
        climb = jnp.where(descend | to_sibling, False, jnp.where(to_parent, True, climb))
        done = done | (leave & at_start)
        return t, queue, nxt, climb, done, it + 1

    init = (tree, queue, start, jnp.zeros(n, bool), ~active, jnp.int32(0))
    return jax.lax.while_loop(cond, body, init)[:2]


def _spatial_record(tree, queue, p, leaf, uv, energy, weight, active, spatial_filter,
                    directional_filter, key):
    """The spatial filter (``p`` already jittered for ``stochastic``, ``leaf`` the leaf holding
    it), then the leaf records: ``(tree, queue)``."""
    if spatial_filter == "box":
        return _spatial_box(tree, queue, p, leaf, uv, energy, weight, active, directional_filter, key)
    return _leaf_record(tree, queue, leaf, uv, energy, weight, active, directional_filter, key)


def _packing(first, then, size):
    """The order that puts the lanes where ``first`` holds first, then those where ``then``
    holds (a stable partition, `vecmath.live_first`), padded to a multiple of ``size`` lanes
    (with lane 0), and the number of lanes packed (where either holds)."""
    n = first.shape[0]
    perm = jnp.pad(vecmath.live_first(first, then), (0, (-n) % size))
    return perm, jnp.sum(first | then, dtype=jnp.int32)


def _over_chunks(live, size, chunk, carry):
    """``carry = chunk(c, active [size], carry)`` for the chunks c of ``size`` lanes that hold
    some of the first ``live`` lanes (the others are skipped)."""
    body = lambda c, carry: chunk(c, c * size + jnp.arange(size, dtype=jnp.int32) < live, carry)
    return jax.lax.fori_loop(0, (live + size - 1) // size, body, carry)


def _lanes(a, c, size):
    return jax.lax.dynamic_slice_in_dim(a, c * size, size, axis=-1)


@partial(jax.jit, static_argnames=("spatial_filter", "directional_filter"))
def _record(tree, x, w, value, weight, key, spatial_filter, directional_filter, leaf=None):
    """The valid records are packed first and splatted `backend.SPLAT_CHUNK` at a time (lanes of
    vertices that do not exist cost nothing): a record's leaf, given or looked up, is looked up again
    only after a jitter; then its weight and energy are recorded."""
    energy = value * weight
    finite = (jnp.all(jnp.isfinite(x), axis=0) & jnp.all(jnp.isfinite(w), axis=0)
              & jnp.isfinite(value) & jnp.isfinite(weight) & jnp.isfinite(energy))
    valid = finite & (weight > 0) & (value >= 0)
    rejected = jnp.sum(~valid & (weight != 0)).astype(jnp.int32)
    size = min(backend.SPLAT_CHUNK, valid.shape[0])
    # energy first: the chunks past them hold only weight and skip the directional filter;
    # each chunk gathers its own records (the lanes past the packed ones are never gathered)
    order, live = _packing(valid & (energy > 0), valid, size)
    k_s, k_d = jax.random.split(key)
    grid = leaf_grid(tree)                  # recording changes no spatial node

    def chunk(c, active, carry):
        tree, queue = carry
        at = _lanes(order, c, size)
        # once: in a kernel with the gathers, XLA on CPU would run their consumers as scalar code
        x_c, w_c, e_c, weight_c = backend.once(
            lambda at: [backend.take(a, at) for a in (x, w, energy, weight)], at)
        p = to_cube(tree, jnp.where(active[None, :], x_c, 0.0))
        # once: XLA would map the directions again inside each consumer of uv
        uv = backend.once(lambda w: to_square(jnp.where(active[None, :], w, 0.0)), w_c)
        here = leaf_of(tree, p, grid) if leaf is None else leaf[at]
        if spatial_filter == "stochastic":
            # once: XLA would recompute the jitter inside each consumer (lookup, output)
            p = backend.once(_jittered, tree, p, here, jax.random.fold_in(k_s, c))
            here = leaf_of(tree, p, grid)
        return _spatial_record(tree, queue, p, here, uv, e_c, weight_c, active, spatial_filter,
                               directional_filter, jax.random.fold_in(k_d, c))

    # a chunk queues at most 4 cells per record (the spatial box filter: per walk step)
    queue = _empty_queue(4 * size) if directional_filter == "box" else None
    tree, queue = _over_chunks(live, size, chunk, (tree, queue))
    if queue is not None:
        tree = tree._replace(building=_flush(tree.building, queue)[0])
    return tree, rejected


def record(tree, x, w, value, weight, key, spatial_filter="nearest", directional_filter="nearest",
           leaf=None):
    """Splat records into the building trees: ``(tree, rejected)`` (jitted; filters are static).

    ``x [3, N]`` world positions, ``w [3, N]`` unit world directions, ``value [N]`` the
    irradiance estimate (local radiance / p_final), ``weight [N]`` the statistical weight
    (0 for unused lanes). Energy ``value · weight`` goes to the D-tree, ``weight`` to the leaf.
    ``leaf [N]``, when given, is the spatial leaf holding each ``x`` (`sdtree.leaf_index`; the
    guided trace knows it), which saves looking it up.
    """
    for name, f in (("spatial_filter", spatial_filter), ("directional_filter", directional_filter)):
        if f not in FILTERS:
            raise JaxppgError(f"{name} must be one of {', '.join(FILTERS)}, got {f!r}")
    return _record(tree, x, w, value, weight, key, spatial_filter, directional_filter, leaf)
