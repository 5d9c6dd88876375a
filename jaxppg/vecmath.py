"""Vector helpers for structure-of-arrays batches.

A batch of N vectors is an array of shape ``[3, N]`` (x, y, z rows), so that every
component is contiguous and XLA fuses the element-wise math; scalars per item are ``[N]``.
"""
import jax
import jax.numpy as jnp

from . import backend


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


def divide_where(ok, a, b, otherwise=0.0):
    """``a / b`` where ``ok``, ``otherwise`` elsewhere. Outside ``ok`` the division sees
    b = 1, so a zero (or non-finite) ``b`` there puts no NaN or Inf into the value or its
    gradient; ``ok`` must exclude b = 0."""
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), otherwise)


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


def live_first(mask, then=None):
    """The permutation ``perm [N]`` that puts the lanes where ``mask`` holds first, then (given
    ``then``) those where ``then`` holds, then the rest, each part in its original order (a
    stable partition): ``backend.take(x, perm)`` packs them."""
    n = mask.shape[0]
    lane = jnp.arange(n, dtype=jnp.int32)
    first = backend.running_count(mask)
    if then is None:
        pos = jnp.where(mask, first - 1, first[-1] + lane - first)
    else:
        then = then & ~mask
        second = backend.running_count(then)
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


def luminance(rgb):
    """Rec. 709 luminance of ``[3, ...]`` linear RGB (the weights Mitsuba 3 uses)."""
    return 0.212671 * rgb[0] + 0.715160 * rgb[1] + 0.072169 * rgb[2]
