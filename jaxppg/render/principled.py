"""Mitsuba 3's ``principled`` BSDF (Burley's Disney BSDF as Mitsuba 3.9 implements it).

Host side, `parameters` resolves a ``<bsdf type="principled">``'s plain values (floats and
rgb; a textured ``base_color`` arrives as its mean, and `bsdf` replaces the row's base colour
by the lookup per hit) with Mitsuba's names and defaults into `PrincipledParameters`, and
`pack_row` flattens them into a float32 row of `ROW` columns (`COLUMNS`). On the device,
`eval_pdf` and `sample` take those rows per ray, ``[ROW, N]``, and work like the BSDFs of
`bsdf` in the local shading frame (z = normal, ``wi`` towards the previous vertex, ``[3, N]``
directions, f·|cos θo| in radiance mode). Every lobe is smooth: no sample is a delta.

The lobes, with brdf = (1 − metallic)(1 − spec_trans), bsdf = (1 − metallic) spec_trans,
h the (generalised) half-vector turned to z > 0 and schlick(c) = (1 − c)⁵:

* main specular reflection (both sides), anisotropic GGX with α = max(0.001, r² / a) and
  max(0.001, r² a) along x and y, a = √(1 − 0.9 anisotropic), r the roughness:
  F_p D G / (4 |cos θi|); F_p the principled Fresnel (`_principled_fresnel`);
* specular transmission: √base_color · bsdf · (1 − F) D G |wi·h| |wo·h|
  / (|cos θi| (wi·h + η wo·h)²) (the radiance scaling 1/η² cancels the Jacobian's η²);
* clearcoat (front side): 0.25 clearcoat F_cc D_cc G_cc |cos θo|, Mitsuba's form (without
  the 1 / (4 cos θi cos θo) of Burley's), F_cc Schlick's with R0 = 0.04, D_cc Burley's GTR1
  of α = lerp(0.1, 0.001, clearcoat_gloss), G_cc the Smith GGX masking of α = 0.25;
* diffuse (front side): brdf · base_color / π · lerp(f_d + f_r, f_ss, flatness) |cos θo|
  with Burley's diffuse f_d = (1 − F_i/2)(1 − F_o/2), retro-reflection
  f_r = R (F_o + F_i + F_o F_i (R − 1)), R = 2 r (wo·h)², and the Hanrahan–Krueger-like
  f_ss = 1.25 (F_ss (1 / (|cos θi| + |cos θo|) − 1/2) + 1/2),
  F_ss = lerp(1, R/2, F_o) lerp(1, R/2, F_i), F_{i,o} = schlick(|cos θ_{i,o}|);
* sheen, where the diffuse lobe is on: sheen (1 − metallic) schlick(wo·h) C_sheen |cos θo|,
  C_sheen = lerp(1, base_color / luminance, sheen_tint).

Sampling picks, from the front, the diffuse lobe (cosine hemisphere), the clearcoat (GTR1
normals), the transmission or the main reflection (GGX visible normals of ±wi) with
probabilities ∝ brdf · diffuse_reflectance_sampling_rate, clearcoat / 4 ·
clearcoat_sampling_rate, bsdf (1 − F) · s and (1 − bsdf (1 − F)) · s, s =
main_specular_sampling_rate; from the back (only where bsdf > 0) reflection or
transmission with probabilities F and 1 − F, F the dielectric Fresnel at the sampled normal.
"""
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxppg.render import fresnel, microfacet, warp
from jaxppg.render.plugin_values import real, rgb
from jaxppg.backend import once, sincos_2pi
from jaxppg.vecmath import divide_where, dot

PLUGIN = "principled"

# BT.709 luminance weights of linear RGB (Mitsuba 3's `luminance` in RGB mode)
LUMINANCE = (0.212671, 0.715160, 0.072169)
CLEARCOAT_MASKING_ALPHA = 0.25


class PrincipledParameters(NamedTuple):
    """Mitsuba 3's parameters of the principled BSDF, ``eta`` resolved (from ``specular``).

    On the host plain floats (``base_color`` an rgb tuple); `unpack` gives the same fields
    as per-ray arrays (``base_color`` ``[3, N]``, the others ``[N]``).
    """
    base_color: object
    roughness: object
    anisotropic: object
    metallic: object
    spec_trans: object
    eta: object
    spec_tint: object
    sheen: object
    sheen_tint: object
    flatness: object
    clearcoat: object
    clearcoat_gloss: object
    diffuse_reflectance_sampling_rate: object
    main_specular_sampling_rate: object
    clearcoat_sampling_rate: object


