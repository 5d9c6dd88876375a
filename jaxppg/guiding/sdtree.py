"""The SD-tree as fixed-capacity arrays: layout, construction, leaf lookup, pdf and sampling.

Spatial tree (S-tree). A binary tree over the scene cube (the bounding box enlarged to a
cube anchored at its minimum corner, as in the reference). Node 0 is the root; a split node
``n`` has its two children at ``s_child[n]`` and ``s_child[n] + 1`` (allocated in pairs, so a
first child has an odd index), ``s_child[n] = -1`` for a leaf. A node at depth d splits along
axis ``d mod 3`` (x -> y -> z). Node boxes are stored in cube units ([0, 1]^3, exact dyadic
numbers), ``s_lo``/``s_hi`` ``[3, S]``. Depth is capped at :data:`MAX_SPATIAL_DEPTH`.

Directional trees (D-trees). Two node pools of equal capacity D, ``sampling`` and
``building`` (:class:`DTreePool`). A node has four quadrants; quadrant index bit 0 is set for
u >= 1/2 and bit 1 for v >= 1/2 (coordinates rescaled into the quadrant at each level).
``child[n, i]`` is the node subdividing quadrant i (-1: a leaf quadrant) and ``sums[n, i]`` the
energy recorded in quadrant i (in a building tree, an inner quadrant's sum is energy still
to be spread uniformly over its subtree: `refine.push_down`). ``up[n] = 4 * parent + slot`` (-1 for a root) and ``depth[n]``
(root = 1; a node at depth d has quadrants of side 2^-d; depth <= :data:`MAX_DIR_DEPTH`).
Every spatial leaf ``l`` owns the D-trees rooted at ``samp_root[l]`` and ``build_root[l]``,
with statistical weights ``samp_weight[l]`` / ``build_weight[l]``. The two children of a
spatial split share their parent's sampling tree (it is read-only until the next build).

Densities. With s_i the quadrant sums of a node, the density on the unit square is
p(u, v) = prod over the levels of 4 s_i / (s_0 + s_1 + s_2 + s_3) (0 where s_i = 0), and per
steradian p / 4π (:mod:`~jaxppg.guiding.directions`). In a built tree an inner quadrant's sum
is its child's total, so the product telescopes to 4^d s / Σ s_root for the leaf quadrant
(depth d, sum s) holding (u, v), which :func:`square_pdf` evaluates. A leaf whose sampling tree has no
energy or no weight is uniform, 1 / 4π. :func:`sample` warps ``u[2, N]`` hierarchically: at
each level one of the two numbers, alternately, picks the quadrant by the cumulative shares
s_0, s_0 + s_1, ... of Σ s and is rescaled into the share picked; in the leaf quadrant
reached, both numbers place the point uniformly.

Payload. ``payload`` is any pytree of arrays with leading dimension S (by default
:class:`~jaxppg.guiding.alpha.LeafState`: θ = 0 and fresh Adam state); a spatial split
copies the parent's rows into both children.

Capacities are the arrays' shapes, so every function derives them statically under jit.
"""
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import vecmath
from ..errors import JaxppgError
from . import alpha
from .directions import INV_FOUR_PI, ONE_MINUS, from_square, to_square

MAX_DIR_DEPTH = 20
MAX_SPATIAL_DEPTH = 60


class SDTreeConfig(NamedTuple):
    """Capacities (Python ints). Defaults fit the bundled small scenes.

    ``spatial_capacity``: S-tree nodes (leaves <= (S + 1) / 2); ``dir_capacity``: nodes in
    each of the two D-tree pools (all leaves together); 40 bytes per node and pool.
    """
    spatial_capacity: int = 4095
    dir_capacity: int = 2 ** 19


class DTreePool(NamedTuple):
    """A pool of D-tree nodes; see the module docstring."""
    child: jax.Array   # int32 [D, 4]
    sums: jax.Array    # float32 [D, 4]
    up: jax.Array      # int32 [D]
    depth: jax.Array   # int32 [D]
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
                     count=jnp.int32(1))


def default_payload(spatial_capacity):
    """The α learner's state (θ and Adam) for ``spatial_capacity`` nodes."""
    return alpha.new_leaf_state(spatial_capacity)


def new(bbox_min, bbox_max, config=SDTreeConfig(), payload=None):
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
    payload = default_payload(s_cap) if payload is None else payload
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


