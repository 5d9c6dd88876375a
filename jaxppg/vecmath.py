"""Vector helpers for structure-of-arrays batches.

A batch of N vectors is an array of shape ``[3, N]`` (x, y, z rows), so that every
component is contiguous and XLA fuses the element-wise math; scalars per item are ``[N]``.
"""
import jax
import jax.numpy as jnp


def max3(v):
    """Row-wise maximum of a ``[3, ...]`` array, written out: XLA on CPU reduces over a
    leading axis of size 3 far more slowly than it fuses two element-wise maxima."""
    return jnp.maximum(jnp.maximum(v[0], v[1]), v[2])


def mean3(v):
    """Row-wise mean of a ``[3, ...]`` array (see :func:`max3`)."""
    return (v[0] + v[1] + v[2]) * (1.0 / 3.0)


def dot(a, b):
    """Row-wise dot product: ``[3, N] x [3, N] -> [N]``."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    """Row-wise cross product ``a x b``."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1],
                      a[2] * b[0] - a[0] * b[2],
                      a[0] * b[1] - a[1] * b[0]])


def normalize(v):
    """``v / |v|``; a zero vector stays zero instead of becoming NaN."""
    n2 = dot(v, v)
    return v * jnp.where(n2 > 0, jnp.reciprocal(jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))), 0.0)


