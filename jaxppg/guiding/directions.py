"""World directions <-> the unit square of the D-tree (cylindrical equal-area map).

    u = (cos θ + 1) / 2 = (z + 1) / 2,     v = φ / 2π,  φ = atan2(y, x) wrapped to [0, 2π)

with θ measured from +z. The map is area preserving up to a constant: the sphere (4π sr)
maps onto the unit square (area 1), so |dω / du dv| = 4π everywhere and a density p(u, v) on
the square is p / 4π per steradian. Both coordinates are returned in [0, 1) (the closed end
is pulled in by one ulp) so that a quadtree descent never steps outside the square.
"""
import jax.numpy as jnp
import numpy as np

from ..backend import atan2, sincos_2pi

FOUR_PI = 4.0 * jnp.pi
INV_FOUR_PI = 1.0 / FOUR_PI
ONE_MINUS = float(np.nextafter(np.float32(1.0), np.float32(0.0)))  # largest float32 < 1


def to_square(w):
    """Unit directions ``[3, N]`` -> ``[2, N]`` coordinates ``(u, v)`` in ``[0, 1)``."""
    u = jnp.clip((w[2] + 1.0) * 0.5, 0.0, ONE_MINUS)
    v = atan2(w[1], w[0]) * (0.5 / jnp.pi)
    v = jnp.where(v < 0.0, v + 1.0, v)
    return jnp.stack([u, jnp.clip(v, 0.0, ONE_MINUS)])


def from_square(uv):
    """Inverse of :func:`to_square`: ``[2, N]`` -> unit directions ``[3, N]``."""
    z = jnp.clip(2.0 * uv[0] - 1.0, -1.0, 1.0)
    r = jnp.sqrt(jnp.maximum(0.0, 1.0 - z * z))
    cos_phi, sin_phi = sincos_2pi(uv[1])
    return jnp.stack([r * cos_phi, r * sin_phi, z])
