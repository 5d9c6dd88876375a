"""Isotropic GGX (Trowbridge–Reitz) microfacet distribution with Smith masking.

Vectors are local-frame (z = macro normal) and indexable by component: a ``[3, N]`` array or
a tuple of three ``[N]`` arrays. The BSDF code passes tuples: stacking into ``[3, N]`` and
slicing again makes XLA on CPU re-fuse (recompute) the sin/cos of a sampled normal into more
consumers (measured: visible-normal sampling alone 2x slower). ``alpha`` is ``[N]`` (> 0).
Every function is finite for any input, including grazing directions.
"""
import jax.numpy as jnp

from jaxppg.vecmath import dot, sincos_2pi


def unit(x, y, z):
    """``(x, y, z) / |(x, y, z)|`` as a tuple; the zero vector stays zero."""
    n2 = x * x + y * y + z * z
    inv = jnp.where(n2 > 0.0, 1.0 / jnp.sqrt(jnp.where(n2 > 0.0, n2, 1.0)), 0.0)
    return x * inv, y * inv, z * inv


def ggx_d(m, alpha):
    """D(m) = 1 / (π α² ((m_x² + m_y²)/α² + m_z²)²) for m_z > 0, else 0.

    Values with D·cos θ_m ≤ 1e-20 are flushed to 0, as Mitsuba 3 does.
    """
    a2 = alpha * alpha
    q = (m[0] * m[0] + m[1] * m[1]) / a2 + m[2] * m[2]
    d = 1.0 / jnp.maximum(jnp.pi * a2 * q * q, 1e-30)
    return jnp.where(d * m[2] > 1e-20, d, 0.0)


def smith_g1(v, m, alpha):
    """Smith masking G1(v, m) = 2 / (1 + √(1 + α² tan²θ_v)), 0 when v sees the back of m."""
    xy2 = alpha * alpha * (v[0] * v[0] + v[1] * v[1])
    tan2 = xy2 / jnp.maximum(v[2] * v[2], 1e-30)
    g = jnp.where(xy2 == 0.0, 1.0, 2.0 / (1.0 + jnp.sqrt(1.0 + tan2)))
    return jnp.where(dot(v, m) * v[2] > 0.0, g, 0.0)


def sample_visible(wi, alpha, u):
    """A microfacet normal (tuple) drawn from the visible-normal density of :func:`visible_pdf`.

    Dupuy & Benyoub 2023 ("Sampling Visible GGX Normals with Spherical Caps"): stretch wi to
    the α = 1 configuration, sample the spherical cap z ∈ [−wi_z, 1] uniformly, add wi, and
    unstretch. ``wi`` must have wi_z > 0; ``u`` is ``[2, N]``.
    """
    wx, wy, wz = unit(alpha * wi[0], alpha * wi[1], wi[2])
    cos_phi, sin_phi = sincos_2pi(u[0])
    z = (1.0 - u[1]) * (1.0 + wz) - wz
    r = jnp.sqrt(jnp.maximum(1.0 - z * z, 0.0))
    return unit(alpha * (r * cos_phi + wx), alpha * (r * sin_phi + wy),
                jnp.maximum(z + wz, 0.0))


def visible_pdf(wi, m, alpha):
    """D_wi(m) = G1(wi, m) max(wi·m, 0) D(m) / wi_z, the density of :func:`sample_visible`."""
    return (smith_g1(wi, m, alpha) * jnp.maximum(dot(wi, m), 0.0) * ggx_d(m, alpha)
            / jnp.maximum(wi[2], 1e-30))
