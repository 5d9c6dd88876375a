"""Isotropic GGX (Trowbridge–Reitz) and Beckmann microfacet distributions with Smith masking.

Vectors are local-frame (z = macro normal) and indexable by component: a ``[3, N]`` array or
a tuple of three ``[N]`` arrays. The BSDF code passes tuples: stacking into ``[3, N]`` and
slicing again makes XLA on CPU re-fuse (recompute) the sin/cos of a sampled normal into more
consumers (measured: visible-normal sampling alone 2x slower). ``alpha`` is ``[N]`` (> 0);
``beckmann`` is ``bool [N]``, the material's distribution (GGX where false), and selects
between the two only where their formulas differ. Every function is finite for any input,
including grazing directions.
"""
import jax.numpy as jnp
from jax.scipy.special import erf, erfinv

from jaxppg.vecmath import dot, sincos_2pi

INV_SQRT_PI = 0.5641895835477563


def unit(x, y, z):
    """``(x, y, z) / |(x, y, z)|`` as a tuple; the zero vector stays zero."""
    n2 = x * x + y * y + z * z
    inv = jnp.where(n2 > 0.0, 1.0 / jnp.sqrt(jnp.where(n2 > 0.0, n2, 1.0)), 0.0)
    return x * inv, y * inv, z * inv


def d(m, alpha, beckmann):
    """The normal distribution D(m), with t = (m_x² + m_y²)/α²:

    GGX        D = 1 / (π α² (t + m_z²)²),
    Beckmann   D = exp(−t / m_z²) / (π α² m_z⁴).

    Values with D·cos θ_m ≤ 1e-20 (so all with m_z ≤ 0) are flushed to 0, as Mitsuba 3 does.
    """
    a2 = alpha * alpha
    z2 = m[2] * m[2]
    t = (m[0] * m[0] + m[1] * m[1]) / a2
    q = jnp.where(beckmann, z2, t + z2)
    num = jnp.where(beckmann, jnp.exp(-t / jnp.maximum(z2, 1e-30)), 1.0)
    value = num / jnp.maximum(jnp.pi * a2 * q * q, 1e-30)
    return jnp.where(value * m[2] > 1e-20, value, 0.0)


def smith_g1(v, m, alpha, beckmann):
    """Smith masking G1(v, m), 0 when v sees the back of m, 1 at normal incidence; with
    a = 1 / (α tan θ_v):

    GGX        G1 = 2 / (1 + √(1 + 1/a²)),
    Beckmann   Mitsuba 3's rational fit (relative error < 0.35 %) of the exact
               2 / (1 + erf a + e^{−a²} / (a √π)):
               G1 = (3.535 a + 2.181 a²) / (1 + 2.276 a + 2.577 a²) for a < 1.6, else 1.
    """
    xy2 = alpha * alpha * (v[0] * v[0] + v[1] * v[1])
    tan2 = xy2 / jnp.maximum(v[2] * v[2], 1e-30)
    a = 1.0 / jnp.sqrt(jnp.maximum(tan2, 1e-30))
    g_beckmann = jnp.where(a >= 1.6, 1.0,
                           (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a))
    g = jnp.where(beckmann, g_beckmann, 2.0 / (1.0 + jnp.sqrt(1.0 + tan2)))
    g = jnp.where(xy2 == 0.0, 1.0, g)
    return jnp.where(dot(v, m) * v[2] > 0.0, g, 0.0)


def _ggx_visible_11(s, u):
    """An α = 1 GGX visible normal for the unit direction ``s`` (Dupuy & Benyoub 2023,
    "Sampling Visible GGX Normals with Spherical Caps"): z uniform on the spherical cap
    [−s_z, 1], plus s."""
    cos_phi, sin_phi = sincos_2pi(u[0])
    z = (1.0 - u[1]) * (1.0 + s[2]) - s[2]
    r = jnp.sqrt(jnp.maximum(1.0 - z * z, 0.0))
    return r * cos_phi + s[0], r * sin_phi + s[1], jnp.maximum(z + s[2], 0.0)


def _beckmann_visible_11(s, u):
    """An α = 1 Beckmann visible normal for the unit direction ``s``, by slopes as Mitsuba 3
    samples them (Jakob's numerical inversion of Heitz & d'Eon 2014).

    In the frame turned by s's azimuth φ, with θ its polar angle, the slope x̃ along s has the
    CDF C(x) ∝ 1 + x + tan θ e^{−x̃²}/√π in x = erf x̃ ∈ [−1, erf cot θ]; C(x) = u₀ C(erf cot θ)
    is solved by three Newton steps (C' = 1 − x̃ tan θ) from the exact solution at θ = π/2.
    The other slope is Gaussian, ỹ = erfinv(2u₁ − 1). The normal is (−x̃, −ỹ, 1) turned by φ.
    """
    sin_t = jnp.sqrt(s[0] * s[0] + s[1] * s[1])
    cos_phi = jnp.where(sin_t > 0.0, s[0] / jnp.where(sin_t > 0.0, sin_t, 1.0), 1.0)
    sin_phi = jnp.where(sin_t > 0.0, s[1] / jnp.where(sin_t > 0.0, sin_t, 1.0), 0.0)
    tan_t = sin_t / jnp.maximum(s[2], 1e-7)
    cot_t = s[2] / jnp.maximum(sin_t, 1e-30)
    u0, u1 = (jnp.clip(c, 1e-6, 1.0 - 1e-6) for c in u)
    top = erf(cot_t)
    x = top - (top + 1.0) * erf(jnp.sqrt(-jnp.log(u0)))
    target = u0 * (1.0 + top + INV_SQRT_PI * tan_t * jnp.exp(-cot_t * cot_t))
    lim = 1.0 - 1e-7
    for _ in range(3):
        slope = erfinv(x)
        value = 1.0 + x + INV_SQRT_PI * tan_t * jnp.exp(-slope * slope) - target
        x = jnp.clip(x - value / (1.0 - slope * tan_t), -lim, lim)
    sx, sy = erfinv(x), erfinv(2.0 * u1 - 1.0)
    return sy * sin_phi - sx * cos_phi, -sx * sin_phi - sy * cos_phi, jnp.ones_like(sx)


def sample_visible(wi, alpha, u, beckmann):
    """A microfacet normal (tuple) drawn from the visible-normal density of :func:`visible_pdf`:
    stretch wi to the α = 1 configuration, draw an α = 1 visible normal there, and unstretch
    (x, y scaled by α). ``wi`` must have wi_z > 0; ``u`` is ``[2, N]``."""
    s = unit(alpha * wi[0], alpha * wi[1], wi[2])
    m = tuple(jnp.where(beckmann, b, g)
              for b, g in zip(_beckmann_visible_11(s, u), _ggx_visible_11(s, u)))
    return unit(alpha * m[0], alpha * m[1], m[2])


def visible_pdf(wi, m, alpha, beckmann):
    """D_wi(m) = G1(wi, m) max(wi·m, 0) D(m) / wi_z, the density of :func:`sample_visible`."""
    return (smith_g1(wi, m, alpha, beckmann) * jnp.maximum(dot(wi, m), 0.0)
            * d(m, alpha, beckmann) / jnp.maximum(wi[2], 1e-30))