COLUMNS = ("base_color_r", "base_color_g", "base_color_b") + PrincipledParameters._fields[1:]
ROW = len(COLUMNS)   # floats per packed material

# [0, 1]-valued parameters (besides base_color) and their defaults
_UNIT = {"roughness": 0.5, "anisotropic": 0.0, "metallic": 0.0, "spec_trans": 0.0,
         "specular": 0.5, "spec_tint": 0.0, "sheen": 0.0, "sheen_tint": 0.0, "flatness": 0.0,
         "clearcoat": 0.0, "clearcoat_gloss": 0.0}
_RATES = ("diffuse_reflectance_sampling_rate", "main_specular_sampling_rate",
          "clearcoat_sampling_rate")
ALLOWED = {"base_color", "eta", *_UNIT, *_RATES}


def _eta_of_specular(specular):
    """Mitsuba's η = 2 / (1 − √(0.08 specular)) − 1, in float32 as it computes it."""
    one = np.float32(1.0)
    s = np.float32(specular)
    return float(np.float32(2.0) * (one / (one - np.sqrt(np.float32(0.08) * s))) - one)


def parameters(props: dict) -> PrincipledParameters:
    """`PrincipledParameters` from a ``principled``'s parsed ``props`` (plain values).

    Mitsuba 3's defaults: base_color 0.5, roughness 0.5, specular 0.5 (η ≈ 1.5), every
    other parameter 0 and the three sampling rates 1. ``eta`` and ``specular`` exclude each
    other; with spec_trans > 0, η = 1 becomes 1.001 and specular = 0 becomes 0.001, as in
    Mitsuba. Mitsuba's documented ranges are enforced: base_color and the other parameters
    in [0, 1], η > 0, sampling rates ≥ 0 with a positive sum of front-side lobe rates.
    Raises ``ValueError`` naming the parameter.
    """
    for name in props:
        if name not in ALLOWED:
            raise ValueError(f"{PLUGIN}: unsupported parameter '{name}' "
                             f"(supported: {', '.join(sorted(ALLOWED))})")
    base = rgb(PLUGIN, "base_color", props.get("base_color", 0.5))
    if not all(0.0 <= c <= 1.0 for c in base):
        raise ValueError(f"{PLUGIN}: parameter 'base_color' must lie in [0, 1], got {base}")
    unit = {}
    for name, default in _UNIT.items():
        unit[name] = real(PLUGIN, name, props.get(name, default))
        if not 0.0 <= unit[name] <= 1.0:
            raise ValueError(f"{PLUGIN}: parameter '{name}' must lie in [0, 1], got {unit[name]}")
    rates = {}
    for name in _RATES:
        rates[name] = real(PLUGIN, name, props.get(name, 1.0))
        if rates[name] < 0.0:
            raise ValueError(f"{PLUGIN}: parameter '{name}' must be non-negative, "
                             f"got {rates[name]}")
    transmits = unit["spec_trans"] != 0.0
    if "eta" in props:
        if "specular" in props:
            raise ValueError(f"{PLUGIN}: give either parameter 'eta' or 'specular', not both")
        eta = real(PLUGIN, "eta", props["eta"])
        if eta <= 0.0:
            raise ValueError(f"{PLUGIN}: parameter 'eta' must be positive, got {eta}")
        eta = float(np.float32(1.001)) if transmits and eta == 1.0 else eta
    else:
        specular = unit["specular"]
        eta = _eta_of_specular(1e-3 if transmits and specular == 0.0 else specular)
    del unit["specular"]
    brdf = (1.0 - unit["metallic"]) * (1.0 - unit["spec_trans"])
    if (rates["main_specular_sampling_rate"] + 0.25 * unit["clearcoat"]
            * rates["clearcoat_sampling_rate"]
            + brdf * rates["diffuse_reflectance_sampling_rate"]) <= 0.0:
        raise ValueError(f"{PLUGIN}: parameter 'main_specular_sampling_rate' must be positive "
                         "where no other lobe is sampled")
    return PrincipledParameters(base_color=base, eta=eta, **unit, **rates)


def pack_row(p: PrincipledParameters) -> np.ndarray:
    """The float32 row ``[ROW]`` of ``p``, in the order of `COLUMNS`."""
    return np.array([*p.base_color, *p[1:]], np.float32)


