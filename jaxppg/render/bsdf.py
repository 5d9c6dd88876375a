"""The BSDFs of the Mitsuba 3 subset: host-side construction and a branch-free device table.

Kinds: ``diffuse``, ``conductor`` (smooth), ``roughconductor`` (Beckmann or GGX),
``dielectric`` (smooth), ``roughdielectric`` (Beckmann or GGX), ``plastic`` and
``roughplastic`` (a diffuse base under a smooth or rough dielectric coating),
``thindielectric`` (a thin sheet: mirror reflection or straight transmission),
``principled`` (`jaxppg.render.principled`, its parameters a row per material); ``twosided``
is a flag on its nested material, and ``mask`` an opacity o on it: the nested BSDF scaled by
o, plus a null lobe that lets the light pass straight on with probability 1 − o. Parameter names and defaults are Mitsuba 3's. Device
functions work in the local shading frame (z = normal), ``wi`` towards the previous vertex,
``wo`` the queried/sampled direction, and return ``f(wi, wo) |cos θo|`` like Mitsuba's
``BSDF::eval`` in radiance mode.

A material has delta lobes only (smooth conductor, smooth and thin dielectric), smooth lobes
only, or both (the smooth plastic: a delta specular lobe over its diffuse base). `eval_pdf`
gives the smooth lobes' f·cos and density, the latter times the probability that `sample`
picks them, as Mitsuba's ``eval``/``pdf`` do; `sample` returns a delta lobe's sample with ``delta`` set,
its lobe probability as ``pdf`` and its throughput as ``weight``.
"""
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxppg.render import conductors, fresnel, microfacet, principled, warp
from jaxppg.render.plugin_values import real as _float, rgb as _rgb
from jaxppg.render.texture import Texture
from jaxppg.backend import once, take
from jaxppg.vecmath import divide_where, dot

(DIFFUSE, CONDUCTOR, ROUGHCONDUCTOR, DIELECTRIC, ROUGHDIELECTRIC, PLASTIC, ROUGHPLASTIC,
 THINDIELECTRIC, PRINCIPLED) = range(9)
KINDS = {"diffuse": DIFFUSE, "conductor": CONDUCTOR, "roughconductor": ROUGHCONDUCTOR,
         "dielectric": DIELECTRIC, "roughdielectric": ROUGHDIELECTRIC, "plastic": PLASTIC,
         "roughplastic": ROUGHPLASTIC, "thindielectric": THINDIELECTRIC,
         "principled": PRINCIPLED}

# Mitsuba 3's named indices of refraction (include/mitsuba/render/ior.h).
IOR_TABLE = {
    "vacuum": 1.0, "helium": 1.000036, "hydrogen": 1.000132, "air": 1.000277,
    "carbon dioxide": 1.00045, "water": 1.3330, "acetone": 1.36, "ethanol": 1.361,
    "carbon tetrachloride": 1.461, "glycerol": 1.4729, "benzene": 1.501,
    "silicone oil": 1.52045, "bromine": 1.661, "water ice": 1.31, "fused quartz": 1.458,
    "pyrex": 1.470, "acrylic glass": 1.49, "polypropylene": 1.49, "bk7": 1.5046,
    "sodium chloride": 1.544, "amber": 1.55, "pet": 1.5750, "diamond": 2.419,
}

_PLASTIC = {"diffuse_reflectance", "specular_reflectance", "int_ior", "ext_ior", "nonlinear"}
_ALLOWED = {
    "diffuse": {"reflectance"},
    "conductor": {"material", "eta", "k", "specular_reflectance"},
    "roughconductor": {"material", "eta", "k", "specular_reflectance", "distribution",
                       "alpha", "alpha_u", "alpha_v", "sample_visible"},
    "dielectric": {"int_ior", "ext_ior", "specular_reflectance", "specular_transmittance"},
    "roughdielectric": {"int_ior", "ext_ior", "specular_reflectance", "specular_transmittance",
                        "distribution", "alpha", "alpha_u", "alpha_v", "sample_visible"},
    "plastic": _PLASTIC,
    "roughplastic": _PLASTIC | {"distribution", "alpha", "alpha_u", "alpha_v", "sample_visible"},
    "thindielectric": {"int_ior", "ext_ior", "specular_reflectance", "specular_transmittance"},
    "principled": principled.ALLOWED,
    "twosided": set(),
    "mask": {"opacity"},
}


@dataclass(frozen=True)
class Material:
    """One BSDF with Mitsuba 3's defaults resolved (host side, plain Python values).

    ``reflectance`` is the diffuse albedo or the ``specular_reflectance`` factor; ``eta`` the
    relative IOR int/ext of a dielectric (smooth, rough or thin) or a plastic's coating;
    ``cond_eta``/``cond_k`` the conductor's complex IOR (Mitsuba's ``material="none"`` is
    eta = 0, k = 1, i.e. Fresnel = 1; a named material's are `conductors.CONDUCTORS`);
    ``alpha`` and ``beckmann`` the microfacet roughness and distribution (Beckmann, else GGX)
    of rough kinds. Plastics also have their base's ``diffuse``
    albedo (``diffuse_reflectance``), ``nonlinear``, the ``specular_weight`` that steers
    lobe sampling, the coating's ``internal`` diffuse reflectance and, rough, its
    ``transmittance_table`` t(μ_k) (`microfacet.interface_albedos`). ``textures`` pairs
    the rows ``reflectance``, ``transmittance``, ``diffuse``, ``alpha`` and ``opacity`` with
    the `Texture` that replaces them at each hit; the row itself then holds the texture's
    mean. ``opacity`` is a ``mask``'s (1: opaque, no mask); ``principled_row`` a principled
    BSDF's parameters (`principled.pack_row`).
    """
    kind: str
    reflectance: tuple = (0.5, 0.5, 0.5)
    transmittance: tuple = (1.0, 1.0, 1.0)
    alpha: float = 0.0
    eta: float = 1.0
    cond_eta: tuple = (0.0, 0.0, 0.0)
    cond_k: tuple = (1.0, 1.0, 1.0)
    beckmann: bool = False
    twosided: bool = False
    diffuse: tuple = (0.0, 0.0, 0.0)
    nonlinear: bool = False
    specular_weight: float = 0.0
    internal: float = 0.0
    transmittance_table: tuple = ()
    textures: tuple = ()
    opacity: float = 1.0
    principled_row: tuple = ()

    @property
    def masked(self) -> bool:
        """The material lets light pass with some probability (a ``mask`` below opacity 1)."""
        return self.opacity < 1.0 or any(row == "opacity" for row, _ in self.textures)


