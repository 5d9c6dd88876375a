"""Isotropic GGX (Trowbridge–Reitz) and Beckmann microfacet distributions with Smith masking.

Vectors are local-frame (z = macro normal) and indexable by component: a ``[3, N]`` array or
a tuple of three ``[N]`` arrays. The BSDF code passes tuples: stacking into ``[3, N]`` and
slicing again makes XLA on CPU re-fuse (recompute) the sin/cos of a sampled normal into more
consumers (measured: visible-normal sampling alone 2x slower). ``alpha`` is ``[N]`` (> 0);
``beckmann`` is ``bool [N]``, the material's distribution (GGX where false), and selects
between the two only where their formulas differ. Every function is finite for any input,
including grazing directions.

`interface_albedos` is host-side: Mitsuba 3's precomputed albedos of a rough dielectric
interface, which its ``roughplastic`` reads.
"""
from functools import lru_cache, partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erf, erfinv

from jaxppg.render import fresnel
from jaxppg.backend import sincos_2pi
from jaxppg.vecmath import divide_where, dot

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
    tan2 = xy2 / jnp.maximum(v[2] * v[2], np.finfo(np.float32).tiny)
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
    cos_phi = divide_where(sin_t > 0.0, s[0], sin_t, 1.0)
    sin_phi = divide_where(sin_t > 0.0, s[1], sin_t)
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


def _ggx_visible_disk_11(s, u):
    """An α = 1 GGX visible normal for the unit direction ``s`` by Heitz's disk warp
    ("Sampling the GGX Distribution of Visible Normals", 2018) as Mitsuba 3 maps ``u``: a
    concentric (Shirley–Chiu) disk point (x, y), y ← (1 − h) √(1 − x²) + h y with
    h = (1 + cos θ)/2, lifted to the hemisphere about s (z = √(1 − x² − y²)) along the axes
    (0, −1, 0), (−cos θ, 0, sin θ), s of s's azimuthal frame, then turned by that azimuth."""
    sin_t = jnp.sqrt(s[0] * s[0] + s[1] * s[1])
    cos_phi = divide_where(sin_t > 0.0, s[0], sin_t, 1.0)
    sin_phi = divide_where(sin_t > 0.0, s[1], sin_t)
    cos_t = s[2]
    a, b = 2.0 * u[0] - 1.0, 2.0 * u[1] - 1.0
    first = jnp.abs(a) >= jnp.abs(b)
    r = jnp.where(first, a, b)
    ratio = jnp.where(first, b, a) / jnp.where(r != 0.0, r, 1.0)
    phi = jnp.where(first, 0.25 * jnp.pi * ratio, 0.5 * jnp.pi - 0.25 * jnp.pi * ratio)
    x, y = r * jnp.cos(phi), r * jnp.sin(phi)
    h = 0.5 * (1.0 + cos_t)
    y = (1.0 - h) * jnp.sqrt(jnp.maximum(1.0 - x * x, 0.0)) + h * y
    z = jnp.sqrt(jnp.maximum(1.0 - x * x - y * y, 0.0))
    nx, ny, nz = sin_t * z - cos_t * y, -x, cos_t * z + sin_t * y
    return cos_phi * nx - sin_phi * ny, sin_phi * nx + cos_phi * ny, nz


ALBEDO_RES = 64   # entries of the transmittance table of `interface_albedos`


@partial(jax.jit, static_argnames=("beckmann", "res", "reflect"))
def _interface_albedo(mu, alpha, eta, beckmann, res, reflect):
    """Σ over Gauss–Legendre nodes u (res² of them, on [0, 1]²) of G1(wo, m) F or (1 − F),
    m drawn by Mitsuba 3's mapping of u (`_ggx_visible_disk_11`, `_beckmann_visible_11`)
    for wi = (√(1 − μ²), 0, μ), wo its reflection (kept above) or refraction (kept below)."""
    x, w = np.polynomial.legendre.leggauss(res)
    u = np.stack(np.meshgrid(0.5 * x + 0.5, 0.5 * x + 0.5)).reshape(2, 1, -1).astype(np.float32)
    weight = (0.25 * np.outer(w, w)).reshape(-1).astype(np.float32)
    shape = (mu.shape[0], weight.size)
    wi = tuple(jnp.broadcast_to(c[:, None], shape)
               for c in (jnp.sqrt(1.0 - mu * mu), jnp.zeros_like(mu), mu))
    s = unit(alpha * wi[0], alpha * wi[1], wi[2])
    m = (_beckmann_visible_11 if beckmann else _ggx_visible_disk_11)(s, u)
    m = unit(alpha * m[0], alpha * m[1], m[2])
    dot_i = dot(wi, m)
    f, cos_t, _, eta_ti = fresnel.dielectric(dot_i, eta)
    if reflect:
        wo = tuple(2.0 * dot_i * mc - ic for mc, ic in zip(m, wi))
        value = jnp.where(wo[2] > 0.0, f, 0.0)
    else:
        wo = tuple(mc * (dot_i * eta_ti + cos_t) - ic * eta_ti for mc, ic in zip(m, wi))
        value = jnp.where(wo[2] < 0.0, 1.0 - f, 0.0)
    g1 = smith_g1(wo, m, jnp.full(shape, alpha), jnp.full(shape, beckmann))
    return jnp.sum(value * g1 * weight, axis=-1)


@lru_cache(maxsize=256)
def interface_albedos(alpha, beckmann, eta):
    """Mitsuba 3's precomputed albedos of a rough dielectric interface (relative IOR ``eta``
    = n_int / n_ext, isotropic ``alpha``), host-side floats:

    t(μ) = ∫ D_wi(m) (1 − F(wi·m, η)) G1(wo, m) dm, the transmittance into the interior of
           wi at cos θ = μ (wo its refraction), tabulated at μ_k = max(k / 63, 10⁻⁶),
           k = 0 … 63;
    R    = 2 Σ_k μ_k r(μ_k) / 64, the interior's diffuse reflectance, r(μ) the same
           integral for reflection (F instead of 1 − F) of the interior's relative IOR 1/η.

    Both integrals are Mitsuba's quadrature over its sampling space ([0, 1]², res² Gauss–
    Legendre nodes, res = 32 where the IOR ratio exceeds 1, else 128) in float32, with its
    own mapping of the samples, so that the numbers are Mitsuba's. Returns ``(t, R)``.
    """
    mu = jnp.asarray(np.maximum(np.linspace(0.0, 1.0, ALBEDO_RES), 1e-6), jnp.float32)

    def albedo(e, reflect):
        return _interface_albedo(mu, jnp.float32(alpha), jnp.float32(e), beckmann=bool(beckmann),
                                 res=32 if e > 1.0 else 128, reflect=reflect)
    t = np.asarray(albedo(eta, False), np.float64)
    r = np.asarray(albedo(1.0 / eta, True), np.float64)
    return tuple(float(v) for v in t), float(2.0 * np.mean(r * np.asarray(mu)))