# ---------------------------------------------------------------------------------------------
# Device side


def unpack(row) -> PrincipledParameters:
    """The per-ray parameters of rows ``[ROW, N]``."""
    return PrincipledParameters(row[0:3], *row[3:ROW])


def _schlick_weight(c):
    """(1 − c)⁵, c clipped to [0, 1]."""
    m = jnp.clip(1.0 - c, 0.0, 1.0)
    return jnp.square(jnp.square(m)) * m


def _schlick(r0, cos, eta):
    """Schlick's Fresnel R0 + (1 − R0) schlick(c) at a microfacet of cosine ``cos`` (< 0
    from inside): c = |cos θ| where the IOR ratio η_it across it exceeds 1, else the
    refracted cosine cos θt (0, i.e. F = 1, under total internal reflection)."""
    outside = cos >= 0.0
    eta_it = jnp.where(outside, eta, 1.0 / eta)
    cos_t2 = 1.0 - (1.0 - cos * cos) / (eta_it * eta_it)
    c = jnp.where(eta_it > 1.0, jnp.abs(cos), jnp.sqrt(jnp.maximum(cos_t2, 0.0)))
    w = _schlick_weight(c)
    return w + (1.0 - w) * r0


def _tint(base):
    """``[3, N]`` base_color / luminance(base_color), 1 where that luminance is 0."""
    lum = sum(w * c for w, c in zip(LUMINANCE, base))
    return divide_where(lum > 0.0, base, lum, 1.0)


def _principled_fresnel(p, f_dielectric, cos, front, w_bsdf):
    """``[3, N]`` F_p at wi·h = ``cos``: from the front
    (1 − metallic)(1 − spec_tint) F + metallic · Schlick(base_color)
    + (1 − metallic) spec_tint · Schlick(tint · ((η_it − 1)/(η_it + 1))²),
    from the back bsdf · F; F the dielectric Fresnel."""
    eta_it = jnp.where(cos >= 0.0, p.eta, 1.0 / p.eta)
    r0 = jnp.square((eta_it - 1.0) / (eta_it + 1.0)) * _tint(p.base_color)
    schlick = (p.metallic * _schlick(p.base_color, cos, p.eta)
               + (1.0 - p.metallic) * p.spec_tint * _schlick(r0, cos, p.eta))
    outside = (1.0 - p.metallic) * (1.0 - p.spec_tint) * f_dielectric + schlick
    return jnp.where(front, outside, w_bsdf * f_dielectric)


class _GGX(NamedTuple):
    """The anisotropic GGX of α_x, α_y through `microfacet`'s isotropic functions: with
    α = √(α_x α_y) and k = √(α_x / α_y), D(m) = D_α(m_x / k, m_y k, m_z) and
    G1(v, m) = G1_α((v_x k, v_y / k, v_z), (m_x / k, m_y k, m_z)) (dot products unchanged)."""
    alpha: object
    k: object

    @staticmethod
    def of(p):
        """Mitsuba's α_x = max(0.001, r²/a), α_y = max(0.001, r² a), a = √(1 − 0.9 anisotropic)."""
        r2 = jnp.square(p.roughness)
        aspect = jnp.sqrt(1.0 - 0.9 * p.anisotropic)
        ax, ay = jnp.maximum(0.001, r2 / aspect), jnp.maximum(0.001, r2 * aspect)
        return _GGX(jnp.sqrt(ax * ay), jnp.sqrt(ax / ay))

    def vector(self, v):
        return v[0] * self.k, v[1] / self.k, v[2]

    def normal(self, m):
        return m[0] / self.k, m[1] * self.k, m[2]

    def d(self, m):
        return microfacet.d(self.normal(m), self.alpha, False)

    def g1(self, v, m):
        return microfacet.smith_g1(self.vector(v), self.normal(m), self.alpha, False)

    def visible_pdf(self, wi, m):
        """D_wi(m) = G1(wi, m) max(wi·m, 0) D(m) / wi_z, for wi_z > 0."""
        return microfacet.visible_pdf(self.vector(wi), self.normal(m), self.alpha, False)

    def sample_visible(self, wi, u):
        """A normal of density `visible_pdf`: the α-isotropic sample for the stretched wi,
        unstretched (for wi_z > 0)."""
        return microfacet.unit(*self.vector(
            microfacet.sample_visible(self.vector(wi), self.alpha, u, False)))