def _ior(type_name, name, value):
    """A float IOR or one of Mitsuba 3's named IORs."""
    if isinstance(value, str):
        key = value.lower()
        if key not in IOR_TABLE:
            raise ValueError(f"{type_name}: parameter '{name}': unknown IOR name {value!r}; "
                             f"valid names: {', '.join(IOR_TABLE)}")
        return IOR_TABLE[key]
    ior = _float(type_name, name, value)
    if ior <= 0:
        raise ValueError(f"{type_name}: parameter '{name}' must be positive, got {ior}")
    return ior


def _roughness(type_name, props):
    """``(alpha, beckmann)``: isotropic roughness (Mitsuba default 0.1) and distribution
    (Mitsuba default ``beckmann``, else ``ggx``); anisotropy is not supported."""
    dist = props.get("distribution", "beckmann")
    if not isinstance(dist, str) or dist.lower() not in ("beckmann", "ggx"):
        raise ValueError(f"{type_name}: parameter 'distribution'={dist!r} is invalid; "
                         "it must be \"beckmann\" or \"ggx\"")
    if "sample_visible" in props and not isinstance(props["sample_visible"], bool):
        raise ValueError(f"{type_name}: parameter 'sample_visible' must be a bool")
    if "alpha_u" in props or "alpha_v" in props:
        if "alpha" in props:
            raise ValueError(f"{type_name}: parameter 'alpha' given together with alpha_u/alpha_v")
        if "alpha_u" not in props or "alpha_v" not in props:
            raise ValueError(f"{type_name}: parameters 'alpha_u' and 'alpha_v' must both be given")
        au = _float(type_name, "alpha_u", props["alpha_u"])
        av = _float(type_name, "alpha_v", props["alpha_v"])
        if au != av:
            raise ValueError(f"{type_name}: anisotropic roughness (parameters 'alpha_u'={au} != "
                             f"'alpha_v'={av}) is not supported")
        alpha = au
    else:
        alpha = _float(type_name, "alpha", props.get("alpha", 0.1))
    if alpha <= 0:
        raise ValueError(f"{type_name}: parameter 'alpha' must be positive, got {alpha}")
    return alpha, dist.lower() == "beckmann"


def _conductor_ior(type_name, props):
    """(eta, k) of a conductor as Mitsuba 3 resolves them: where ``eta`` is given or
    ``material`` is ``"none"`` (its default), the rgb ``eta`` and ``k`` (defaults 0 and 1, the
    ideal mirror), ``material`` then being "none"; else the named material's RGB values
    (`conductors.CONDUCTORS`, case-sensitive names), which leave ``k`` unused."""
    material = props.get("material", "none")
    if not isinstance(material, str):
        raise ValueError(f"{type_name}: parameter 'material' must be a string")
    if "eta" in props or material == "none":
        if material != "none":
            raise ValueError(f"{type_name}: give either parameter 'material' or eta/k, not both")
        return (_rgb(type_name, "eta", props.get("eta", 0.0)),
                _rgb(type_name, "k", props.get("k", 1.0)))
    if "k" in props:
        raise ValueError(f"{type_name}: parameter 'k' is unused with 'material'={material!r}; "
                         "give either parameter 'material' or eta/k, not both")
    if material not in conductors.CONDUCTORS:
        raise ValueError(f"{type_name}: parameter 'material': unknown conductor {material!r} "
                         "(names are case-sensitive); valid names: none, "
                         + ", ".join(conductors.CONDUCTORS))
    return conductors.CONDUCTORS[material]


def _plastic(type_name, props):
    """A ``plastic`` or ``roughplastic``: a diffuse base under a dielectric coating.

    Mitsuba 3's derived quantities: the specular sampling weight
    w = mean(ρ_s) / (mean(ρ_d) + mean(ρ_s)) (1/2 where both are black), and the coating's
    internal diffuse reflectance, `fresnel.diffuse_reflectance` (1/η) for the smooth coat,
    `microfacet.interface_albedos` for the rough one, which also gives its transmittance.
    """
    if "nonlinear" in props and not isinstance(props["nonlinear"], bool):
        raise ValueError(f"{type_name}: parameter 'nonlinear' must be a bool")
    diffuse = _rgb(type_name, "diffuse_reflectance", props.get("diffuse_reflectance", 0.5))
    spec_r = _rgb(type_name, "specular_reflectance", props.get("specular_reflectance", 1.0))
    int_ior = _ior(type_name, "int_ior", props.get("int_ior", "polypropylene"))
    eta = int_ior / _ior(type_name, "ext_ior", props.get("ext_ior", "air"))
    d_mean, s_mean = float(np.mean(diffuse)), float(np.mean(spec_r))
    weight = s_mean / (d_mean + s_mean) if d_mean + s_mean != 0.0 else 0.5
    material = Material(type_name, reflectance=spec_r, eta=eta, diffuse=diffuse,
                        nonlinear=props.get("nonlinear", False), specular_weight=weight,
                        internal=fresnel.diffuse_reflectance(1.0 / eta))
    if type_name == "plastic":
        return material
    if eta == 1.0:
        raise ValueError(f"{type_name}: parameters 'int_ior' and 'ext_ior' must differ")
    alpha, beckmann = _roughness(type_name, props)
    table, internal = microfacet.interface_albedos(alpha, beckmann, eta)
    return replace(material, alpha=alpha, beckmann=beckmann, internal=internal,
                   transmittance_table=table)


