"""The SD-tree as fixed-capacity arrays: layout, construction, leaf lookup, pdf and sampling.

Spatial tree (S-tree). A binary tree over the scene cube (the bounding box enlarged to a
cube anchored at its minimum corner, as in the reference). Node 0 is the root; a split node
``n`` has its two children at ``s_child[n]`` and ``s_child[n] + 1`` (allocated in pairs, so a
first child has an odd index), ``s_child[n] = -1`` for a leaf. A node at depth d splits along
axis ``d mod 3`` (x -> y -> z). Node boxes are stored in cube units ([0, 1]^3, exact dyadic
numbers), ``s_lo``/``s_hi`` ``[3, S]``. Depth is capped at :data:`MAX_SPATIAL_DEPTH`.
A lookup descends from the root, or from the cell of a 16³ grid holding the point
(`leaf_grid`, computed from the S-tree once per trace or splat): then only points in leaves
deeper than :data:`GRID_DEPTH` descend at all.

Directional trees (D-trees). Two node pools of equal capacity D, ``sampling`` and
``building`` (:class:`DTreePool`). A node has four quadrants; quadrant index bit 0 is set for
u >= 1/2 and bit 1 for v >= 1/2 (coordinates rescaled into the quadrant at each level).
``child[n, i]`` is the node subdividing quadrant i (-1: a leaf quadrant) and ``sums[n, i]`` the
energy recorded in quadrant i (in a building tree, an inner quadrant's sum is energy still
to be spread uniformly over its subtree: `refine.push_down`). ``up[n] = 4 * parent + slot`` (-1 for a root), ``depth[n]``
(root = 1; a node at depth d has quadrants of side 2^-d; depth <= :data:`MAX_DIR_DEPTH`) and
``corner[:, n]``, the lower corner (u, v) of the node's square (exact dyadic numbers).
Every spatial leaf ``l`` owns the D-trees rooted at ``samp_root[l]`` and ``build_root[l]``,
with statistical weights ``samp_weight[l]`` / ``build_weight[l]``. The two children of a
spatial split share their parent's sampling tree (it is read-only until the next build).

Densities. With s_i the quadrant sums of a node, the density on the unit square is
p(u, v) = prod over the levels of 4 s_i / (s_0 + s_1 + s_2 + s_3) (0 where s_i = 0), and per
steradian p / 4π (:mod:`~jaxppg.guiding.directions`). In a built tree an inner quadrant's sum
is its child's total, so the product telescopes to 4^d s / Σ s_root for the leaf quadrant
(depth d, sum s) holding (u, v), which `_square_density` evaluates. A leaf whose sampling tree has no
energy or no weight is uniform, 1 / 4π. :func:`sample` descends choosing quadrant q with
probability s_q / Σ s at each level (its uniform against two of the node's thresholds,
`SamplingTables`), then places the point uniformly in the leaf quadrant reached (docs/algorithm.md §2.4); the uniforms are a counter-based hash stream seeded by ``u[2, N]``
(one per level, two for the placement), so that the descent carries nothing but the node.

Payload. ``payload`` is any pytree of arrays with leading dimension S (none by default; the
guided integrator's is :class:`~jaxppg.guiding.alpha.LeafState`, θ and Adam's state); a
spatial split copies the parent's rows into both children.

Capacities are the arrays' shapes, so every function derives them statically under jit.
"""
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import backend, vecmath
from ..errors import JaxppgError
from .directions import INV_FOUR_PI, ONE_MINUS, from_square, to_square

