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


def luminance(rgb):
    """Rec. 709 luminance of ``[3, ...]`` linear RGB (the weights Mitsuba 3 uses)."""
    return 0.212671 * rgb[0] + 0.715160 * rgb[1] + 0.072169 * rgb[2]


def materialize(tree):
    """``tree`` unchanged, computed once into buffers before any consumer runs.

    XLA on CPU fuses a producer into every consumer and recomputes it there (and drops
    ``lax.optimization_barrier``), which multiplies the cost of long element-wise chains such
    as intersection → surface → BSDF (measured 4x on a whole bounce). A conditional is a
    fusion boundary: its predicate ``(bits | 1) != 0`` of the first leaf's first element is
    always true, but the compiler cannot fold it (the zeros branch never runs).
    """
    first = jnp.ravel(jax.tree.leaves(tree)[0])[0]
    bits = jax.lax.bitcast_convert_type(first.astype(jnp.float32), jnp.uint32)
    return jax.lax.cond((bits | 1) != 0, lambda t: t,
                        lambda t: jax.tree.map(jnp.zeros_like, t), tree)