# The parameters that take a texture, and the `Material` row each one fills; a roughness
# texture only on the kinds whose roughness Mitsuba 3 reads per hit.
TEXTURED = {"reflectance": "reflectance", "specular_reflectance": "reflectance",
            "specular_transmittance": "transmittance", "diffuse_reflectance": "diffuse",
            "base_color": "reflectance", "alpha": "alpha", "opacity": "opacity"}
TEXTURED_ROUGHNESS = ("roughconductor", "roughdielectric")


def _textured(type_name, props):
    """``(props, textures)``: the `Texture` values of ``props`` replaced by their means
    (which steer a plastic's lobe choice, as in Mitsuba 3), and ``(row, Texture)`` pairs."""
    textures = []
    for name, value in props.items():
        if isinstance(value, Texture):
            if name not in TEXTURED or (name == "alpha" and type_name not in TEXTURED_ROUGHNESS):
                raise ValueError(f"{type_name}: parameter '{name}' does not take a texture here "
                                 f"(textured parameters: {', '.join(TEXTURED)}; 'alpha' on "
                                 f"{' and '.join(TEXTURED_ROUGHNESS)})")
            textures.append((TEXTURED[name], value))
    plain = {k: (v.mean if isinstance(v, Texture) else v) for k, v in props.items()}
    return plain, tuple(textures)


def make_material(type_name: str, props: dict, nested: list) -> Material:
    """A :class:`Material` from a Mitsuba 3 ``<bsdf type=...>`` with parsed ``props``, where
    a `Texture` may stand for a colour parameter (`TEXTURED`).

    Raises ``ValueError`` naming the parameter (and the BSDF type) for anything outside the
    supported subset; the scene loader adds the file, line and element. Rough kinds are
    isotropic, Beckmann (Mitsuba's default) or GGX; ``sample_visible`` is accepted but visible
    normals are always sampled (same image, less noise); named conductors ("Au", ...) take
    Mitsuba 3's RGB values (`conductors`); ``twosided`` takes one non-transmissive BSDF (not
    a dielectric of any kind) and returns it with ``twosided=True``, textures included;
    ``mask`` takes one BSDF and an ``opacity`` (float, rgb meaning its channel mean, or a
    texture; default 0.5, clipped to [0, 1] as in Mitsuba 3) and returns it with that opacity.
    """
    if type_name not in _ALLOWED:
        raise ValueError(f"unsupported BSDF type '{type_name}' "
                         f"(supported: {', '.join(_ALLOWED)})")
    props, textures = _textured(type_name, props)
    material = _make_material(type_name, props, nested)
    return replace(material, textures=material.textures + textures)


def _make_material(type_name, props, nested):
    """`make_material` with plain values in ``props``."""
    for name in props:
        if name not in _ALLOWED[type_name]:
            raise ValueError(f"{type_name}: unsupported parameter '{name}'")
    if type_name == "twosided":
        if len(nested) != 1:
            raise ValueError(f"twosided: needs exactly one nested BSDF, got {len(nested)}")
        inner = nested[0]
        if inner.kind in ("dielectric", "roughdielectric", "thindielectric", "principled"):
            raise ValueError(f"twosided: the nested BSDF '{inner.kind}' has a transmission "
                             "or back-side lobe; only one-sided reflective BSDFs can be nested")
        if inner.twosided:
            raise ValueError("twosided: the nested BSDF is already twosided")
        return replace(inner, twosided=True)
    if type_name == "mask":
        return _mask(props, nested)
    if nested:
        raise ValueError(f"{type_name}: does not take a nested BSDF")

    if type_name == "diffuse":
        return Material("diffuse", reflectance=_rgb(type_name, "reflectance",
                                                    props.get("reflectance", 0.5)))
    if type_name in ("plastic", "roughplastic"):
        return _plastic(type_name, props)
    if type_name == "principled":
        params = principled.parameters(props)
        return Material("principled", reflectance=params.base_color,
                        principled_row=tuple(float(x) for x in principled.pack_row(params)))
    spec_r = _rgb(type_name, "specular_reflectance", props.get("specular_reflectance", 1.0))
    if type_name in ("conductor", "roughconductor"):
        eta, k = _conductor_ior(type_name, props)
        alpha, beckmann = (_roughness(type_name, props) if type_name == "roughconductor"
                           else (0.0, False))
        return Material(type_name, reflectance=spec_r, alpha=alpha, cond_eta=eta, cond_k=k,
                        beckmann=beckmann)
    int_ior = _ior(type_name, "int_ior", props.get("int_ior", "bk7"))
    ext_ior = _ior(type_name, "ext_ior", props.get("ext_ior", "air"))
    # equal IORs leave a thin sheet only its transmission, which Mitsuba 3 accepts
    if int_ior == ext_ior and type_name != "thindielectric":
        raise ValueError(f"{type_name}: parameters 'int_ior' and 'ext_ior' must differ")
    spec_t = _rgb(type_name, "specular_transmittance", props.get("specular_transmittance", 1.0))
    alpha, beckmann = (_roughness(type_name, props) if type_name == "roughdielectric"
                       else (0.0, False))
    return Material(type_name, reflectance=spec_r, transmittance=spec_t, alpha=alpha,
                    eta=int_ior / ext_ior, beckmann=beckmann)