MAX_DIR_DEPTH = 20
MAX_SPATIAL_DEPTH = 60
# Depth of the nodes whose cells make the spatial lookup grid (`leaf_grid`): 16 per axis.
GRID_DEPTH = 12
_COORD_BITS = MAX_SPATIAL_DEPTH // 3            # bits per axis of a point's integer coordinates
_GRID_SIDE = 1 << (GRID_DEPTH // 3)             # grid cells per axis
_GRID_SHIFT = _COORD_BITS - GRID_DEPTH // 3     # coordinate bits below a grid cell's


class SDTreeConfig(NamedTuple):
    """Capacities (Python ints). Defaults fit the bundled small scenes.

    ``spatial_capacity``: S-tree nodes (leaves <= (S + 1) / 2); ``dir_capacity``: nodes in
    each of the two D-tree pools (all leaves together); 48 bytes per node and pool.
    """
    spatial_capacity: int = 4095
    dir_capacity: int = 2 ** 19


class DTreePool(NamedTuple):
    """A pool of D-tree nodes; see the module docstring."""
    child: jax.Array   # int32 [D, 4]
    sums: jax.Array    # float32 [D, 4]
    up: jax.Array      # int32 [D]
    depth: jax.Array   # int32 [D]
    corner: jax.Array  # float32 [2, D]
    count: jax.Array   # int32 [] nodes in use


class SDTree(NamedTuple):
    """Device-side SD-tree; see the module docstring for the layout."""
    cube_lo: jax.Array       # float32 [3] world position of the cube's minimum corner
    cube_size: jax.Array     # float32 [] side of the cube
    s_child: jax.Array       # int32 [S]
    s_parent: jax.Array      # int32 [S]
    s_depth: jax.Array       # int32 [S]
    s_lo: jax.Array          # float32 [3, S] node box in cube units
    s_hi: jax.Array          # float32 [3, S]
    s_count: jax.Array       # int32 [] spatial nodes in use
    samp_root: jax.Array     # int32 [S] root of the sampling D-tree (leaves)
    build_root: jax.Array    # int32 [S] root of the building D-tree (leaves)
    samp_weight: jax.Array   # float32 [S]
    build_weight: jax.Array  # float32 [S]
    sampling: DTreePool
    building: DTreePool
    payload: Any             # pytree, leading dimension S


def empty_pool(capacity):
    """A pool holding one root node (four empty leaf quadrants) at index 0."""
    return DTreePool(child=jnp.full((capacity, 4), -1, jnp.int32),
                     sums=jnp.zeros((capacity, 4), jnp.float32),
                     up=jnp.full((capacity,), -1, jnp.int32),
                     depth=jnp.zeros((capacity,), jnp.int32).at[0].set(1),
                     corner=jnp.zeros((2, capacity), jnp.float32), count=jnp.int32(1))


def new(bbox_min, bbox_max, config=SDTreeConfig(), payload=()):
    """An SD-tree with one spatial leaf whose D-trees are single empty roots.

    The cube is anchored at ``bbox_min`` with side max(bbox_max - bbox_min) (1 if the box is
    degenerate). Call :func:`jaxppg.guiding.refine.refine` before the first recording (as the
    reference calls ``resetSDTree`` before every iteration) to get the uniform initial
    D-tree topology.
    """
    s_cap, d_cap = int(config.spatial_capacity), int(config.dir_capacity)
    if s_cap < 1 or d_cap < (s_cap + 1) // 2:
        raise JaxppgError(f"SD-tree capacities: need spatial_capacity >= 1 and dir_capacity >= "
                          f"(spatial_capacity + 1) / 2 (one root per leaf), got {s_cap}, {d_cap}")
    lo = np.asarray(bbox_min, np.float64).reshape(3)
    hi = np.asarray(bbox_max, np.float64).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        raise JaxppgError(f"SD-tree bounding box must be finite with max >= min, got {lo}, {hi}")
    size = float(np.max(hi - lo))
    size = size if size > 0 else 1.0
    _check_payload(payload, s_cap)
    zeros_i = jnp.zeros((s_cap,), jnp.int32)
    return SDTree(cube_lo=jnp.asarray(lo, jnp.float32), cube_size=jnp.float32(size),
                  s_child=jnp.full((s_cap,), -1, jnp.int32),
                  s_parent=jnp.full((s_cap,), -1, jnp.int32),
                  s_depth=zeros_i,
                  s_lo=jnp.zeros((3, s_cap), jnp.float32),
                  s_hi=jnp.zeros((3, s_cap), jnp.float32).at[:, 0].set(1.0),
                  s_count=jnp.int32(1),
                  samp_root=zeros_i, build_root=zeros_i,
                  samp_weight=jnp.zeros((s_cap,), jnp.float32),
                  build_weight=jnp.zeros((s_cap,), jnp.float32),
                  sampling=empty_pool(d_cap), building=empty_pool(d_cap),
                  payload=payload)


def _check_payload(payload, s_cap):
    for a in jax.tree.leaves(payload):
        if a.ndim < 1 or a.shape[0] != s_cap:
            raise JaxppgError(f"SD-tree payload arrays need leading dimension {s_cap}, got {a.shape}")


def with_payload(tree, payload):
    """``tree`` with its per-leaf payload replaced (any pytree, leading dimension S)."""
    _check_payload(payload, tree.s_child.shape[0])
    return tree._replace(payload=payload)


def is_leaf(tree):
    """``bool[S]``: node in use and not split."""
    idx = jnp.arange(tree.s_child.shape[0])
    return (idx < tree.s_count) & (tree.s_child < 0)


def to_cube(tree, x):
    """World points ``[3, N]`` -> cube units, clamped into ``[0, 1)^3`` (NaN -> 0)."""
    p = (x - tree.cube_lo[:, None]) / tree.cube_size
    return jnp.clip(jnp.nan_to_num(p), 0.0, ONE_MINUS)


def _spatial_cells(p):
    """Cube-unit points ``[3, N]`` as 2^(MAX_SPATIAL_DEPTH / 3)-bit integers (exact for p in [0, 1))."""
    return (p * float(1 << _COORD_BITS)).astype(jnp.uint32)


def _spatial_descent(tree, cells, node, depth, depth_limit=MAX_SPATIAL_DEPTH):
    """From ``node [N]`` — every lane still to descend at depth ``depth`` (a Python int) — down
    to the leaf holding ``cells`` (`_spatial_cells`), or to the node at ``depth_limit``.

    Lanes still descending at step i are all at depth i, so the split axis i mod 3 is a scalar;
    the side taken is binary digit i // 3 + 1 of the point's coordinate on that axis."""
    bits = _COORD_BITS

    def body(s):
        node, i, _ = s
        ch = tree.s_child[node]
        inner = (ch >= 0) & (i < depth_limit)
        coord = jax.lax.dynamic_index_in_dim(cells, i % 3, 0, keepdims=False)
        side = ((coord >> (bits - 1 - i // 3).astype(jnp.uint32)) & 1).astype(jnp.int32)
        return jnp.where(inner, ch + side, node), i + 1, jnp.any(inner)

    return jax.lax.while_loop(lambda s: s[2], body, (node, jnp.int32(depth), jnp.bool_(True)))[0]


def leaf_grid(tree):
    """Where lookups start: for each cell of the 16³ grid of the cube's depth-`GRID_DEPTH`
    nodes, the leaf containing it, or else that node (int32 ``[4096]``, index (x·16 + y)·16 + z).
    Valid until the S-tree changes; one descent of 4096 lanes."""
    corner = np.stack(np.meshgrid(*[np.arange(_GRID_SIDE)] * 3, indexing="ij")).reshape(3, -1)
    cells = jnp.asarray(corner << _GRID_SHIFT, jnp.uint32)
    return _spatial_descent(tree, cells, jnp.zeros(_GRID_SIDE ** 3, jnp.int32), 0, GRID_DEPTH)


def leaf_of(tree, p, grid=None):
    """Leaf index ``[N]`` containing cube-unit points ``p [3, N]``: a while loop over depth,
    from the root, or with ``grid`` (`leaf_grid` of this tree) from the point's grid cell, so
    only lanes in leaves deeper than `GRID_DEPTH` descend."""
    cells = backend.once(_spatial_cells, p)
    if grid is None:
        return _spatial_descent(tree, cells, jnp.zeros(p.shape[1], jnp.int32), 0)
    top = (cells >> _GRID_SHIFT).astype(jnp.int32)
    cell = (top[0] * _GRID_SIDE + top[1]) * _GRID_SIDE + top[2]
    return _spatial_descent(tree, cells, grid[cell], GRID_DEPTH)


@jax.jit
def leaf_index(tree, x, grid=None):
    """Leaf containing world points ``x [3, N]`` and its world box: ``(leaf[N], lo[3,N], hi[3,N])``
    (``grid``: `leaf_grid` of the tree, to start the lookups from)."""
    leaf = leaf_of(tree, to_cube(tree, x), grid)
    lo = tree.cube_lo[:, None] + tree.cube_size * tree.s_lo[:, leaf]
    hi = tree.cube_lo[:, None] + tree.cube_size * tree.s_hi[:, leaf]
    return leaf, lo, hi


def _cells(uv):
    """Square coordinates as 2^MAX_DIR_DEPTH-bit integers (exact for uv in [0, 1))."""
    return (uv * float(1 << MAX_DIR_DEPTH)).astype(jnp.uint32)


def lane_seed(u):
    """One uint32 per lane from the two numbers ``u [2, N]``: their bits, hashed."""
    bits = jax.lax.bitcast_convert_type(u, jnp.uint32)
    return vecmath.hash32(bits[0] ^ vecmath.hash32(bits[1]))


def stream_uniform(seed, k):
    """Uniform k (a scalar) of the lanes' streams, in [0, 1) with 24 bits: H(seed ⊕ H(k + 1)) / 2^32."""
    salt = vecmath.hash32(jnp.asarray(k, jnp.uint32) + jnp.uint32(1))
    return (vecmath.hash32(seed ^ salt) >> 8).astype(jnp.float32) * (2.0 ** -24)


class SamplingTables(NamedTuple):
    """What the queries of a built tree start from (`sampling_tables`). Per sampling node n,
    where a uniform r picks its quadrant q with probability s_q / Σ s in two comparisons: the
    upper half (q ≥ 2) when r ≥ ``half[n]`` = (s_0 + s_1) / Σ s, then the right one of the half
    when r ≥ ``side[2 n + upper]`` = s_0 / Σ s or (s_0 + s_1 + s_2) / Σ s; a threshold is 2
    (never reached) where what lies beyond it is empty, so that an empty quadrant is never
    drawn (float rounding could leave r ≥ 1 − ε). Per spatial node, ``norm`` = 1 / Σ s of its
    sampling tree's root, 0 where that tree has no energy or the node no weight (uniform)."""
    half: jax.Array   # float32 [D]
    side: jax.Array   # float32 [2 D]
    norm: jax.Array   # float32 [S]


def _inverse_total(sums):
    """1 / Σ s of quadrant sums ``[N, 4]`` (0 where they are all 0)."""
    total = sums[:, 0] + sums[:, 1] + sums[:, 2] + sums[:, 3]
    return vecmath.divide_where(total > 0, 1.0, total)


def _root_norm(pool, root):
    """1 / (total energy) of the D-trees at ``root``, 0 for an empty one."""
    return _inverse_total(pool.sums[root])


def _quadrant_splits(pool):
    """The ``(half, side)`` thresholds of `SamplingTables` (element-wise over the capacity)."""
    s0, s1, s2, s3 = (pool.sums[:, k] for k in range(4))
    inv = _inverse_total(pool.sums)
    never = jnp.float32(2.0)
    low = jnp.where(s1 > 0, s0 * inv, never)
    high = jnp.where(s3 > 0, (s0 + s1 + s2) * inv, never)
    return jnp.where(s2 + s3 > 0, (s0 + s1) * inv, never), jnp.stack([low, high], axis=1).reshape(-1)


@jax.jit
def sampling_tables(tree) -> SamplingTables:
    """The `SamplingTables` of a built tree (valid until its next build)."""
    half, side = _quadrant_splits(tree.sampling)
    norm = jnp.where(tree.samp_weight > 0, _root_norm(tree.sampling, tree.samp_root), 0.0)
    return SamplingTables(half=half, side=side, norm=norm)


def _unsigned(index):
    """A non-negative int32 index as uint32: JAX then adds no wrap of negative indices to the
    gather (three element-wise operations per gathered lane)."""
    return index.astype(jnp.uint32)


def descend(pool, root, cells, depth_limit=MAX_DIR_DEPTH, seed=None, drawing=None, thresholds=None):
    """Flat index ``4 n + q`` of the quadrant ending a descent from the D-trees at ``root [N]``.

    A lane follows the point with integer coordinates ``cells [2, N]`` (`_cells`): the
    quadrant at level i is binary digit i + 1 of u and of v. Where ``drawing [N]`` holds it
    draws instead: at level i the quadrant picked by ``stream_uniform(seed, i)`` with the
    node's ``thresholds = (half, side)`` (`SamplingTables`; probability s_q / Σ s). It stops in a leaf quadrant, or
    with ``depth_limit`` (scalar or ``[N]``) in the quadrant of the deepest node at most that
    deep. A while loop over depth whose only state is one int32 per lane: the node while
    descending (>= 0), −1 − (4 n + q) once done, so each level is one kernel (a drawing level
    gathers two thresholds and the child)."""
    bits = MAX_DIR_DEPTH
    child = pool.child.reshape(-1)

    def body(s):
        code, i = s
        node = jnp.maximum(code, 0)
        shift = (bits - 1 - i).astype(jnp.uint32)
        q = (((cells[0] >> shift) & 1) + 2 * ((cells[1] >> shift) & 1)).astype(jnp.int32)
        if drawing is not None:
            r = backend.once(stream_uniform, seed, i)    # vectorised, apart from the gathers
            half, side = thresholds
            upper = (r >= half[_unsigned(node)]).astype(jnp.int32)
            drawn = 2 * upper + (r >= side[_unsigned(2 * node + upper)]).astype(jnp.int32)
            q = jnp.where(drawing, drawn, q)
        slot = 4 * node + q
        ch = child[_unsigned(slot)]
        down = (ch >= 0) & (i + 2 <= depth_limit)           # the child's depth is i + 2
        return jnp.where(code >= 0, jnp.where(down, ch, -1 - slot), code), i + 1

    code, _ = jax.lax.while_loop(lambda s: jnp.any(s[0] >= 0), body, (root, jnp.int32(0)))
    return -1 - code


def leaf_quadrant(pool, root, uv, depth_limit=MAX_DIR_DEPTH):
    """Flat index ``4 n + q`` of the leaf quadrant holding ``uv [2, N]`` in the D-trees at
    ``root``, or with ``depth_limit`` of the quadrant holding it whose node is the deepest at
    most that deep (`descend`)."""
    return descend(pool, root, _cells(uv), depth_limit)


def _square_density(pool, slot, norm):
    """The density on the square in leaf quadrant ``slot`` of a built D-tree whose root's
    inverse total is ``norm`` (`_leaf_density` of the quadrant's sum and node depth)."""
    return _leaf_density(pool.sums.reshape(-1)[slot], pool.depth[slot >> 2], norm)


def _leaf_density(s, depth, norm):
    """The density on the square in a leaf quadrant of sum ``s`` of a node at ``depth``. An
    inner quadrant's sum is its child node's total, so the product over the levels
    telescopes: p = prod 4 s_q / Σ s = 4^d s / Σ s_root, ``norm`` = 1 / Σ s_root."""
    return s * norm * vecmath.pow2(2 * depth)


def _place(pool, slot, seed):
    """A point uniform in leaf quadrant ``slot`` (its lower corner from the node's ``corner``),
    by the stream uniforms that follow the levels'."""
    node = slot >> 2
    return _place_at(slot, pool.depth[node], backend.take(pool.corner, node), seed)


def _place_at(slot, depth, corner, seed):
    """`_place` in leaf quadrant ``slot`` of a node at ``depth`` with lower corner ``corner``."""
    q = slot & 3
    side = vecmath.pow2(-depth)
    lo = corner + jnp.stack([q & 1, q >> 1]).astype(jnp.float32) * side
    r = jnp.stack([stream_uniform(seed, MAX_DIR_DEPTH + k) for k in range(2)])
    return jnp.minimum(lo + side * r, jnp.nextafter(lo + side, 0.0))


def _leaf_trees(tree, tables, leaf):
    """The leaves' sampling roots and their `SamplingTables` norms."""
    return tree.samp_root[leaf], tables.norm[leaf]


@jax.jit
def pdf(tree, leaf, w, tables=None):
    """Solid-angle density ``[N]`` of the leaves' sampling D-trees at unit directions ``w [3, N]``
    (uniform, 1 / 4π, where a leaf's tree has no energy or no weight). ``tables``: the tree's
    `sampling_tables`, computed here when not given (a caller that queries many batches of
    one tree passes them)."""
    tables = sampling_tables(tree) if tables is None else tables
    root, norm = backend.once(_leaf_trees, tree, tables, leaf)
    uv = backend.once(to_square, w)
    p = _square_density(tree.sampling, leaf_quadrant(tree.sampling, root, uv), norm)
    return jnp.where(norm > 0, p, 1.0) * INV_FOUR_PI


@jax.jit
def sample_or_pdf(tree, leaf, u, w, sampling, tables=None):
    """Per lane, a direction drawn with ``u [2, N]`` (where ``sampling``) or the given ``w [3, N]``,
    and the leaf's solid-angle density of it: ``(w [3, N], pdf [N])``, in one descent
    (``tables`` as for `pdf`).

    Drawing follows the module docstring's rule with independent uniforms per level, from a
    counter-based hash seeded by the bits of ``u`` (`lane_seed`, `stream_uniform`): the
    same distribution as the reference's warp of one (u, v) pair, and the descent carries
    only the node. A leaf without a learned distribution maps ``u`` itself (uniform)."""
    u = jnp.clip(u, 0.0, ONE_MINUS)
    pool = tree.sampling
    tables = sampling_tables(tree) if tables is None else tables
    root, norm = backend.once(_leaf_trees, tree, tables, leaf)
    given = backend.once(to_square, w)
    seed = backend.once(lane_seed, u)
    slot = descend(pool, root, _cells(given), seed=seed, drawing=sampling,
                   thresholds=(tables.half, tables.side))

    def gathered(slot):   # apart from the arithmetic below, which then runs vectorised
        node = slot >> 2
        return pool.sums.reshape(-1)[slot], pool.depth[node], backend.take(pool.corner, node)

    def square_point(slot, depth, corner):
        drawn = jnp.where((norm > 0)[None, :], _place_at(slot, depth, corner, seed), u)
        return jnp.where(sampling, drawn, given)

    def finish(slot, s, depth, corner):
        # the point once: inside the [3, N] direction XLA would place it once per coordinate
        point = backend.once(square_point, slot, depth, corner)
        p = jnp.where(norm > 0, _leaf_density(s, depth, norm), 1.0) * INV_FOUR_PI
        return jnp.where(sampling, from_square(point), w), p

    return backend.once(finish, slot, *backend.once(gathered, slot))


@jax.jit
def sample(tree, leaf, u, tables=None):
    """Directions from the leaves' sampling D-trees: ``u [2, N]`` in [0,1)^2 -> ``(w[3,N], pdf[N])``
    (``tables`` as for `pdf`)."""
    return sample_or_pdf(tree, leaf, u, jnp.zeros((3,) + leaf.shape, jnp.float32),
                         jnp.ones(leaf.shape, bool), tables)
