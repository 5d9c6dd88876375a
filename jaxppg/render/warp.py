"""Warps from the unit square to directions and triangles, each with its density.

Inputs ``u`` are ``[2, N]`` uniforms in [0, 1)²; directions are ``[3, N]`` unit vectors in the
local frame (z up); densities are per unit solid angle (per unit reference-triangle area for
the triangle warp).
"""
import jax.numpy as jnp

from ..backend import sincos_2pi

INV_PI = 1.0 / jnp.pi


def ring(z, turns):
    """The unit vector with height ``z`` and azimuth ``2π · turns``."""
    r = jnp.sqrt(jnp.maximum(1.0 - z * z, 0.0))
    cos_phi, sin_phi = sincos_2pi(turns)
    return jnp.stack([r * cos_phi, r * sin_phi, z])


def cosine_hemisphere(u):
    """Malley's method: a uniform disk point (r = √u₀, φ = 2πu₁) lifted to the hemisphere.

    Density ``cos θ / π`` on z > 0.
    """
    r = jnp.sqrt(u[0])
    cos_phi, sin_phi = sincos_2pi(u[1])
    return jnp.stack([r * cos_phi, r * sin_phi, jnp.sqrt(jnp.maximum(1.0 - u[0], 0.0))])


def cosine_hemisphere_pdf(v):
    """``max(cos θ, 0) / π``."""
    return jnp.maximum(v[2], 0.0) * INV_PI


def uniform_sphere(u):
    """z = 1 − 2u₀, φ = 2πu₁ (Archimedes): density 1 / 4π."""
    return ring(1.0 - 2.0 * u[0], u[1])


def uniform_sphere_pdf(v):
    """``1 / 4π`` everywhere."""
    return jnp.full(v.shape[1:], 0.25 * INV_PI, v.dtype)


def uniform_hemisphere(u):
    """z = u₀, φ = 2πu₁: density 1 / 2π on z ≥ 0."""
    return ring(u[0], u[1])


def uniform_hemisphere_pdf(v):
    """``1 / 2π`` on z ≥ 0, else 0."""
    return jnp.where(v[2] >= 0.0, 0.5 * INV_PI, 0.0)


def uniform_triangle(u):
    """Barycentrics ``(b1, b2)`` uniform on the reference triangle b1, b2 ≥ 0, b1 + b2 ≤ 1.

    With t = √u₀: b1 = 1 − t, b2 = u₁ t. The point is p0 + b1 (p1 − p0) + b2 (p2 − p0); its
    density per unit area of a triangle of area A is 1 / A.
    """
    t = jnp.sqrt(u[0])
    return 1.0 - t, u[1] * t


def uniform_triangle_pdf(b1, b2):
    """Density 2 inside the reference triangle (area 1/2), 0 outside."""
    inside = (b1 >= 0.0) & (b2 >= 0.0) & (b1 + b2 <= 1.0)
    return jnp.where(inside, 2.0, 0.0)