def _mask(props, nested):
    """The nested material of a ``mask`` with its opacity (see `make_material`)."""
    if len(nested) != 1:
        raise ValueError(f"mask: needs exactly one nested BSDF, got {len(nested)}")
    inner = nested[0]
    if inner.masked:
        raise ValueError("mask: the nested BSDF is already a mask")
    opacity = float(np.mean(_rgb("mask", "opacity", props.get("opacity", 0.5))))
    return replace(inner, opacity=min(max(opacity, 0.0), 1.0))


class Materials(NamedTuple):
    """The material table on the device, indexed by material id (RGB rows are ``[3, M]``).

    `gather` makes every field but ``coating`` per ray; ``coating`` stays the whole table,
    read at ``index`` where a plastic needs it (so that the rows every ray gathers do not grow).
    ``opacity`` is None when no material is a ``mask`` (the program then has no null lobe),
    ``principled`` when none is principled.
    """
    kind: object          # int32 [M]
    twosided: object      # bool [M]
    alpha: object         # float32 [M], microfacet roughness (0 for smooth kinds)
    beckmann: object      # bool [M], Beckmann (else GGX) distribution
    eta: object           # float32 [M], int_ior / ext_ior of dielectrics and plastics (else 1)
    reflectance: object   # float32 [3, M], diffuse albedo or specular_reflectance
    transmittance: object  # float32 [3, M], specular_transmittance
    cond_eta: object      # float32 [3, M]
    cond_k: object        # float32 [3, M]
    diffuse: object       # float32 [3, M], a plastic's base tint (`plastic_tint`; else 0)
    opacity: object       # float32 [M], a mask's opacity (else 1), or None
    principled: object    # float32 [principled.ROW, M] (zeros for other kinds), or None
    index: object         # int32 [M], the material id
    coating: object       # float32 [M · COATING], per material `_coating_row`, row-major


COATING = 3 + microfacet.ALBEDO_RES   # columns of a `_coating_row`


def plastic_tint(diffuse, internal, nonlinear, eta):
    """The tint ρ of a plastic's diffuse term: ρ = ρ_d / (1 − R ρ_d) / η² where ``nonlinear``
    (0 or 1), else ρ_d / (1 − R) / η², R the coating's ``internal`` diffuse reflectance
    (numpy or jax values alike)."""
    return diffuse / (1.0 - internal * (nonlinear * diffuse + (1.0 - nonlinear))) / (eta * eta)


def _coating_row(m: Material):
    """A plastic's ``[w, R, nonlinear, t(μ_0) … t(μ_63)]``: the specular sampling weight w,
    the coating's internal reflectance R, ``nonlinear`` as 0 or 1 (for `textured_tint`) and
    the rough coating's transmittance table (zeros for the smooth one); zeros for other kinds."""
    row = np.zeros(COATING)
    if m.kind in ("plastic", "roughplastic"):
        row[:3] = m.specular_weight, m.internal, float(m.nonlinear)
        row[3:3 + len(m.transmittance_table)] = m.transmittance_table
    return row


def _diffuse_row(m: Material):
    """The `Materials.diffuse` column of ``m``."""
    if m.kind not in ("plastic", "roughplastic"):
        return np.zeros(3)
    return plastic_tint(np.asarray(m.diffuse), m.internal, float(m.nonlinear), m.eta)


def pack_materials(materials) -> Materials:
    """Stack host materials into a :class:`Materials` table of jax arrays."""
    if not materials:
        raise ValueError("the scene has no materials")

    def col(attr):
        return jnp.asarray(np.array([getattr(m, attr) for m in materials], np.float32).T)

    return Materials(
        kind=jnp.asarray(np.array([KINDS[m.kind] for m in materials], np.int32)),
        twosided=jnp.asarray(np.array([m.twosided for m in materials], bool)),
        alpha=jnp.asarray(np.array([m.alpha for m in materials], np.float32)),
        beckmann=jnp.asarray(np.array([m.beckmann for m in materials], bool)),
        eta=jnp.asarray(np.array([m.eta for m in materials], np.float32)),
        reflectance=col("reflectance"), transmittance=col("transmittance"),
        cond_eta=col("cond_eta"), cond_k=col("cond_k"),
        diffuse=jnp.asarray(np.array([_diffuse_row(m) for m in materials], np.float32).T),
        opacity=(jnp.asarray(np.array([m.opacity for m in materials], np.float32))
                 if any(m.masked for m in materials) else None),
        principled=(jnp.asarray(np.array([m.principled_row or (0.0,) * principled.ROW
                                          for m in materials], np.float32).T)
                    if any(m.kind == "principled" for m in materials) else None),
        index=jnp.arange(len(materials), dtype=jnp.int32),
        coating=jnp.asarray(np.concatenate([_coating_row(m) for m in materials]), jnp.float32))


# ---------------------------------------------------------------------------------------------
# Device side


class BSDFSample(NamedTuple):
    """A sampled direction: ``weight = f |cos θo| / pdf``; for a delta lobe ``pdf`` is the
    discrete lobe probability and ``weight`` the lobe's throughput; 0 and 0 when invalid.
    ``null``: the sample is a mask's null lobe (a delta that passes straight on)."""
    wo: object      # [3, N]
    weight: object  # [3, N]
    pdf: object     # [N]
    delta: object   # bool [N]
    null: object    # bool [N]


def opaque_sample(wo, weight, pdf, delta) -> BSDFSample:
    """The sample of a BSDF without a null lobe."""
    return BSDFSample(wo, weight, pdf, delta, jnp.zeros_like(delta))


def gather(mats, mid) -> Materials:
    """The materials of ``mid [N]`` as per-ray arrays (``[3, N]`` RGB rows), computed once
    (`backend.once`): the ``*_at`` functions take them, so that a caller that evaluates and
    samples at the same points gathers once."""
    def rows(mats, mid):
        mid = jnp.clip(mid, 0, mats.kind.shape[0] - 1)
        per_ray = {f: None if getattr(mats, f) is None else take(getattr(mats, f), mid)
                   for f in Materials._fields[:-2]}
        return Materials(**per_ray, index=mid, coating=mats.coating)
    return once(rows, mats, mid)