def leaf_of(tree, p):
    """Leaf index ``[N]`` containing cube-unit points ``p [3, N]`` (a while loop over depth).

    Lanes still descending at step i are all at depth i, so the split axis i mod 3 is a scalar;
    the side taken is binary digit i // 3 + 1 of the point's coordinate on that axis, read from
    the coordinates scaled to 2^(MAX_SPATIAL_DEPTH / 3)-bit integers (exact for p in [0, 1))."""
    bits = MAX_SPATIAL_DEPTH // 3
    cells = (p * float(1 << bits)).astype(jnp.uint32)

    def body(s):
        node, i, _ = s
        ch = tree.s_child[node]
        inner = ch >= 0
        coord = jax.lax.dynamic_index_in_dim(cells, i % 3, 0, keepdims=False)
        side = ((coord >> (bits - 1 - i // 3).astype(jnp.uint32)) & 1).astype(jnp.int32)
        return jnp.where(inner, ch + side, node), i + 1, jnp.any(inner)

    init = (jnp.zeros(p.shape[1], jnp.int32), jnp.int32(0), jnp.bool_(True))
    return jax.lax.while_loop(lambda s: s[2], body, init)[0]


@jax.jit
def leaf_index(tree, x):
    """Leaf containing world points ``x [3, N]`` and its world box: ``(leaf[N], lo[3,N], hi[3,N])``."""
    leaf = leaf_of(tree, to_cube(tree, x))
    lo = tree.cube_lo[:, None] + tree.cube_size * tree.s_lo[:, leaf]
    hi = tree.cube_lo[:, None] + tree.cube_size * tree.s_hi[:, leaf]
    return leaf, lo, hi


def _is_built(tree, leaf):
    """The leaf's sampling tree has energy and weight (otherwise it samples uniformly)."""
    root_sum = jnp.sum(tree.sampling.sums[tree.samp_root[leaf]], axis=-1)
    return (root_sum > 0) & (tree.samp_weight[leaf] > 0)


def quadrant(uv):
    """Quadrant index of square coordinates and the coordinates rescaled into it."""
    hi = uv >= 0.5
    return hi[0].astype(jnp.int32) + 2 * hi[1].astype(jnp.int32), jnp.where(hi, 2.0 * uv - 1.0, 2.0 * uv)


def _pick(q, values):
    """``values[q]`` per lane for a quadrant index ``q [N]`` and four ``[N]`` values."""
    v0, v1, v2, v3 = values
    return jnp.where(q >= 2, jnp.where(q == 3, v3, v2), jnp.where(q == 1, v1, v0))


TAIL_FRACTION = 8   # the last levels of a descent run packed into N / TAIL_FRACTION lanes


class _Walk(NamedTuple):
    node: jax.Array      # [N] current node
    xi: jax.Array        # [2, N] the sample (sampling lanes) or point, rescaled into the node
    origin: jax.Array    # [2, N] lower corner of the node's region
    size: jax.Array      # [N] its side
    factor: jax.Array    # [N] density of the quadrants taken so far
    active: jax.Array    # [N] bool: still descending
    sampling: jax.Array  # [N] bool


def _descend(pool, w: _Walk) -> _Walk:
    """One level of `square_walk` for the active lanes."""
    sums, child = pool.sums.reshape(-1), pool.child.reshape(-1)
    b = 4 * w.node
    sq = [sums[b + i] for i in range(4)]
    tot = sq[0] + sq[1] + sq[2] + sq[3]
    inv = jnp.where(tot > 0, 1.0 / jnp.where(tot > 0, tot, 1.0), 0.0)
    # cumulative shares; a threshold past which only empty quadrants lie is never reached
    c1 = jnp.where(sq[1] + sq[2] + sq[3] > 0, sq[0] * inv, 2.0)
    c2 = jnp.where(sq[2] + sq[3] > 0, (sq[0] + sq[1]) * inv, 2.0)
    c3 = jnp.where(sq[3] > 0, (sq[0] + sq[1] + sq[2]) * inv, 2.0)
    drawn = (w.xi[0] >= c1).astype(jnp.int32) + (w.xi[0] >= c2) + (w.xi[0] >= c3)
    point_q, point_x = quadrant(w.xi)
    q = jnp.where(w.sampling, drawn, point_q)
    share = _pick(q, sq) * inv
    f = 4.0 * share
    rescaled = (w.xi[0] - _pick(q, (0.0, c1, c2, c3))) / jnp.where(share > 0, share, 1.0)
    warped = jnp.stack([w.xi[1], jnp.clip(rescaled, 0.0, ONE_MINUS)])   # swap: alternate
    half = 0.5 * w.size
    step = jnp.stack([q & 1, q >> 1]).astype(jnp.float32) * half
    ch = child[b + q]
    on = w.active
    active = on & (ch >= 0) & (f > 0)
    return _Walk(node=jnp.where(active, ch, w.node),
                 xi=jnp.where(on, jnp.where(w.sampling, warped, point_x), w.xi),
                 origin=jnp.where(on, w.origin + step, w.origin),
                 size=jnp.where(on, half, w.size), factor=jnp.where(on, w.factor * f, w.factor),
                 active=active, sampling=w.sampling)


def square_walk(pool, root, x, sampling):
    """One descent through the D-trees at ``root [N]``, per lane either warping or evaluating.

    Where ``sampling`` holds, ``x [2, N]`` is a uniform sample warped hierarchically (see the
    module docstring); elsewhere it is the point ``uv`` whose density is wanted. Either way each
    level multiplies the density by 4 s_q / Σ s for the quadrant q taken, so sampling a
    direction and evaluating another share one loop. Returns ``(uv [2, N], p_square [N])``:
    the warped point (sampling lanes) or ``x`` itself, and the density there.

    Most lanes end after a few levels while a few descend into deep subtrees, so once at
    most N / `TAIL_FRACTION` lanes are active they are packed into that many lanes, which
    finish the descent, and are written back."""
    n = root.shape[0]
    tail = max(1, n // TAIL_FRACTION)
    w = _Walk(node=root, xi=x, origin=jnp.zeros((2, n), jnp.float32),
              size=jnp.ones(n, jnp.float32), factor=jnp.ones(n, jnp.float32),
              active=jnp.ones(n, bool), sampling=sampling)
    w = jax.lax.while_loop(lambda w: jnp.sum(w.active, dtype=jnp.int32) > tail,
                           lambda w: _descend(pool, w), w)
    lanes = vecmath.live_first(w.active)[:tail]
    packed = jax.tree.map(lambda a: vecmath.take(a, lanes), w)
    packed = jax.lax.while_loop(lambda w: jnp.any(w.active), lambda w: _descend(pool, w), packed)
    w = jax.tree.map(lambda a, b: a.at[..., lanes].set(b, unique_indices=True), w, packed)
    top = jnp.nextafter(w.origin + w.size, 0.0)
    return jnp.where(sampling, jnp.minimum(w.origin + w.size * w.xi, top), x), w.factor


def leaf_quadrant(pool, root, uv, depth_limit=MAX_DIR_DEPTH):
    """Flat index ``4 n + q`` of the leaf quadrant holding ``uv [2, N]`` in the D-trees at
    ``root``, or with ``depth_limit`` (scalar or ``[N]``) of the quadrant holding it whose node
    is the deepest at most that deep.

    A while loop over depth whose only state is one int32 per lane: the node of a lane still
    descending (>= 0), or −1 − (4 n + q) once it is done. The quadrant at level i is binary
    digit i + 1 of u and of v, read from the coordinates scaled to 2^MAX_DIR_DEPTH-bit
    integers (exact for uv in [0, 1)), so nothing else is carried (one kernel per level)."""
    bits = MAX_DIR_DEPTH
    cells = (uv * float(1 << bits)).astype(jnp.uint32)
    child = pool.child.reshape(-1)

    def body(s):
        code, i = s
        shift = (bits - 1 - i).astype(jnp.uint32)
        q = (((cells[0] >> shift) & 1) + 2 * ((cells[1] >> shift) & 1)).astype(jnp.int32)
        slot = 4 * jnp.maximum(code, 0) + q
        ch = child[slot]
        down = (ch >= 0) & (i + 2 <= depth_limit)           # the child's depth is i + 2
        return jnp.where(code >= 0, jnp.where(down, ch, -1 - slot), code), i + 1

    code, _ = jax.lax.while_loop(lambda s: jnp.any(s[0] >= 0), body, (root, jnp.int32(0)))
    return -1 - code


def square_pdf(pool, root, uv):
    """Density on the unit square of the (built) D-trees at ``root [N]`` at ``uv [2, N]``.

    In a built tree an inner quadrant's sum is its child node's total, so the product over
    the levels telescopes: p = prod 4 s_q / Σ s = 4^d s / Σ s_root for the leaf quadrant of
    sum s at depth d (`leaf_quadrant`)."""
    slot = leaf_quadrant(pool, root, uv)
    total = jnp.sum(pool.sums[root], axis=1)
    share = pool.sums.reshape(-1)[slot] / jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, jnp.ldexp(share, 2 * pool.depth[slot >> 2]), 0.0)   # exact 4^d


def square_sample(pool, root, u):
    """Hierarchical warp of ``u [2, N]`` through the D-trees at ``root``: ``(uv[2,N], p_square[N])``."""
    return square_walk(pool, root, u, jnp.ones(root.shape, bool))


@jax.jit
def pdf(tree, leaf, w):
    """Solid-angle density ``[N]`` of the leaves' sampling D-trees at unit directions ``w [3, N]``."""
    p = square_pdf(tree.sampling, tree.samp_root[leaf], to_square(w))
    return jnp.where(_is_built(tree, leaf), p, 1.0) * INV_FOUR_PI


@jax.jit
def sample_or_pdf(tree, leaf, u, w, sampling):
    """Per lane, a direction drawn with ``u [2, N]`` (where ``sampling``) or the given ``w [3, N]``,
    and the leaf's solid-angle density of it: ``(w [3, N], pdf [N])``, in one descent."""
    u = jnp.clip(u, 0.0, ONE_MINUS)
    built = _is_built(tree, leaf)
    uv, p = square_walk(tree.sampling, tree.samp_root[leaf], jnp.where(sampling, u, to_square(w)),
                        sampling)
    uv = jnp.where(built[None, :], uv, u)
    return (jnp.where(sampling, from_square(uv), w),
            jnp.where(built, p, 1.0) * INV_FOUR_PI)


@jax.jit
def sample(tree, leaf, u):
    """Directions from the leaves' sampling D-trees: ``u [2, N]`` in [0,1)^2 -> ``(w[3,N], pdf[N])``."""
    return sample_or_pdf(tree, leaf, u, jnp.zeros((3,) + leaf.shape, jnp.float32),
                         jnp.ones(leaf.shape, bool))