def _gtr1_alpha(p):
    return 0.1 + (0.001 - 0.1) * p.clearcoat_gloss


def _gtr1_d(cos, alpha):
    """Burley's GTR1 D(m) = (α² − 1) / (π ln α² (1 + (α² − 1) cos²θ_m)), flushed to 0 where
    D cos θ_m ≤ 1e-20 (so for cos θ_m ≤ 0)."""
    a2 = jnp.square(alpha)
    value = (a2 - 1.0) / (jnp.pi * jnp.log(a2) * (1.0 + (a2 - 1.0) * jnp.square(cos)))
    return jnp.where(value * cos > 1e-20, value, 0.0)


def _gtr1_sample(u, alpha):
    """A GTR1 normal of density D(m) cos θ_m: cos²θ = (1 − α^{2(1 − u₁)}) / (1 − α²), φ = 2πu₀."""
    a2 = jnp.square(alpha)
    cos2 = (1.0 - jnp.exp((1.0 - u[1]) * jnp.log(a2))) / (1.0 - a2)
    sin_t = jnp.sqrt(jnp.maximum(1.0 - cos2, 0.0))
    cos_phi, sin_phi = sincos_2pi(u[0])
    return cos_phi * sin_t, sin_phi * sin_t, jnp.sqrt(jnp.maximum(cos2, 0.0))


def _side(x):
    """+1 for x ≥ 0, −1 otherwise (Mitsuba's mulsign)."""
    return jnp.where(x < 0.0, -1.0, 1.0)


def _lobe_probabilities(p, f_dielectric, front):
    """``(diffuse, clearcoat, transmission, reflection)`` probabilities of picking each lobe,
    normalised to sum 1 (all 0 where none can be picked)."""
    w_brdf = (1.0 - p.metallic) * (1.0 - p.spec_trans)
    w_bsdf = (1.0 - p.metallic) * p.spec_trans
    rate = p.main_specular_sampling_rate
    diffuse = jnp.where(front, w_brdf * p.diffuse_reflectance_sampling_rate, 0.0)
    clearcoat = jnp.where(front, 0.25 * p.clearcoat * p.clearcoat_sampling_rate, 0.0)
    transmit = jnp.where(p.spec_trans != 0.0,
                         jnp.where(front, rate * w_bsdf, 1.0) * (1.0 - f_dielectric), 0.0)
    reflect = jnp.where(front, rate * (1.0 - w_bsdf * (1.0 - f_dielectric)), f_dielectric)
    total = diffuse + clearcoat + transmit + reflect
    inv = divide_where(total > 0.0, 1.0, total)
    return diffuse * inv, clearcoat * inv, transmit * inv, reflect * inv


def eval_pdf(row, wi, wo):
    """``(f(wi, wo) |cos θo| [3, N], pdf [N])`` for per-ray rows ``[ROW, N]``, as Mitsuba's
    ``eval`` and ``pdf``.

    h = ±normalize(wi + η' wo) with z > 0, η' = 1 for reflection, else the IOR ratio along
    the path (η from the front, 1/η from the back). pdf = P_refl D_wi(h) |dh/dwo| +
    P_diff cos θo / π + P_trans D_wi(h) |dh/dwo| + P_cc D_cc(h) cos θ_h |dh/dwo| with the
    lobe probabilities of `_lobe_probabilities` at F(wi·h), D_wi the GGX visible-normal
    density of ±wi (the side of wi), |dh/dwo| = 1 / (4 |wo·h|) or
    η'² |wo·h| / (wi·h + η' wo·h)²; a microfacet term counts only where wi and wo lie on the
    sides of h that its reflection or transmission needs. Both are 0 at cos θi = 0.
    """
    (lobes, spec, transmit, pdf), f_d, cos_i_h, front, w_bsdf = once(_eval_scalars, row, wi, wo)
    diffuse, grey, sheen_tinted = lobes
    p = unpack(row)
    value = (diffuse * p.base_color + grey + sheen_tinted * _tint(p.base_color)
             + spec * _principled_fresnel(p, f_d, cos_i_h, front, w_bsdf)
             + transmit * jnp.sqrt(p.base_color))
    return value, pdf