def _front(g, wi, *ws):
    """Unstack ``[3, N]`` vectors into component tuples, applying Mitsuba's twosided: where
    the material is two-sided and wi_z < 0, mirror all z's.

    Returns the sign used (to map a sampled direction back) and the tuples."""
    s = jnp.where(g.twosided & (wi[2] < 0.0), -1.0, 1.0)
    return (s,) + tuple((w[0], w[1], w[2] * s) for w in (wi,) + ws)


def _sign(x):
    """+1 for x ≥ 0, −1 otherwise (Mitsuba's mulsign)."""
    return jnp.where(x < 0.0, -1.0, 1.0)


def eval_pdf(mats, mid, wi, wo):
    """``(f(wi, wo) |cos θo| [3, N], pdf [N])``: both lobe quantities from one half-vector.

    Diffuse: f cos = ρ cos θo / π, pdf = cos θo / π. Microfacet lobes (D, G1 from
    `microfacet`) with the generalised half-vector
    m = ±normalize(wi + η wo) (η = 1 for reflection, the IOR ratio across the interface for
    transmission), G = G1(wi) G1(wo):
    reflection     f cos = F D G / (4 |cos θi|),
    transmission   f cos = (1 − F) D G |wi·m| |wo·m| / (|cos θi| (wi·m + η wo·m)²), which
                   includes Mitsuba's radiance scaling 1/η²;
    pdf = D_wi(m) |dm/dwo| · P(lobe), D_wi = G1(wi) |wi·m| D / |cos θi|,
    |dm/dwo| = 1 / (4 |wo·m|) or η² |wo·m| / (wi·m + η wo·m)², P(lobe) = F or 1 − F for the
    rough dielectric (1 for the conductor, whose F is the conductor Fresnel, per channel).
    Plastics add their diffuse base (`_base_lobe`) to the rough plastic's dielectric
    reflection, whose P(lobe) is P_spec; the smooth plastic's specular lobe is a delta.
    Delta lobes give 0 and 0; non-dielectrics are one-sided (0 unless cos θi, cos θo > 0).
    """
    return eval_pdf_at(gather(mats, mid), wi, wo)


def eval_pdf_at(g, wi, wo):
    """:func:`eval_pdf` for materials ``g`` from :func:`gather`; a mask scales both by its
    opacity o (its null lobe is a delta)."""
    f, pdf = _if_all_diffuse(_eval_diffuse, _eval_general, g, wi, wo)
    if g.principled is not None:
        f, pdf = _with_principled(principled.eval_pdf, g, (f, pdf), wi, wo)
    if g.opacity is None:
        return f, pdf
    return f * g.opacity, pdf * g.opacity


def _if_all_diffuse(diffuse, general, g, *args):
    """``diffuse(g, *args)`` when every ray's material is diffuse (checked at run time), else
    ``general(g, *args)``; both give the same values on diffuse rays, the first skips the
    microfacet and Fresnel arithmetic that the branch-free general form evaluates for every ray.
    Being a conditional, it also computes its result once (see `backend.once`)."""
    return jax.lax.cond(jnp.all(g.kind == DIFFUSE), diffuse, general, g, *args)


def _with_principled(fn, g, result, *args):
    """``result`` with ``fn(rows, *args)`` (`principled.eval_pdf` or `principled.sample`) on
    the lanes of principled materials, computed when some lane is one (checked at run time);
    their base colour is the ``reflectance`` row (which a texture may have replaced)."""
    is_principled = g.kind == PRINCIPLED

    def overlay(result, *args):
        rows = jnp.concatenate([g.reflectance, g.principled[3:]])
        return jax.tree.map(lambda ours, other: jnp.where(is_principled, ours, other),
                            fn(rows, *args), result)
    return jax.lax.cond(jnp.any(is_principled), overlay, lambda result, *_: result,
                        result, *args)


def _if_plastic(fn, g, *args):
    """``fn(g, *args)`` when some ray's material is a plastic (checked at run time), else
    zeros of its shape: rays of other kinds do not read it, so a batch without plastics skips
    its arithmetic. Being a conditional, it also computes its result once (`backend.once`)."""
    shapes = jax.eval_shape(fn, g, *args)
    zeros = lambda *_: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    plastic = (g.kind == PLASTIC) | (g.kind == ROUGHPLASTIC)
    return jax.lax.cond(jnp.any(plastic), fn, zeros, g, *args)


def _eval_diffuse(g, wi, wo):
    """:func:`eval_pdf_at` for diffuse materials only."""
    _, wi, wo = _front(g, wi, wo)
    valid = (wi[2] > 0.0) & (wo[2] > 0.0)
    value = jnp.where(valid, wo[2] * warp.INV_PI, 0.0)
    return value * g.reflectance, value


def _coating_at(g, column):
    """Entry ``column`` (an int or ``[N]`` ints) of the rays' `_coating_row`s."""
    return g.coating[g.index * COATING + column]


def _tinted(g, value):
    """``[3, N]``: ``value`` ``[N]`` times the tint ρ of a plastic's base (0 for other kinds)."""
    return g.diffuse * value


def textured_tint(g, diffuse):
    """`plastic_tint` of the diffuse reflectances ``diffuse [3, N]`` for the rays' plastics."""
    return plastic_tint(diffuse, _coating_at(g, 1), _coating_at(g, 2), g.eta)