def orthonormal_basis(n):
    """Two tangents ``(s, t)`` with ``(s, t, n)`` right-handed and orthonormal, for unit ``n``.

    Branch-free construction of Duff et al. 2017 ("Building an Orthonormal Basis, Revisited").
    """
    sign = jnp.where(n[2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    s = jnp.stack([1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]])
    t = jnp.stack([b, sign + n[1] * n[1] * a, -n[1]])
    return s, t


def to_local(v, s, t, n):
    """Express world vectors ``v`` in the frame ``(s, t, n)``: ``(v.s, v.t, v.n)``."""
    return jnp.stack([dot(v, s), dot(v, t), dot(v, n)])


def to_world(v, s, t, n):
    """Inverse of :func:`to_local`: ``v.x s + v.y t + v.z n``."""
    return v[0] * s + v[1] * t + v[2] * n


SELECT_MAX = 8   # tables up to this long are read by selects, not gathers


def take(table, index):
    """``table[..., index]`` for a ``[T]`` or ``[K, T]`` table and ``index`` in [0, T) (past
    the end: the last entry), gathered row by row: XLA on CPU gathers ``[K, T]`` columns as
    ``[N, K]`` and leaves the result in a transposed layout, which makes every consumer of
    the ``[K, N]`` value strided (measured 2x slower than K ``[N]`` gathers; a flat ``[K, N]``
    gather of ``k T + index``, 2x too). A table of at most `SELECT_MAX` entries is read by a
    chain of selects instead, fused into one pass (a gather costs ~2.4 ns per index on CPU)."""
    if table.shape[-1] <= SELECT_MAX:
        entry = lambda i: table[..., i].reshape(table.shape[:-1] + (1,) * index.ndim)
        value = jnp.broadcast_to(entry(0), table.shape[:-1] + index.shape)
        for i in range(1, table.shape[-1]):
            value = jnp.where(index >= i, entry(i), value)
        return value
    if table.ndim == 1:
        return table[index]
    return jnp.stack([row[index] for row in table])


WORD = 32   # lanes per bit word of `running_count`


def running_count(mask):
    """Inclusive running count ``c[i] = Σ_{j ≤ i} mask[j]`` (int32 ``[N]``) of a bool ``[N]``.

    By 32-lane words: a word's bits are its lanes, so c[i] = (lanes set in the words before
    i's) + popcount(i's word masked to bits 0..i mod 32). Only the per-word counts need a
    running sum, done as running sums within rows of `WORD` words (unrolled adds) plus one
    over the row totals: ~8x cheaper on XLA's CPU backend than ``jnp.cumsum`` over 2^17 lanes,
    whose reduce-window costs ~13 ns per lane."""
    n = mask.shape[0]
    bit = jnp.arange(WORD, dtype=jnp.uint32)
    word = jnp.sum(jnp.pad(mask, (0, (-n) % WORD)).reshape(-1, WORD).astype(jnp.uint32) << bit,
                   axis=1, dtype=jnp.uint32)
    per_word = jax.lax.population_count(word).astype(jnp.int32)
    before = _running_sum(per_word) - per_word
    upto = ~(jnp.uint32(0xFFFFFFFE) << bit)              # bits 0..j set
    within = jax.lax.population_count(word[:, None] & upto[None, :]).astype(jnp.int32)
    return (before[:, None] + within).reshape(-1)[:n]


def _running_sum(x):
    """Inclusive running sum of int32 ``[W]``: unrolled within rows of `WORD`, then across them."""
    w = x.shape[0]
    rows = jnp.pad(x, (0, (-w) % WORD)).reshape(-1, WORD)
    columns = [rows[:, 0]]
    for j in range(1, WORD):
        columns.append(columns[-1] + rows[:, j])
    within = jnp.stack(columns, axis=1)
    totals = within[:, -1]
    return (within + (jnp.cumsum(totals) - totals)[:, None]).reshape(-1)[:w]


def live_first(mask, then=None):
    """The permutation ``perm [N]`` that puts the lanes where ``mask`` holds first, then (given
    ``then``) those where ``then`` holds, then the rest, each part in its original order (a
    stable partition): ``take(x, perm)`` packs them."""
    n = mask.shape[0]
    lane = jnp.arange(n, dtype=jnp.int32)
    first = running_count(mask)
    if then is None:
        pos = jnp.where(mask, first - 1, first[-1] + lane - first)
    else:
        then = then & ~mask
        second = running_count(then)
        rest = first[-1] + second[-1] + lane - first - second
        pos = jnp.where(mask, first - 1, jnp.where(then, first[-1] + second - 1, rest))
    return jnp.zeros(n, jnp.int32).at[pos].set(lane, unique_indices=True)


def pow2(k):
    """2^k as float32 for int32 ``k`` in [−126, 127], exact: the exponent bits written directly
    (``jnp.ldexp`` lowers to a power on XLA's CPU backend, ~15 ns per element)."""
    return jax.lax.bitcast_convert_type((k + 127) << 23, jnp.float32)


def hash32(x):
    """A 32-bit integer hash with full avalanche (Wellons' "lowbias32"), on uint32 arrays."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def counter_uniforms(seed, counters, index):
    """``[C, N]`` uniforms in [0, 1) (24 bits), one per counter ``counters [C]`` (uint32) and
    lane id ``index [N]`` (uint32): with s = H(seed ⊕ H(c)), u = H(H(i ⊕ s) + s) / 2³² (H:
    `hash32`). A counter-based stream, deterministic per (seed, c, i) and independent of the
    lane order; ~14x cheaper on XLA's CPU backend than threefry (0.19 against 2.6 ms for 3 x 2^16)."""
    salt = hash32(seed ^ hash32(counters))[:, None]
    bits = hash32(hash32(index[None, :] ^ salt) + salt)
    return (bits >> 8).astype(jnp.float32) * (2.0 ** -24)


def uniform(key, shape, ids=None):
    """``shape = (C, N)`` uniforms in [0, 1) from a JAX key: `counter_uniforms` seeded by the
    key's bits, counters 1..C, lane ids ``ids [N]`` (uint32; default 0..N−1) (for the large
    arrays ``jax.random.uniform`` would fill by threefry)."""
    rows, lanes = shape
    ids = jnp.arange(lanes, dtype=jnp.uint32) if ids is None else ids
    return counter_uniforms(jax.random.bits(key, dtype=jnp.uint32), jnp.arange(1, rows + 1, dtype=jnp.uint32),
                            ids)


def sincos_2pi(u):
    """``(cos 2πu, sin 2πu)`` for ``u`` in [0, 1], as vectorisable polynomials (XLA's CPU
    sin and cos cost ~4 ns each): with q = round(4u) and x = (4u − q) π/2 ∈ [−π/4, π/4],
    Taylor series to x⁹ / x⁸ (error < 3e-8), rotated by q quarter turns."""
    q = jnp.round(4.0 * u)
    x = (4.0 * u - q) * (0.5 * jnp.pi)
    x2 = x * x
    sin_x = x * (1.0 + x2 * (-1.0 / 6 + x2 * (1.0 / 120 + x2 * (-1.0 / 5040 + x2 / 362880))))
    cos_x = 1.0 + x2 * (-0.5 + x2 * (1.0 / 24 + x2 * (-1.0 / 720 + x2 / 40320)))
    k = q.astype(jnp.int32) & 3
    swap = (k & 1) == 1
    c = jnp.where(swap, sin_x, cos_x)
    s = jnp.where(swap, cos_x, sin_x)
    return jnp.where((k == 1) | (k == 2), -c, c), jnp.where(k >= 2, -s, s)


_TAN_PI_12 = 2.0 - 3.0 ** 0.5
_SQRT3 = 3.0 ** 0.5


def atan2(y, x):
    """``atan2(y, x)`` in [−π, π] as a vectorisable polynomial (XLA's CPU atan2 costs ~30 ns).

    With a = min(|x|, |y|) / max(|x|, |y|) ∈ [0, 1]: for a > tan(π/12),
    atan a = π/6 + atan b with b = (√3 a − 1) / (a + √3), so |b| ≤ tan(π/12) either way and
    the Taylor series of atan b to b¹¹ is exact to float32 (truncation < 3e-9); then the octant.
    ``atan2(0, 0) = 0``."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = jnp.where(big > 0, small / jnp.where(big > 0, big, 1.0), 0.0)
    reduced = a > _TAN_PI_12
    b = jnp.where(reduced, (_SQRT3 * a - 1.0) / (a + _SQRT3), a)
    b2 = b * b
    r = b * (1.0 + b2 * (-1.0 / 3 + b2 * (1.0 / 5 + b2 * (-1.0 / 7 + b2 * (1.0 / 9 - b2 / 11)))))
    r = jnp.where(reduced, jnp.pi / 6 + r, r)
    r = jnp.where(ay > ax, 0.5 * jnp.pi - r, r)
    r = jnp.where(x < 0, jnp.pi - r, r)
    return jnp.where(y < 0, -r, r)


def luminance(rgb):
    """Rec. 709 luminance of ``[3, ...]`` linear RGB (the weights Mitsuba 3 uses)."""
    return 0.212671 * rgb[0] + 0.715160 * rgb[1] + 0.072169 * rgb[2]


def once(fn, *args):
    """``fn(*args)``, computed once into buffers before any consumer runs.

    XLA on CPU fuses a producer into every consumer and recomputes it there (and drops
    ``lax.optimization_barrier``), which multiplies the cost of long element-wise chains such
    as intersection → surface → BSDF (measured 4x on a whole bounce). A conditional is a
    fusion boundary: ``fn`` runs as its taken branch, under the predicate
    ``(bits | 1) != 0`` of the first argument element, which is always true but
    cannot be folded by the compiler (the zeros branch never runs). Computing inside the
    branch, rather than passing finished values through it, avoids copying them.
    """
    leaves = [x for x in jax.tree.leaves(args) if jnp.size(x) > 0]
    if not leaves:
        return fn(*args)
    first = jnp.ravel(leaves[0])[0]
    bits = jax.lax.bitcast_convert_type(jnp.asarray(first, jnp.float32), jnp.uint32)
    shapes = jax.eval_shape(fn, *args)
    return jax.lax.cond((bits | 1) != 0, fn,
                        lambda *_: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes),
                        *args)