def _diffuse_and_sheen(p, on_diffuse, w_brdf, abs_ci, abs_co, dot_o):
    """The diffuse lobe's f·cos (Burley's retro-reflection blended with the subsurface
    approximation by ``flatness``) and the sheen's, where ``on_diffuse``."""
    f_o, f_i = _schlick_weight(abs_co), _schlick_weight(abs_ci)
    retro = 2.0 * p.roughness * jnp.square(dot_o)
    burley = ((1.0 - 0.5 * f_i) * (1.0 - 0.5 * f_o)
              + retro * (f_o + f_i + f_o * f_i * (retro - 1.0)))
    f_ss = (1.0 + (0.5 * retro - 1.0) * f_o) * (1.0 + (0.5 * retro - 1.0) * f_i)
    subsurface = 1.25 * (f_ss * (1.0 / jnp.where(on_diffuse, abs_co + abs_ci, 1.0) - 0.5) + 0.5)
    diffuse = jnp.where(on_diffuse, w_brdf * abs_co * warp.INV_PI
                        * (burley + (subsurface - burley) * p.flatness), 0.0)
    sheen = jnp.where(on_diffuse & (p.sheen > 0.0) & (p.metallic < 1.0),
                      p.sheen * (1.0 - p.metallic) * _schlick_weight(jnp.abs(dot_o)) * abs_co, 0.0)
    return diffuse, sheen


def _eval_scalars(row, wi, wo):
    """The channel-independent part of `eval_pdf`: ``((diffuse, grey, tinted), spec,
    transmission, pdf)``, the factors of base_color, 1, base_color / luminance, F_p and
    √base_color in f·cos, and the pdf; then the dielectric F, wi·h, front and bsdf."""
    p = unpack(row)
    ggx = _GGX.of(p)
    cos_i, cos_o = wi[2], wo[2]
    active = cos_i != 0.0
    front = cos_i > 0.0
    side = _side(cos_i)
    reflect = cos_i * cos_o > 0.0
    refract = cos_i * cos_o < 0.0
    eta_path = jnp.where(front, p.eta, 1.0 / p.eta)
    scale = jnp.where(reflect, 1.0, eta_path)
    h = microfacet.unit(*(a + b * scale for a, b in zip(wi, wo)))
    h = tuple(c * _side(h[2]) for c in h)
    dot_i, dot_o = dot(wi, h), dot(wo, h)
    f_d = fresnel.dielectric(dot_i, p.eta)[0]
    fits_reflect = active & reflect & (dot_i * side > 0.0) & (dot_o * side > 0.0)
    fits_refract = active & refract & (dot_i * side > 0.0) & (dot_o * side < 0.0)
    w_brdf = (1.0 - p.metallic) * (1.0 - p.spec_trans)
    w_bsdf = (1.0 - p.metallic) * p.spec_trans
    abs_ci, abs_co = jnp.abs(cos_i), jnp.abs(cos_o)
    safe_ci = jnp.where(active, abs_ci, 1.0)

    d = ggx.d(h)
    g = ggx.g1(wi, h) * ggx.g1(wo, h)
    spec = jnp.where(fits_reflect & (f_d > 0.0), d * g / (4.0 * safe_ci), 0.0)
    denom = jnp.square(dot_i + eta_path * dot_o)
    safe_denom = jnp.where(denom > 0.0, denom, 1.0)
    transmit = jnp.where(fits_refract & (w_bsdf > 0.0) & (f_d < 1.0) & (denom > 0.0),
                         w_bsdf * (1.0 - f_d) * d * g * jnp.abs(dot_i * dot_o)
                         / (safe_ci * safe_denom), 0.0)

    alpha_cc = _gtr1_alpha(p)
    g_cc = (microfacet.smith_g1(wi, h, CLEARCOAT_MASKING_ALPHA, False)
            * microfacet.smith_g1(wo, h, CLEARCOAT_MASKING_ALPHA, False))
    clearcoat = jnp.where(fits_reflect & front & (p.clearcoat > 0.0),
                          0.25 * p.clearcoat * _schlick(0.04, dot_i, p.eta)
                          * _gtr1_d(h[2], alpha_cc) * g_cc * abs_co, 0.0)

    diffuse, sheen = _diffuse_and_sheen(p, active & reflect & front & (w_brdf > 0.0), w_brdf,
                                        abs_ci, abs_co, dot_o)

    # Mitsuba's pdf, its terms in its order
    p_diff, p_cc, p_trans, p_refl = _lobe_probabilities(p, f_d, front)
    safe_o = jnp.where(dot_o != 0.0, jnp.abs(dot_o), 1.0)
    jacobian = jnp.where(reflect, 0.25 / safe_o,
                         jnp.square(eta_path) * jnp.abs(dot_o) / safe_denom)
    wi_up = tuple(c * side for c in wi)
    visible = ggx.visible_pdf(wi_up, h) * jacobian
    pdf = (jnp.where(fits_reflect, p_refl * visible, 0.0)
           + jnp.where(active & reflect, p_diff * cos_o * warp.INV_PI, 0.0)
           + jnp.where(fits_refract & (denom > 0.0), p_trans * visible, 0.0)
           + jnp.where(fits_reflect, p_cc * _gtr1_d(h[2], alpha_cc) * h[2] * jacobian, 0.0))
    lobes = (diffuse, clearcoat + sheen * (1.0 - p.sheen_tint), sheen * p.sheen_tint)
    return (lobes, spec, transmit, pdf), f_d, dot_i, front, w_bsdf