def _coating_transmittance(g, cos):
    """T(cos θ), the share of light crossing a plastic's coating at a direction of cosine
    ``cos`` > 0: 1 − F(cos θ, η) for the smooth coat; for the rough one its table t(μ_k),
    interpolated as Mitsuba does, at k = min(⌊63 cos θ⌋, 62) and the fraction 63 cos θ − k."""
    x = jnp.clip(cos, 0.0, 1.0) * (microfacet.ALBEDO_RES - 1)
    k = jnp.minimum(x.astype(jnp.int32), microfacet.ALBEDO_RES - 2)
    t0, t1 = _coating_at(g, 3 + k), _coating_at(g, 4 + k)
    table = t0 + (t1 - t0) * (x - k)
    return jnp.where(g.kind == ROUGHPLASTIC, table, 1.0 - fresnel.dielectric(cos, g.eta)[0])


def _specular_probability(g, cos_i):
    """``(P_spec, T_i)``: Mitsuba's probability that a plastic samples its specular lobe,
    P_spec = (1 − T_i) w / ((1 − T_i) w + T_i (1 − w)), w the specular sampling weight and
    T_i = `_coating_transmittance` (cos θi)."""
    t_i = _coating_transmittance(g, cos_i)
    w = _coating_at(g, 0)
    spec = (1.0 - t_i) * w
    total = spec + t_i * (1.0 - w)
    return divide_where(total > 0.0, spec, total), t_i


def _base_lobe(g, cos_i, cos_o):
    """A plastic's diffuse base: ``(P_spec, value, pdf)`` with `_specular_probability` P_spec,

    value  = T_i T_o cos θo / π, f cos of the base before its tint ρ (`_coating_row`, which
             holds the internal scattering and the radiance scaling 1/η²),
    pdf    = (1 − P_spec) cos θo / π, both 0 unless cos θi, cos θo > 0.
    """
    p_spec, t_i = _specular_probability(g, cos_i)
    cos_pi = jnp.where((cos_i > 0.0) & (cos_o > 0.0), cos_o * warp.INV_PI, 0.0)
    return p_spec, cos_pi * t_i * _coating_transmittance(g, cos_o), (1.0 - p_spec) * cos_pi


def _eval_general(g, wi, wo):
    # the per-ray scalars once, before the per-channel products
    value, density, reflect, dot_i, base = once(_eval_scalars, g, wi, wo)
    is_rc, is_rd = (g.kind == ROUGHCONDUCTOR), (g.kind == ROUGHDIELECTRIC)
    tint = jnp.where(is_rd & ~reflect, g.transmittance, g.reflectance)
    tint = tint * jnp.where(is_rc, fresnel.conductor(dot_i, g.cond_eta, g.cond_k), 1.0)
    return value * tint + _if_plastic(_tinted, g, base), density


def _eval_scalars(g, wi, wo):
    """The channel-independent part of :func:`eval_pdf`: ``(value, pdf, reflect, wi·m, base)``,
    ``base`` the plastics' diffuse value (`_base_lobe`)."""
    _, wi, wo = _front(g, wi, wo)
    cos_i, cos_o = wi[2], wo[2]
    is_diff, is_rc = (g.kind == DIFFUSE), (g.kind == ROUGHCONDUCTOR)
    is_rd, is_rp = (g.kind == ROUGHDIELECTRIC), (g.kind == ROUGHPLASTIC)
    is_plastic = is_rp | (g.kind == PLASTIC)
    micro = is_rc | is_rd | is_rp
    alpha = jnp.where(micro, g.alpha, 1.0)
    reflect = cos_i * cos_o > 0.0
    eta = jnp.where(reflect, 1.0, jnp.where(cos_i > 0.0, g.eta, 1.0 / g.eta))
    m = microfacet.unit(*(a + b * eta for a, b in zip(wi, wo)))
    m = tuple(c * _sign(m[2]) for c in m)
    dot_i, dot_o = dot(wi, m), dot(wo, m)
    d = microfacet.d(m, alpha, g.beckmann)
    g1_i = microfacet.smith_g1(wi, m, alpha, g.beckmann)
    dg = d * g1_i * microfacet.smith_g1(wo, m, alpha, g.beckmann)
    f_d = fresnel.dielectric(dot_i, g.eta)[0]
    abs_ci = jnp.maximum(jnp.abs(cos_i), 1e-30)
    denom2 = jnp.maximum(jnp.square(dot_i + eta * dot_o), 1e-30)
    abs_o = jnp.abs(dot_o)
    p_spec, base, base_pdf = _if_plastic(_base_lobe, g, cos_i, cos_o)

    lobe_p = jnp.where(is_rd, jnp.where(reflect, f_d, 1.0 - f_d), jnp.where(is_rp, p_spec, 1.0))
    micro_f = jnp.where(reflect, dg / (4.0 * abs_ci),
                        (1.0 - f_d) * dg * jnp.abs(dot_i) * abs_o / (abs_ci * denom2))
    micro_f = micro_f * jnp.where((is_rd | is_rp) & reflect, f_d, 1.0)
    # D_wi(m) |dm/dwo|; for reflection |wi·m| / (4 |wo·m|) = 1/4 exactly (robust at grazing)
    jac = jnp.where(reflect, 0.25, jnp.abs(dot_i) * eta * eta * abs_o / denom2)
    micro_pdf = d * g1_i / abs_ci * jac * lobe_p

    front = (cos_i > 0.0) & (cos_o > 0.0)
    valid = jnp.where(is_rd, (cos_i != 0.0) & (dot_o * cos_o > 0.0),
                      front & (is_diff | is_rp | (is_rc & (dot_o > 0.0))))
    cos_pi = cos_o * warp.INV_PI
    value = jnp.where(valid, jnp.where(is_diff, cos_pi, micro_f), 0.0)
    density = jnp.where(valid, jnp.where(is_diff, cos_pi, micro_pdf), 0.0)
    density = density + jnp.where(is_plastic, base_pdf, 0.0)
    return value, density, reflect, dot_i, jnp.where(is_plastic, base, 0.0)


def sample(mats, mid, wi, u_lobe, u_dir) -> BSDFSample:
    """Importance-sample ``wo`` for ``wi``: ``u_lobe`` ``[N]`` picks the lobe, ``u_dir`` ``[2, N]``.

    Diffuse: cosine hemisphere. Rough kinds: a visible normal m of ±wi (the side of wi), then
    reflection or refraction about m; the rough dielectric reflects with probability F(wi·m).
    Smooth kinds use m = n. Weights: diffuse ρ; conductor F_c ρ_s G1(wo); dielectric
    ρ_s G1(wo) (reflection) or τ_s G1(wo) / η² (transmission), G1 = 1 for smooth kinds.
    The thin dielectric, from either side alike, mirrors wi about n with probability
    R' = 2R / (1 + R), R = F(|cos θi|, η), and else passes straight on, wo = −wi; its weights
    are ρ_s and τ_s.
    Plastics sample their specular lobe where u_lobe < P_spec (`_base_lobe`), else their base
    (cosine hemisphere). The smooth plastic's specular sample is a delta, of probability
    P_spec and weight ρ_s F(cos θi) / P_spec; its base sample has the base's density and
    weight. The rough plastic's samples, of either lobe, have both lobes' density and f cos.
    """
    return sample_at(gather(mats, mid), wi, u_lobe, u_dir)


def sample_at(g, wi, u_lobe, u_dir) -> BSDFSample:
    """:func:`sample` for materials ``g`` from :func:`gather`, masks included."""
    if g.opacity is None:
        return _sample_opaque(g, wi, u_lobe, u_dir)
    return _sample_masked(g, wi, u_lobe, u_dir)


def _sample_opaque(g, wi, u_lobe, u_dir):
    """:func:`sample_at` without masks."""
    bs = _if_all_diffuse(_sample_diffuse, _sample_general, g, wi, u_lobe, u_dir)
    if g.principled is None:
        return bs
    return _with_principled(lambda *a: opaque_sample(*principled.sample(*a)), g, bs, wi, u_lobe, u_dir)


# the largest float32 below 1: a rescaled lobe uniform stays in [0, 1)
_BELOW_ONE = float(np.nextafter(np.float32(1), np.float32(0)))


def _sample_masked(g, wi, u_lobe, u_dir):
    """Mitsuba 3's mask of opacity o: where u_lobe < o the nested BSDF's sample for the lobe
    uniform u_lobe / o, its density times o (its weight f cos / pdf unchanged); else the null
    lobe: wo = −wi, a delta sample of probability 1 − o and weight 1."""
    o = g.opacity
    nested = (u_lobe < o) | (o >= 1.0)
    u = jnp.minimum(u_lobe / jnp.where(nested, o, 1.0), _BELOW_ONE)
    bs = _sample_opaque(g, wi, u, u_dir)
    return BSDFSample(wo=jnp.where(nested, bs.wo, -wi), weight=jnp.where(nested, bs.weight, 1.0),
                      pdf=jnp.where(nested, bs.pdf * o, 1.0 - o), delta=bs.delta | ~nested, null=~nested)


def _sample_diffuse(g, wi, u_lobe, u_dir):
    """:func:`sample_at` for diffuse materials only (cosine hemisphere)."""
    s, wi = _front(g, wi)
    # warp.cosine_hemisphere's mapping (r = √u₀, φ = 2πu₁), with the polynomial sin/cos,
    # computed once and then stacked (a stack fused with its producers is scalar code)
    x, y, z = once(warp.cosine_hemisphere, u_dir)
    p = z * warp.INV_PI
    valid = (wi[2] > 0.0) & (z > 0.0) & (p > 0.0)
    return opaque_sample(jnp.stack([x, y, z * s]), jnp.where(valid, g.reflectance, 0.0),
                         jnp.where(valid, p, 0.0), jnp.zeros_like(valid))


def _sample_general(g, wi, u_lobe, u_dir):
    # the per-ray scalars once, before the per-channel products
    wo, w_lobe, w_base, p, valid, sel_r, dot_i, eta_ti, delta = once(
        _sample_scalars, g, wi, u_lobe, u_dir)
    is_cond = (g.kind == ROUGHCONDUCTOR) | (g.kind == CONDUCTOR)
    tint = jnp.where(sel_r, g.reflectance, g.transmittance * eta_ti * eta_ti)
    tint = tint * jnp.where(is_cond, fresnel.conductor(dot_i, g.cond_eta, g.cond_k), 1.0)
    weight = tint * w_lobe + _if_plastic(_tinted, g, w_base)
    return opaque_sample(wo, jnp.where(valid, weight, 0.0), p, delta)


def _sample_direction(g, wi, u_lobe, u_dir):
    """The sampled ``(wo, m, wi·m, Fresnel, sel_r, base)`` for local ``wi`` (z mirrored by
    `_front`): the microfacet normal m (n for smooth kinds; for the rough plastic's base
    sample the half-vector of wi and wo, where its specular lobe's density is taken), the
    `fresnel.dielectric` tuple at wi·m (a thin dielectric's `_thin_sheet`), whether wo is
    m's reflection, and whether it is a plastic's base sample."""
    kind = g.kind
    is_rc, is_rd = (kind == ROUGHCONDUCTOR), (kind == ROUGHDIELECTRIC)
    is_rp, is_thin = (kind == ROUGHPLASTIC), (kind == THINDIELECTRIC)
    is_diel = is_rd | (kind == DIELECTRIC) | is_thin
    rough = is_rc | is_rd | is_rp
    alpha = jnp.where(rough, g.alpha, 1.0)
    base = (is_rp | (kind == PLASTIC)) & (u_lobe >= _if_plastic(_specular_probability, g, wi[2])[0])
    wo_diffuse = warp.cosine_hemisphere(u_dir)

    wi_up = tuple(c * _sign(wi[2]) for c in wi)
    m = microfacet.sample_visible(wi_up, alpha, u_dir, g.beckmann)
    m = (jnp.where(rough, m[0], 0.0), jnp.where(rough, m[1], 0.0), jnp.where(rough, m[2], 1.0))
    half = microfacet.unit(*(a + b for a, b in zip(wi, wo_diffuse)))
    m = tuple(jnp.where(is_rp & base, h, c) for h, c in zip(half, m))
    dot_i = dot(wi, m)
    fres = _thin_sheet(is_thin, dot_i,
                       fresnel.dielectric(jnp.where(is_thin, jnp.abs(dot_i), dot_i), g.eta))
    f_d, cos_t, _, eta_ti = fres
    sel_r = ~is_diel | (u_lobe <= f_d)
    wo = tuple(jnp.where((kind == DIFFUSE) | base, cd,
                         jnp.where(sel_r, 2.0 * dot_i * mc - ic,
                                   mc * (dot_i * eta_ti + cos_t) - ic * eta_ti))
               for cd, mc, ic in zip(wo_diffuse, m, wi))
    return wo, m, dot_i, fres, sel_r, base