def sample(row, wi, u_lobe, u_dir):
    """Importance-sample ``wo`` for rows ``[ROW, N]``: ``u_lobe`` ``[N]`` picks the lobe
    (`_lobe_probabilities` at F(wi·m) of the GGX visible normal m drawn from ``u_dir``
    ``[2, N]``: diffuse, clearcoat, transmission, reflection in that order of ``u_lobe``),
    ``u_dir`` its direction: cosine hemisphere; the reflection of wi about a GTR1 normal;
    the refraction or reflection of wi about m. A direction on the wrong side of its normal
    or of the surface is rejected, as is every sample from the back where bsdf = 0 and at
    cos θi = 0. Returns the fields of a `bsdf.BSDFSample`, ``(wo, weight, pdf, delta)``,
    whose pdf and weight = f cos / pdf are `eval_pdf`'s at wo; delta never.
    """
    wo, valid = once(_sample_direction, row, wi, u_lobe, u_dir)
    value, pdf = eval_pdf(row, wi, wo)
    valid = valid & (pdf > 0.0)
    safe_pdf = jnp.where(valid, pdf, 1.0)
    return (wo, jnp.where(valid, value / safe_pdf, 0.0), jnp.where(valid, pdf, 0.0),
            jnp.zeros_like(valid))


def _sample_direction(row, wi, u_lobe, u_dir):
    """``(wo [3, N], valid)`` of `sample`."""
    p = unpack(row)
    cos_i = wi[2]
    front = cos_i > 0.0
    side = _side(cos_i)
    w_bsdf = (1.0 - p.metallic) * p.spec_trans
    wi = (wi[0], wi[1], wi[2])
    m = _GGX.of(p).sample_visible(tuple(c * side for c in wi), u_dir)
    dot_m = dot(wi, m)
    f_d, cos_t, _, eta_ti = fresnel.dielectric(dot_m, p.eta)
    p_diff, p_cc, p_trans, _ = _lobe_probabilities(p, f_d, front)
    pick_diffuse = u_lobe < p_diff
    pick_clearcoat = ~pick_diffuse & (u_lobe < p_diff + p_cc)
    pick_transmit = ~pick_diffuse & ~pick_clearcoat & (u_lobe < p_diff + p_cc + p_trans)

    m_cc = _gtr1_sample(u_dir, _gtr1_alpha(p))
    m = tuple(jnp.where(pick_clearcoat, a, b) for a, b in zip(m_cc, m))
    dot_m = jnp.where(pick_clearcoat, dot(wi, m), dot_m)
    mirror = tuple(2.0 * dot_m * mc - ic for mc, ic in zip(m, wi))
    refracted = tuple(mc * (dot_m * eta_ti + cos_t) - ic * eta_ti for mc, ic in zip(m, wi))
    wo = tuple(jnp.where(pick_diffuse, c, jnp.where(pick_transmit, t, r))
               for c, t, r in zip(warp.cosine_hemisphere(u_dir), refracted, mirror))
    dot_o = dot(wo, m)
    across = cos_i * wo[2]
    valid = jnp.where(pick_diffuse, across > 0.0,
                      (dot_m * side > 0.0)
                      & jnp.where(pick_transmit, (dot_o * side < 0.0) & (across < 0.0),
                                  (dot_o * side > 0.0) & (across > 0.0)))
    valid = valid & (cos_i != 0.0) & (front | (w_bsdf > 0.0))
    return jnp.stack(wo), valid