def _thin_sheet(is_thin, cos_i, fres):
    """The `fresnel.dielectric` tuple ``fres`` of an interface at |cos θi|, made that of a thin
    sheet of it where ``is_thin``: the reflectance summed over the light bouncing between its
    faces, R' = R + T²R (1 + R² + R⁴ + …) = 2R / (1 + R) (T = 1 − R), and no refraction
    (η = 1, cos θt = −cos θi, so that refracting wi gives −wi)."""
    f, cos_t, eta_it, eta_ti = fres
    return (jnp.where(is_thin, f * (2.0 / (1.0 + f)), f), jnp.where(is_thin, -cos_i, cos_t),
            jnp.where(is_thin, 1.0, eta_it), jnp.where(is_thin, 1.0, eta_ti))


def _sample_scalars(g, wi, u_lobe, u_dir):
    """The channel-independent part of :func:`sample`: ``(wo [3, N], w_lobe, w_base, pdf,
    valid, reflected, wi·m, 1/η, delta)``, the weight being w_lobe times the lobe's tint plus
    w_base times a plastic's base tint (pdf 0 where invalid)."""
    s, wi = _front(g, wi)
    wo, m, dot_i, (f_d, _, eta_it, eta_ti), sel_r, base = _sample_direction(g, wi, u_lobe, u_dir)
    cos_i, cos_o = wi[2], wo[2]
    kind = g.kind
    is_diff, is_rc, is_rd = (kind == DIFFUSE), (kind == ROUGHCONDUCTOR), (kind == ROUGHDIELECTRIC)
    is_rp = kind == ROUGHPLASTIC
    is_plastic = is_rp | (kind == PLASTIC)
    is_cond = is_rc | (kind == CONDUCTOR)
    is_diel = is_rd | (kind == DIELECTRIC) | (kind == THINDIELECTRIC)
    rough = is_rc | is_rd | is_rp
    alpha = jnp.where(rough, g.alpha, 1.0)
    dot_o = dot(wo, m)
    g1_o = jnp.where(rough, microfacet.smith_g1(wo, m, alpha, g.beckmann), 1.0)
    p_spec, f_base, p_base = _if_plastic(_base_lobe, g, cos_i, cos_o)

    lobe_p = jnp.where(is_diel, jnp.where(sel_r, f_d, 1.0 - f_d),
                       jnp.where(is_plastic, p_spec, 1.0))
    # |dm/dwo| (wo is built from m here, so wo·m is as accurate as wi·m)
    jac = jnp.where(sel_r, 1.0 / jnp.maximum(4.0 * jnp.abs(dot_o), 1e-30),
                    eta_it * eta_it * jnp.abs(dot_o)
                    / jnp.maximum(jnp.square(dot_i + eta_it * dot_o), 1e-30))
    wi_up = tuple(c * _sign(cos_i) for c in wi)
    q = jnp.where(rough, microfacet.visible_pdf(wi_up, m, alpha, g.beckmann) * jac, 1.0)
    p = jnp.where(is_rp, q * lobe_p + p_base, jnp.where(base, p_base, q * lobe_p))
    p = jnp.where(is_diff, cos_o * warp.INV_PI, p)
    safe_p = jnp.where(p > 0.0, p, 1.0)
    w_lobe = jnp.where(is_plastic, jnp.where(base & ~is_rp, 0.0, f_d * g1_o * q / safe_p), g1_o)
    w_base = jnp.where(base | is_rp, f_base / safe_p, 0.0)

    # a smooth dielectric at cos θi = 0 reflects (F = 1) tangentially, as Mitsuba 3's does; the
    # rough one has no visible normal to sample there
    valid = jnp.where(is_rd, cos_i != 0.0,
                      is_diel | (cos_i > 0.0) & (is_cond & ~rough | (cos_o > 0.0)))
    valid = valid & (p > 0.0) & ((g1_o > 0.0) | is_plastic)
    delta = ((kind == CONDUCTOR) | (kind == DIELECTRIC) | (kind == THINDIELECTRIC)
             | ((kind == PLASTIC) & ~base))
    return (jnp.stack([wo[0], wo[1], wo[2] * s]), w_lobe, w_base, jnp.where(valid, p, 0.0), valid,
            sel_r, dot_i, eta_ti, delta)


def is_smooth(g):
    """``bool [N]``: the `gather`-ed material has a non-delta lobe (diffuse, microfacet or a
    plastic's base), so guiding applies."""
    kind = g.kind
    return ((kind == DIFFUSE) | (kind == ROUGHCONDUCTOR) | (kind == ROUGHDIELECTRIC)
            | (kind == PLASTIC) | (kind == ROUGHPLASTIC) | (kind == PRINCIPLED))
