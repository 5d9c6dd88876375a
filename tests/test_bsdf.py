"""BSDFs: Mitsuba 3 parameters and defaults, agreement with Mitsuba 3 itself (an independent
implementation), sampling that follows the pdf (chi-square), weight = f cos / pdf, energy,
and a plastic's delta lobe at a guided vertex."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxppg import vecmath
from jaxppg.guiding import mixture, sdtree
from conductor_table import mitsuba_conductor_table
from jaxppg.render import bsdf, conductors, fresnel, microfacet, texture
from sphere_chi2 import fine_grid, sphere_fit_pvalue

mi = pytest.importorskip("mitsuba")
mi.set_variant("scalar_rgb")



def _padded(fn):
    """``fn`` jitted, with the batch padded to a multiple of 1024 so that tests share compiles."""
    jitted = jax.jit(fn)

    def call(mats, mid, *args):
        n = mid.shape[0]
        size = -(-n // 1024) * 1024

        def pad(a):
            a = jnp.asarray(a)
            return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, size - n)], mode="edge")
        out = jitted(mats, pad(mid), *(pad(a) for a in args))
        return jax.tree_util.tree_map(lambda a: a[..., :n], out)
    return call


EVAL_PDF = _padded(bsdf.eval_pdf)
SAMPLE = _padded(bsdf.sample)
CU = (0.200438, 0.924033, 1.10221)     # copper-like complex IOR, rgb
CU_K = (3.91295, 2.45285, 2.14219)
GGX = {"distribution": "ggx"}
BECKMANN = {"distribution": "beckmann"}

# (id, type, props, nested (type, props) or None)
SPECS = [
    ("diffuse_default", "diffuse", {}, None),
    ("diffuse_rgb", "diffuse", {"reflectance": (0.2, 0.5, 0.8)}, None),
    ("twosided_diffuse", "twosided", {}, ("diffuse", {"reflectance": (0.7, 0.3, 0.1)})),
    ("twosided_roughconductor", "twosided", {},
     ("roughconductor", {**GGX, "alpha": 0.3, "eta": CU, "k": CU_K})),
    ("twosided_conductor", "twosided", {}, ("conductor", {"eta": CU, "k": CU_K})),
    ("conductor_mirror", "conductor", {}, None),
    ("conductor_etak", "conductor", {"eta": CU, "k": CU_K, "specular_reflectance": 0.8}, None),
    ("roughconductor_default", "roughconductor", dict(GGX), None),
    ("roughconductor_0.05", "roughconductor", {**GGX, "alpha": 0.05, "eta": CU, "k": CU_K}, None),
    ("roughconductor_0.3", "roughconductor", {**GGX, "alpha": 0.3, "eta": 1.5, "k": 2.0,
                                              "specular_reflectance": (0.9, 0.8, 0.7)}, None),
    ("roughconductor_0.8", "roughconductor", {**GGX, "alpha": 0.8, "eta": CU, "k": CU_K}, None),
    ("dielectric_default", "dielectric", {}, None),
    ("dielectric_water", "dielectric", {"int_ior": "water", "ext_ior": 1.2,
                                        "specular_transmittance": (0.5, 0.7, 0.9)}, None),
    ("dielectric_inverted", "dielectric", {"int_ior": 1.0, "ext_ior": "diamond",
                                           "specular_reflectance": 0.6}, None),
    ("roughdielectric_0.05", "roughdielectric", {**GGX, "alpha": 0.05}, None),
    ("roughdielectric_0.3", "roughdielectric", {**GGX, "alpha": 0.3, "int_ior": "diamond",
                                                "specular_transmittance": (0.5, 0.7, 0.9)}, None),
    ("roughdielectric_0.8", "roughdielectric", {**GGX, "alpha": 0.8, "int_ior": 1.0,
                                                "ext_ior": 1.33}, None),
    # Mitsuba's default distribution is Beckmann
    ("roughconductor_beckmann_default", "roughconductor", {}, None),
    ("roughconductor_beckmann_0.01", "roughconductor", {**BECKMANN, "alpha": 0.01, "eta": CU,
                                                        "k": CU_K}, None),
    ("roughconductor_beckmann_0.05", "roughconductor", {**BECKMANN, "alpha": 0.05, "eta": CU,
                                                        "k": CU_K}, None),
    ("roughconductor_beckmann_0.3", "roughconductor", {**BECKMANN, "alpha": 0.3, "eta": 1.5,
                                                       "k": 2.0}, None),
    ("roughconductor_beckmann_0.8", "roughconductor", {**BECKMANN, "alpha": 0.8, "eta": CU,
                                                       "k": CU_K}, None),
    ("twosided_roughconductor_beckmann", "twosided", {},
     ("roughconductor", {"alpha": 0.2, "eta": CU, "k": CU_K})),
    ("roughdielectric_beckmann_default", "roughdielectric", {}, None),
    ("roughdielectric_beckmann_0.02", "roughdielectric", {**BECKMANN, "alpha": 0.02,
                                                          "int_ior": 1.33}, None),
    ("roughdielectric_beckmann_0.3", "roughdielectric", {**BECKMANN, "alpha": 0.3,
                                                         "int_ior": "diamond"}, None),
    ("roughdielectric_beckmann_0.8", "roughdielectric", {**BECKMANN, "alpha": 0.8,
                                                         "int_ior": 1.0, "ext_ior": 1.33}, None),
    ("plastic_default", "plastic", {}, None),
    ("plastic_rgb_nonlinear", "plastic", {"diffuse_reflectance": (0.8, 0.3, 0.1), "int_ior": 1.7,
                                          "specular_reflectance": (0.9, 0.7, 0.5),
                                          "nonlinear": True}, None),
    ("plastic_inverted", "plastic", {"int_ior": 1.2, "ext_ior": "water",
                                     "diffuse_reflectance": 0.9}, None),
    ("twosided_plastic", "twosided", {}, ("plastic", {"diffuse_reflectance": (0.2, 0.4, 0.6)})),
    ("roughplastic_default", "roughplastic", {}, None),
    ("roughplastic_0.05", "roughplastic", {**GGX, "alpha": 0.05, "int_ior": "bk7"}, None),
    ("roughplastic_0.3_nonlinear", "roughplastic",
     {**GGX, "alpha": 0.3, "diffuse_reflectance": (0.2, 0.9, 0.4), "specular_reflectance": 0.7,
      "nonlinear": True}, None),
    ("roughplastic_0.8", "roughplastic", {**GGX, "alpha": 0.8, "int_ior": 2.0,
                                          "diffuse_reflectance": 0.1}, None),
    ("roughplastic_beckmann_0.02", "roughplastic", {**BECKMANN, "alpha": 0.02, "int_ior": 1.33},
     None),
    ("roughplastic_beckmann_inverted", "roughplastic",
     {**BECKMANN, "alpha": 0.5, "int_ior": 1.2, "ext_ior": 1.6, "nonlinear": True,
      "diffuse_reflectance": (0.9, 0.5, 0.1)}, None),
    ("twosided_roughplastic", "twosided", {}, ("roughplastic", {**GGX, "alpha": 0.2})),
    # Mitsuba's named conductors, in its RGB values
    ("conductor_Au", "conductor", {"material": "Au", "specular_reflectance": 0.9}, None),
    ("roughconductor_Cu", "roughconductor", {**GGX, "alpha": 0.2, "material": "Cu"}, None),
    ("thindielectric_default", "thindielectric", {}, None),
    # total reflection at the faces beyond 24°; tinted lobes
    ("thindielectric_inverted", "thindielectric",
     {"int_ior": 1.0, "ext_ior": "diamond", "specular_reflectance": (0.9, 0.8, 0.7),
      "specular_transmittance": (0.5, 0.7, 0.9)}, None),
    # masks: the nested BSDF times the opacity, and a null lobe (rgb opacity: its mean)
    ("mask_diffuse", "mask", {"opacity": 0.3}, ("diffuse", {"reflectance": (0.2, 0.5, 0.8)})),
    ("mask_roughplastic", "mask", {"opacity": (0.9, 0.6, 0.3)},
     ("roughplastic", {**GGX, "alpha": 0.2})),
    ("mask_roughdielectric", "mask", {"opacity": 0.7}, ("roughdielectric", {**GGX, "alpha": 0.3})),
    ("mask_conductor", "mask", {}, ("conductor", {"eta": CU, "k": CU_K})),
    # the principled BSDF in the table (its lobes are compared in tests/test_principled.py)
    ("principled_default", "principled", {}, None),
    ("mask_principled", "mask", {"opacity": 0.6},
     ("principled", {"metallic": 0.3, "clearcoat": 0.5, "sheen": 0.3,
                     "base_color": (0.8, 0.4, 0.2)})),
]
SPEC_IDS = [s[0] for s in SPECS]
# compared with Mitsuba 3 with -m slow only
SLOW_SPECS = [
    ("conductor_Ag", "conductor", {"material": "Ag"}, None),
    ("conductor_TiO2-e", "conductor", {"material": "TiO2-e"}, None),     # k ≈ 0
    ("roughconductor_Al", "roughconductor", {**BECKMANN, "alpha": 0.3, "material": "Al"}, None),
    ("roughconductor_Cr", "roughconductor", {**GGX, "alpha": 0.05, "material": "Cr"}, None),
    ("roughconductor_d-C", "roughconductor", {"alpha": 0.5, "material": "d-C"}, None),  # k = 0
    ("twosided_roughconductor_W", "twosided", {}, ("roughconductor", {"material": "W"})),
    ("thindielectric_water", "thindielectric", {"int_ior": "water", "ext_ior": 1.2,
                                                "specular_transmittance": 0.6}, None),
    ("thindielectric_equal_ior", "thindielectric", {"int_ior": 1.4, "ext_ior": 1.4}, None),
]


def _random_specs(seed, count):
    """Rough BSDFs with random parameters (the ranges of `random_scenes`), for the
    comparisons with Mitsuba's numbers beyond the hand-picked ones above."""
    rng = np.random.default_rng(seed)
    specs = []
    for i in range(count):
        kind = ("roughconductor", "roughdielectric", "twosided")[i % 3]
        if kind == "roughdielectric":
            props = {**GGX, "alpha": round(float(rng.uniform(0.05, 0.6)), 3),
                     "int_ior": round(float(rng.uniform(1.1, 2.0)), 3),
                     "ext_ior": round(float(rng.uniform(1.0, 1.5)), 3)}
        else:
            props = {**GGX, "alpha": round(float(rng.uniform(0.05, 0.8)), 3),
                     "eta": tuple(np.round(rng.uniform(0.2, 2.5, 3), 3)),
                     "k": tuple(np.round(rng.uniform(0.5, 4.5, 3), 3))}
        spec = (kind, props, None) if kind != "twosided" else ("twosided", {}, ("roughconductor", props))
        specs.append((f"random{i}_{kind}",) + spec)
    return specs


RANDOM_SPECS = _random_specs(11, 6)
ALL_SPECS = SPECS + [(t + "_1e-4", t, {**GGX, "alpha": 1e-4}, None)
                     for t in ("roughconductor", "roughdielectric")]
DELTA = {"twosided_conductor", "conductor_mirror", "conductor_etak", "dielectric_default", "dielectric_water",
         "dielectric_inverted", "conductor_Au", "thindielectric_default", "thindielectric_inverted",
         "conductor_Ag", "conductor_TiO2-e", "thindielectric_water", "thindielectric_equal_ior",
         "mask_conductor"}
COMPARED = ([pytest.param(s, id=s[0]) for s in SPECS + RANDOM_SPECS]
            + [pytest.param(s, id=s[0], marks=pytest.mark.slow) for s in SLOW_SPECS])


def _material(spec):
    _, type_name, props, nested = spec
    inner = [bsdf.make_material(nested[0], nested[1], [])] if nested else []
    return bsdf.make_material(type_name, props, inner)


def _mitsuba(spec):
    def conv(type_name, props):
        d = {"type": type_name}
        for k, v in props.items():
            d[k] = {"type": "rgb", "value": list(v)} if isinstance(v, tuple) else v
        return d
    _, type_name, props, nested = spec
    d = conv(type_name, props)
    if nested:
        d["inner"] = conv(*nested)
    return mi.load_dict(d)


def _table(spec):
    """A table with ``spec`` at index 0 (always the same size, so that compiles are shared)."""
    return bsdf.pack_materials([_material(s) for s in [spec] + ALL_SPECS[1:]])


def _unit(n, seed):
    v = np.random.default_rng(seed).normal(size=(3, n))
    return (v / np.linalg.norm(v, axis=0)).astype(np.float32)


def _polar(theta_deg, phi_deg=30.0):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], np.float32)


def _direction_pairs():
    """Random pairs plus the hard cases: normal incidence, grazing, mirror and refraction peaks."""
    n = 300
    wi, wo = _unit(n, 1), _unit(n, 2)
    special_wi = [_polar(0.0), _polar(89.9), _polar(45.0), _polar(135.0), _polar(179.0), _polar(70)]
    extra_wi, extra_wo = [], []
    for w in special_wi:
        mirror = np.array([-w[0], -w[1], w[2]])
        for o in (mirror, -w, np.array([0, 0, 1.0]), np.array([0, 0, -1.0]),
                  mirror * np.array([1, 1, -1]), _polar(80, 200), _polar(100, 200)):
            extra_wi.append(w)
            extra_wo.append(o / np.linalg.norm(o))
    wi = np.concatenate([wi, np.array(extra_wi, np.float32).T], axis=1)
    wo = np.concatenate([wo, np.array(extra_wo, np.float32).T], axis=1)
    return wi, wo


def _peak_pairs(eta, n=150, seed=5):
    """Pairs near the peaks of sharp lobes (Beckmann's fall off as e^{−tan²θm/α²}): wi random
    above, wo mirrored or refracted (relative IOR ``eta``, mirrored under total internal
    reflection) about normals tilted by about 0.003 to 0.3."""
    rng = np.random.default_rng(seed)
    wi = _unit(n, seed).astype(np.float64)
    wi[2] = np.abs(wi[2])
    m = np.concatenate([np.geomspace(3e-3, 0.3, n)[None] * rng.normal(size=(2, n)),
                        np.ones((1, n))])
    m /= np.linalg.norm(m, axis=0)
    c = np.sum(wi * m, 0)
    mirror = 2 * c * m - wi
    k = 1 - (1 - c * c) / eta ** 2
    refract = -wi / eta + m * (c / eta - np.sqrt(np.maximum(k, 0)))
    wo = np.where(np.arange(n) % 2 & (k > 0), refract, mirror)
    return wi.astype(np.float32), (wo / np.linalg.norm(wo, axis=0)).astype(np.float32)


def reflection_mismatch(wi, wo):
    """``[N]``: how far the pairs ``[3, N]`` leave a reflection's pdf undetermined.

    A reflection pair's pdf is defined by the inputs only to within the mismatch of
    wi·h and wo·h (h = normalize(wi + wo)), equal for exact unit vectors: float32 inputs
    near grazing mirror configurations make it ~1e-2, and implementations use wi·h / wo·h
    differently, so a pdf tolerance widens by that (float64) mismatch (0 for transmission)."""
    w64i, w64o = wi.astype(np.float64), wo.astype(np.float64)
    h = w64i + w64o
    h /= np.maximum(np.linalg.norm(h, axis=0), 1e-300)
    di, do = np.sum(w64i * h, 0), np.sum(w64o * h, 0)
    return np.where(w64i[2] * w64o[2] > 0, np.abs(di - do) / np.maximum(np.abs(di), 1e-300), 0)


def _si(w):
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(*[float(c) for c in w])
    return si


# ------------------------------------------------------------------ host side: parameters

def test_mitsuba_defaults():
    """Defaults from Mitsuba 3's plugin documentation."""
    d = bsdf.make_material("diffuse", {}, [])
    assert d.kind == "diffuse" and d.reflectance == (0.5, 0.5, 0.5) and not d.twosided
    c = bsdf.make_material("conductor", {}, [])
    assert c.cond_eta == (0, 0, 0) and c.cond_k == (1, 1, 1) and c.reflectance == (1, 1, 1)
    for t in ("roughconductor", "roughdielectric"):
        m = bsdf.make_material(t, {}, [])
        assert m.alpha == pytest.approx(0.1) and m.beckmann
        assert not bsdf.make_material(t, {"distribution": "GGX"}, []).beckmann
    for t in ("dielectric", "roughdielectric", "thindielectric"):
        m = bsdf.make_material(t, {}, [])
        assert m.eta == pytest.approx(1.5046 / 1.000277)
        assert m.reflectance == (1, 1, 1) and m.transmittance == (1, 1, 1)
    assert bsdf.make_material("dielectric", {"int_ior": "Diamond", "ext_ior": "water"},
                              []).eta == pytest.approx(2.419 / 1.3330)
    assert bsdf.make_material("diffuse", {"reflectance": 0.25}, []).reflectance == (0.25,) * 3
    assert bsdf.make_material("roughconductor", {**GGX, "alpha_u": 0.2, "alpha_v": 0.2},
                              []).alpha == pytest.approx(0.2)
    for t in ("plastic", "roughplastic"):
        m = bsdf.make_material(t, {}, [])
        assert m.diffuse == (0.5,) * 3 and m.reflectance == (1, 1, 1) and not m.nonlinear
        assert m.eta == pytest.approx(1.49 / 1.000277)          # polypropylene in air
        assert m.specular_weight == pytest.approx(1 / 1.5)      # mean ρ_s / (mean ρ_d + mean ρ_s)
    assert bsdf.make_material("plastic", {}, []).internal == pytest.approx(
        fresnel.diffuse_reflectance(1.000277 / 1.49))
    m = bsdf.make_material("roughplastic", {}, [])
    assert m.alpha == pytest.approx(0.1) and m.beckmann and len(m.transmittance_table) == 64
    m = bsdf.make_material("plastic", {"diffuse_reflectance": (0.1, 0.2, 0.3),
                                       "specular_reflectance": 0.4}, [])
    assert m.specular_weight == pytest.approx(0.4 / 0.6)


def test_diffuse_fresnel_reflectance_is_mitsubas():
    """Mitsuba's fits, and the hemispherical average of F they approximate (within 1 %)."""
    mu = np.linspace(0, 1, 20001)[1:]
    for eta in (0.4, 1 / 1.49, 0.95, 1.0, 1.2, 1.49, 2.4, 6.0):
        ours = fresnel.diffuse_reflectance(eta)
        assert ours == pytest.approx(mi.fresnel_diffuse_reflectance(eta), rel=1e-6, abs=1e-6)
        f = np.asarray(fresnel.dielectric(jnp.asarray(mu, jnp.float32), jnp.float32(eta))[0])
        assert ours == pytest.approx(np.mean(f * 2 * mu), rel=1e-2, abs=1e-3)


@pytest.mark.parametrize("type_name,props,nested,words", [
    ("diffuse", {"foo": 1.0}, [], ["foo", "diffuse"]),
    ("roughconductor", {"distribution": "phong"}, [], ["distribution", "ggx", "beckmann"]),
    ("roughdielectric", {"distribution": 1.0}, [], ["distribution", "ggx", "beckmann"]),
    ("roughconductor", {**GGX, "alpha_u": 0.1, "alpha_v": 0.3}, [], ["alpha_u", "alpha_v"]),
    ("conductor", {"material": "au"}, [], ["material", "'au'", "Au", "none", "case"]),
    ("roughconductor", {"material": "NONE"}, [], ["material", "none"]),
    ("conductor", {"material": "Au", "eta": 1.0}, [], ["material", "eta"]),
    ("roughconductor", {"material": "Au", "k": 1.0}, [], ["material", "'k'"]),
    ("conductor", {"material": 1.0}, [], ["material", "string"]),
    ("thindielectric", {"alpha": 0.1}, [], ["alpha", "thindielectric"]),
    ("twosided", {}, [("thindielectric", {})], ["twosided", "thindielectric"]),
    ("dielectric", {"int_ior": "glass"}, [], ["int_ior", "glass", "bk7"]),
    ("dielectric", {"int_ior": 1.5, "ext_ior": 1.5}, [], ["int_ior", "ext_ior"]),
    ("dielectric", {"eta": 1.3}, [], ["eta", "dielectric"]),
    ("diffuse", {"reflectance": "red"}, [], ["reflectance"]),
    ("roughconductor", {**GGX, "alpha": -0.1}, [], ["alpha"]),
    ("twosided", {}, [("dielectric", {})], ["twosided", "dielectric"]),
    ("twosided", {}, [], ["twosided"]),
    ("blendbsdf", {}, [], ["blendbsdf"]),
    ("plastic", {"alpha": 0.1}, [], ["alpha", "plastic"]),
    ("plastic", {"reflectance": 0.5}, [], ["reflectance", "plastic"]),
    ("plastic", {"nonlinear": 1.0}, [], ["nonlinear"]),
    ("roughplastic", {"int_ior": 1.5, "ext_ior": 1.5}, [], ["int_ior", "ext_ior"]),
    ("roughplastic", {"alpha_u": 0.1, "alpha_v": 0.3}, [], ["alpha_u", "alpha_v"]),
    ("roughplastic", {"distribution": "phong"}, [], ["distribution"]),
    ("mask", {"opacity": 0.5}, [], ["mask", "nested", "0"]),
    ("mask", {}, [("diffuse", {}), ("diffuse", {})], ["mask", "nested", "2"]),
    ("mask", {"opacity": "half"}, [("diffuse", {})], ["mask", "opacity"]),
])
def test_unsupported_input_names_the_parameter(type_name, props, nested, words):
    inner = [bsdf.make_material(t, p, []) for t, p in nested]
    with pytest.raises(ValueError) as err:
        bsdf.make_material(type_name, props, inner)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def test_textured_roughness_and_masks_where_mitsuba_takes_them():
    """A roughness texture on the kinds whose roughness Mitsuba reads per hit (not the rough
    plastic, whose tables depend on it); a mask's opacity clipped to [0, 1], a texture kept
    for the opacity row; a mask of a mask refused."""
    tex = texture.Texture(texture.CHECKERBOARD)
    for kind in bsdf.TEXTURED_ROUGHNESS:
        assert bsdf.make_material(kind, {"alpha": tex}, []).textures == (("alpha", tex),)
    with pytest.raises(ValueError, match="roughplastic: parameter 'alpha' does not take a texture"):
        bsdf.make_material("roughplastic", {"alpha": tex}, [])
    inner = bsdf.make_material("diffuse", {}, [])
    assert bsdf.make_material("mask", {"opacity": 1.7}, [inner]).opacity == 1.0
    assert not bsdf.make_material("mask", {"opacity": 1.0}, [inner]).masked
    masked = bsdf.make_material("mask", {"opacity": tex}, [inner])
    assert masked.masked and masked.textures == (("opacity", tex),)
    with pytest.raises(ValueError, match="already a mask"):
        bsdf.make_material("mask", {}, [masked])


@pytest.mark.parametrize("type_name,props,nested", [
    ("conductor", {"material": "au"}, None), ("roughconductor", {"material": "NONE"}, None),
    ("conductor", {"material": "Au", "eta": 1.0}, None),
    ("roughconductor", {"material": "Au", "k": 1.0}, None),
    ("twosided", {}, ("thindielectric", {}))])
def test_mitsuba_refuses_the_same(type_name, props, nested):
    """What `make_material` refuses above for named conductors and thin dielectrics, Mitsuba 3
    refuses too (an unknown file, both material and eta, k left unused, a transmitter under
    twosided); what it takes, Mitsuba takes."""
    with pytest.raises(Exception):
        _mitsuba(("", type_name, props, nested))
    for spec in [("", "conductor", {"material": "none", "k": 2.0}, None),
                 ("", "roughconductor", {"material": "Cu_palik"}, None),
                 ("", "thindielectric", {"int_ior": 1.3, "ext_ior": 1.3}, None)]:
        _mitsuba(spec)
        _material(spec)


def test_conductor_table_is_mitsubas():
    """`conductors.CONDUCTORS` is what the installed Mitsuba 3 loads for each name it has
    data for (`tests/conductor_table.py`), and a named conductor's eta and k are its entry."""
    assert conductors.CONDUCTORS == mitsuba_conductor_table()
    for name in ("Au", "Cu", "Ag", "a-C"):
        for t in ("conductor", "roughconductor"):
            m = bsdf.make_material(t, {"material": name}, [])
            assert (m.cond_eta, m.cond_k) == conductors.CONDUCTORS[name]


def test_thindielectric_closed_form():
    """From either side: reflection (u_lobe = 0) to the mirror direction with probability
    R' = R + T²R / (1 − R²), R the Fresnel reflectance at |cos θi| (float64, `fresnel`'s
    closed form), T = 1 − R; transmission (u_lobe = 1) straight on, wo = −wi, with 1 − R'."""
    cos = np.concatenate([np.linspace(-1, -0.01, 50), np.linspace(0.01, 1, 50)])
    wi = np.stack([np.sqrt(1 - cos ** 2), 0 * cos, cos]).astype(np.float32)
    n, eta = wi.shape[1], 1.5046 / 1.000277
    c = np.abs(cos)
    ct = np.sqrt(1 - (1 - c * c) / eta ** 2)
    r = 0.5 * (((c - eta * ct) / (c + eta * ct)) ** 2 + ((ct - eta * c) / (ct + eta * c)) ** 2)
    r_sheet = r + (1 - r) ** 2 * r / (1 - r * r)
    mats = _table(("", "thindielectric", {}, None))
    for u, wo, p in ((0.0, wi * np.array([[-1], [-1], [1]]), r_sheet), (1.0, -wi, 1 - r_sheet)):
        s = SAMPLE(mats, jnp.zeros(n, jnp.int32), jnp.asarray(wi), jnp.full(n, u, jnp.float32),
                   jnp.full((2, n), 0.5, jnp.float32))
        assert np.all(np.asarray(s.delta)) and np.all(np.asarray(s.weight) == 1)
        np.testing.assert_array_equal(np.asarray(s.wo), wo)
        np.testing.assert_allclose(np.asarray(s.pdf), p, rtol=2e-5)


def test_pack_materials_table():
    mats = bsdf.pack_materials([_material(s) for s in SPECS])
    m = len(SPECS)
    assert mats.kind.shape == (m,) and mats.reflectance.shape == (3, m)
    assert mats.kind.dtype == jnp.int32 and mats.alpha.dtype == jnp.float32
    smooth = np.asarray(bsdf.is_smooth(bsdf.gather(mats, jnp.arange(m))))
    assert [not s for s in smooth] == [sid in DELTA for sid in SPEC_IDS]


# ------------------------------------------------------------------ against Mitsuba 3

def _close(ours, ref, rtol=2e-4, scale_atol=1e-6):
    ref = np.asarray(ref, np.float64)
    atol = scale_atol * max(np.abs(ref).max(), 1e-3)
    bad = np.abs(np.asarray(ours) - ref) > rtol * np.abs(ref) + atol
    return np.flatnonzero(bad.reshape(-1, ref.shape[-1]).any(axis=0) if ref.ndim > 1
                          else bad)


@pytest.mark.parametrize("spec", COMPARED)
def test_eval_and_pdf_match_mitsuba(spec):
    wi, wo = _direction_pairs()
    material = _material(spec)
    if material.beckmann:
        wi, wo = (np.concatenate(p, 1) for p in zip((wi, wo), _peak_pairs(material.eta)))
    n = wi.shape[1]
    f, p = (np.asarray(x) for x in EVAL_PDF(_table(spec), jnp.zeros(n, jnp.int32),
                                            jnp.asarray(wi), jnp.asarray(wo)))
    b, ctx = _mitsuba(spec), mi.BSDFContext()
    f_ref = np.array([b.eval(ctx, _si(wi[:, i]), mi.Vector3f(*wo[:, i])) for i in range(n)]).T
    p_ref = np.array([b.pdf(ctx, _si(wi[:, i]), mi.Vector3f(*wo[:, i])) for i in range(n)])
    if spec[0] in DELTA:   # no non-delta lobe: both are zero everywhere
        assert not np.any(f_ref) and not np.any(p_ref)
    else:
        # sharp lobes, and total reflection off a coating of lower IOR than outside
        assert (p_ref > 0).sum() > n // (10 if material.beckmann or material.eta < 1 else 5)
    bad_f, bad_p = _close(f, f_ref), _close(p, p_ref, rtol=2e-4 + 2 * reflection_mismatch(wi, wo))
    assert bad_f.size == 0, (wi[:, bad_f[0]], wo[:, bad_f[0]], f[:, bad_f[0]], f_ref[:, bad_f[0]])
    assert bad_p.size == 0, (wi[:, bad_p[0]], wo[:, bad_p[0]], p[bad_p[0]], p_ref[bad_p[0]])


@pytest.mark.parametrize("spec", COMPARED)
def test_sample_matches_mitsuba(spec):
    """Non-delta: at Mitsuba's sampled directions our pdf equals its pdf and our f cos / pdf
    its weight. Delta: the same uniforms give the same lobe, direction, weight and
    probability (for a plastic, ``u_lobe`` picks its specular lobe as Mitsuba's sample1)."""
    n = 300
    rng = np.random.default_rng(3)
    wi = np.concatenate([_unit(n - 3, 4), np.stack([_polar(0), _polar(89.5), _polar(160)], 1)], 1)
    u = rng.random((3, n)).astype(np.float32)
    b, ctx = _mitsuba(spec), mi.BSDFContext()
    ref = [b.sample(ctx, _si(wi[:, i]), float(u[0, i]), mi.Point2f(float(u[1, i]), float(u[2, i])))
           for i in range(n)]
    wo_ref = np.array([r[0].wo for r in ref], np.float32).T
    pdf_ref = np.array([r[0].pdf for r in ref])
    w_ref = np.array([r[1] for r in ref]).T
    delta_ref = np.array([bool(int(r[0].sampled_type) & int(mi.BSDFFlags.Delta)) for r in ref])
    valid = np.any(w_ref > 0, axis=0)
    assert valid.sum() > n // 4
    mats, mid = _table(spec), jnp.zeros(n, jnp.int32)
    s = SAMPLE(mats, mid, jnp.asarray(wi), jnp.asarray(u[0]), jnp.asarray(u[1:]))
    assert np.array_equal(np.asarray(s.delta)[valid], delta_ref[valid])
    on_delta = valid & delta_ref
    np.testing.assert_allclose(np.asarray(s.wo)[:, on_delta], wo_ref[:, on_delta], atol=2e-6)
    np.testing.assert_allclose(np.asarray(s.weight)[:, on_delta], w_ref[:, on_delta], rtol=2e-5,
                               atol=1e-7)
    np.testing.assert_allclose(np.asarray(s.pdf)[on_delta], pdf_ref[on_delta], rtol=2e-5, atol=1e-7)
    if spec[0] in DELTA:
        assert np.all(np.asarray(s.delta))
        assert np.array_equal(np.any(np.asarray(s.weight) > 0, axis=0), valid)
        np.testing.assert_allclose(np.asarray(s.weight), w_ref, rtol=2e-5, atol=1e-7)
        return
    valid = valid & ~delta_ref
    f, p = (np.asarray(x) for x in EVAL_PDF(mats, mid, jnp.asarray(wi), jnp.asarray(wo_ref)))
    # the sample's pdf (of the unrounded direction), or Mitsuba's pdf of the float32 direction
    # we are given: sharp lobes at grazing wi make the two differ by ~4e-4
    pdf_at = np.array([b.pdf(ctx, _si(wi[:, i]), mi.Vector3f(*wo_ref[:, i])) if valid[i] else 0.0
                       for i in range(n)])
    bad = np.intersect1d(_close(p[valid], pdf_ref[valid]), _close(p[valid], pdf_at[valid]))
    assert bad.size == 0
    weight = f[:, valid] / p[valid]
    assert _close(weight, w_ref[:, valid], rtol=5e-4).size == 0


# ------------------------------------------------------------------ Fresnel closed forms

def test_fresnel_closed_forms():
    cos = jnp.asarray(np.linspace(-1, 1, 401), jnp.float32)
    for eta in (1.5, 1 / 1.33, 2.4):
        f, cos_t, eta_it, eta_ti = (np.asarray(x) for x in fresnel.dielectric(cos, jnp.float32(eta)))
        c = np.asarray(cos, np.float64)
        e_it = np.where(c >= 0, eta, 1 / eta)
        # Snell's law, transmitted cosine on the other side (0 under total internal reflection)
        sin_t2 = (1 - c ** 2) / e_it ** 2
        ct = np.where(sin_t2 < 1, np.sqrt(np.maximum(1 - sin_t2, 0)), 0.0)
        np.testing.assert_allclose(cos_t, -np.sign(c + 1e-30) * ct, atol=2e-6)
        np.testing.assert_allclose(eta_it * eta_ti, 1.0, rtol=1e-6)
        # Fresnel equations (s and p) in float64
        ci = np.abs(c)
        with np.errstate(invalid="ignore"):   # 0/0 at grazing TIR, replaced below
            rs = (ci - e_it * ct) / (ci + e_it * ct)
            rp = (ct - e_it * ci) / (ct + e_it * ci)
        ref = np.where(sin_t2 >= 1, 1.0, 0.5 * (rs ** 2 + rp ** 2))
        np.testing.assert_allclose(f, ref, atol=1e-5)   # steep near the critical angle
        assert abs(f[-1] - ((eta - 1) / (eta + 1)) ** 2) < 1e-6
        # a conductor with k = 0 is a dielectric seen from outside
        fc = np.asarray(fresnel.conductor(cos[200:], jnp.float32(eta), jnp.float32(0.0)))
        np.testing.assert_allclose(fc, f[200:], atol=2e-6)
    # Mitsuba's material="none" (eta 0, k 1) reflects everything, exactly
    assert np.all(np.asarray(fresnel.conductor(cos[200:], jnp.float32(0), jnp.float32(1))) == 1)


# ------------------------------------------------------------------ sampling vs pdf

def _microfacet_normal_grid():
    dirs, dw = fine_grid(64, 64, 8)
    up = dirs[2] > 0
    return jnp.asarray(dirs[:, up]), dw[up]


@pytest.mark.parametrize("beckmann", [False, True], ids=["ggx", "beckmann"])
@pytest.mark.parametrize("alpha", [0.05, 0.3, 0.8])
@pytest.mark.parametrize("theta", [0.0, 50.0, 85.0])
def test_microfacet_normalisation(alpha, theta, beckmann):
    """∫ D(m) cos θm dm = 1 and ∫ D_wi(m) dm = 1 (projected-area identity of Smith masking;
    to within Mitsuba's < 0.35 % fit of the Beckmann G1)."""
    m, dw = _microfacet_normal_grid()
    a = jnp.full(m.shape[1:], alpha, jnp.float32)
    b = jnp.full(m.shape[1:], beckmann)
    d = np.asarray(microfacet.d(m, a, b))
    assert abs(np.sum(d * np.asarray(m[2]) * dw) - 1.0) < 2e-3
    wi = jnp.asarray(np.repeat(_polar(theta)[:, None], m.shape[1], 1))
    dv = np.asarray(microfacet.visible_pdf(wi, m, a, b))
    assert abs(np.sum(dv * dw) - 1.0) < (4e-3 if beckmann else 3e-3)


def test_beckmann_g1_fits_the_exact_smith_g1():
    """Mitsuba's rational Beckmann G1 is within 0.35 % of 2 / (1 + erf a + e^{−a²}/(a√π))."""
    a = np.geomspace(1e-3, 1.6, 400)
    erf = np.array([math.erf(x) for x in a])
    exact = 2.0 / (1.0 + erf + np.exp(-a * a) / (a * np.sqrt(np.pi)))
    # v at 1/(α tan θ) = a with α = 1, seen from the front of m = z
    v = jnp.asarray(np.stack([1.0 / np.sqrt(1.0 + a * a), 0 * a, a / np.sqrt(1.0 + a * a)]),
                    jnp.float32)
    g = np.asarray(microfacet.smith_g1(v, jnp.asarray(np.array([[0.0], [0.0], [1.0]])),
                                       jnp.ones(a.size), jnp.ones(a.size, bool)))
    np.testing.assert_allclose(g, exact, rtol=3.5e-3)


def _sample_batch(spec, wi, n, seed):
    mats, mid = _table(spec), jnp.zeros(n, jnp.int32)
    key1, key2 = jax.random.split(jax.random.PRNGKey(seed))
    wib = jnp.asarray(np.repeat(wi[:, None], n, 1))
    s = SAMPLE(mats, mid, wib, jax.random.uniform(key1, (n,)), jax.random.uniform(key2, (2, n)))
    return mats, s


def _pdf_at(mats, wi):
    """The pdf for a fixed wi as a function of directions ``[3, K]``."""
    def pdf_at(dirs):
        k = dirs.shape[1]
        return EVAL_PDF(mats, jnp.zeros(k, jnp.int32), jnp.asarray(np.repeat(wi[:, None], k, 1)),
                        jnp.asarray(dirs))[1]
    return pdf_at


def _check_follows_pdf(spec, theta, n=100_000, seed=0, significance=1e-3, sub_phi=16):
    wi = _polar(theta)
    mats, s = _sample_batch(spec, wi, n, seed)
    valid = (np.asarray(s.pdf) > 0) & ~np.asarray(s.delta)   # the smooth lobes' samples

    pval, integral = sphere_fit_pvalue(_pdf_at(mats, wi), np.asarray(s.wo), valid, sub=sub_phi)
    frac = valid.mean()
    if frac == 0:   # one-sided material seen from the back: nothing to sample, zero density
        assert integral == 0 and np.all(np.asarray(s.weight) == 0)
        return
    # the pdf integrates to the probability that a sample is valid (1 where it covers all)
    assert integral < 1.0 + 2e-3
    assert abs(integral - frac) < 4 * np.sqrt(frac * (1 - frac) / n) + 2e-3, (integral, frac)
    if spec[1] == "diffuse" or spec[2].get("alpha", 1) <= 0.05 and theta < 60:
        assert integral > 0.99
    assert pval > significance, pval


def _spec(type_name, alpha, distribution="ggx", **props):
    if type_name == "twosided":
        return ("twosided", "twosided", {}, ("diffuse", {"reflectance": 1.0}))
    if type_name == "diffuse":
        return ("diffuse", "diffuse", {"reflectance": 1.0}, None)
    return (type_name, type_name, {"distribution": distribution, "alpha": alpha, **props}, None)


FAST_CHI2 = [("diffuse", 0, 30.0), ("twosided", 0, 120.0), ("roughconductor", 0.3, 0.0),
             ("roughconductor", 0.05, 45.0), ("roughconductor", 0.8, 75.0),
             ("roughdielectric", 0.3, 40.0), ("roughdielectric", 0.05, 150.0),
             ("roughdielectric", 0.8, 100.0)]
BECKMANN_CHI2 = [("roughconductor", 0.3, 0.0), ("roughconductor", 0.05, 45.0),
                 ("roughconductor", 0.8, 80.0), ("roughdielectric", 0.3, 40.0),
                 ("roughdielectric", 0.05, 150.0), ("roughdielectric", 0.8, 100.0)]


@pytest.mark.parametrize("type_name,alpha,theta", FAST_CHI2)
def test_sampling_follows_pdf(type_name, alpha, theta):
    _check_follows_pdf(_spec(type_name, alpha), theta)


@pytest.mark.parametrize("type_name,alpha,theta", BECKMANN_CHI2)
def test_beckmann_sampling_follows_pdf(type_name, alpha, theta):
    _check_follows_pdf(_spec(type_name, alpha, "beckmann"), theta)


PLASTIC_CHI2 = [("plastic", {}, 30.0), ("plastic", {"int_ior": 1.2, "ext_ior": 1.5}, 45.0),
                ("roughplastic", {**GGX, "alpha": 0.3}, 40.0),
                ("roughplastic", {**GGX, "alpha": 0.05, "diffuse_reflectance": 0.1}, 20.0),
                ("roughplastic", {"alpha": 0.2, "nonlinear": True}, 70.0),
                ("roughplastic", {**GGX, "alpha": 0.8, "int_ior": 2.2}, 85.0)]


@pytest.mark.parametrize("type_name,props,theta", PLASTIC_CHI2)
def test_plastic_sampling_follows_pdf(type_name, props, theta):
    """The smooth lobes' samples (a smooth plastic's base; both of a rough plastic's lobes)
    follow the non-delta pdf, which integrates to the probability of sampling them."""
    _check_follows_pdf((type_name, type_name, props, None), theta)


@pytest.mark.slow
@pytest.mark.parametrize("alpha", [0.05, 0.3, 0.8])
@pytest.mark.parametrize("theta", [0.0, 30.0, 60.0, 80.0, 86.0, 120.0, 175.0])
@pytest.mark.parametrize("type_name", ["roughconductor", "roughdielectric", "twosided_rough"])
def test_sampling_follows_pdf_grid(type_name, alpha, theta):
    if type_name == "twosided_rough":
        spec = ("twosided", "twosided", {}, ("roughconductor", {**GGX, "alpha": alpha}))
    else:
        spec = _spec(type_name, alpha, **({"int_ior": 1.7} if type_name[-1] == "c" else {}))
    _check_follows_pdf(spec, theta, n=400_000, seed=int(theta * 10 + alpha * 100),
                       significance=1e-4, sub_phi=64 if 60 < theta < 120 else 16)


def test_chi2_has_power():
    """A sampler that is off (alpha 0.3 samples judged against the alpha 0.4 pdf) fails."""
    wi = _polar(40.0)
    mats, s = _sample_batch(_spec("roughconductor", 0.3), wi, 100_000, 5)
    other = _table(_spec("roughconductor", 0.4))

    pval, _ = sphere_fit_pvalue(_pdf_at(other, wi), np.asarray(s.wo), np.asarray(s.pdf) > 0)
    assert pval < 1e-6


@pytest.mark.parametrize("spec", [s for s in SPECS if s[0] not in DELTA],
                         ids=[s[0] for s in SPECS if s[0] not in DELTA])
def test_weight_is_eval_over_pdf(spec):
    n = 1000
    rng = np.random.default_rng(7)
    wi = jnp.asarray(_unit(n, 8))
    mats, mid = _table(spec), jnp.zeros(n, jnp.int32)
    s = SAMPLE(mats, mid, wi, jnp.asarray(rng.random(n, np.float32)),
               jnp.asarray(rng.random((2, n), np.float32)))
    f, p = (np.asarray(x) for x in EVAL_PDF(mats, mid, wi, s.wo))
    delta = np.asarray(s.delta)
    valid = (np.asarray(s.pdf) > 0) & ~delta
    # only the smooth plastic and masks have a delta lobe besides their smooth ones
    material = _material(spec)
    assert valid.sum() > n // (10 if material.masked else 4)
    assert np.any(delta) == (material.kind == "plastic" or material.masked)
    assert np.all(np.asarray(s.weight)[:, np.asarray(s.pdf) == 0] == 0)
    np.testing.assert_allclose(np.asarray(s.pdf)[valid], p[valid], rtol=2e-3)
    np.testing.assert_allclose(np.asarray(s.weight)[:, valid], f[:, valid] / p[valid], rtol=2e-3)


# ------------------------------------------------------------------ energy (white furnace)

def _mitsuba_albedo(spec, wi, n, seed):
    b, ctx, rng = _mitsuba(spec), mi.BSDFContext(), np.random.default_rng(seed)
    u = rng.random((3, n))
    si = _si(wi)
    w = np.array([b.sample(ctx, si, u[0, i], mi.Point2f(u[1, i], u[2, i]))[1][0]
                  for i in range(n)])
    return w.mean(), w.std() / np.sqrt(n)


FURNACE = [("roughconductor", 0.3, 10.0), ("roughconductor", 0.8, 70.0),
           ("roughdielectric", 0.3, 30.0), ("roughdielectric", 0.8, 140.0),
           ("twosided", 0, 130.0), ("diffuse", 0, 60.0)]


@pytest.mark.parametrize("type_name,alpha,theta", FURNACE)
def test_white_furnace(type_name, alpha, theta):
    """E[weight] of white BSDFs: ≤ 1 (energy; the dielectric's radiance weight is made a flux
    weight by the η² it carries), and equal to Mitsuba 3's own estimate."""
    spec = _spec(type_name, alpha)
    wi = _polar(theta)
    n = 100_000
    _, s = _sample_batch(spec, wi, n, 11)
    w = np.asarray(s.weight)[0]
    wo_z = np.asarray(s.wo)[2]
    if type_name == "roughdielectric":
        eta = 1.5046 / 1.000277
        eta_it = eta if wi[2] > 0 else 1 / eta
        flux = np.where(wo_z * wi[2] < 0, w * eta_it ** 2, w)
    else:
        flux = w
    assert flux.mean() <= 1.0 + 4 * flux.std() / np.sqrt(n)
    if type_name in ("diffuse", "twosided"):
        assert np.all(w == 1.0)
        return
    m_ref, se_ref = _mitsuba_albedo(spec, wi, 20_000, 12)
    se = w.std() / np.sqrt(n)
    assert abs(w.mean() - m_ref) < 4 * np.hypot(se, se_ref), (w.mean(), m_ref)
    # single-scattering GGX loses energy, more at high roughness, but never most of it
    assert 0.5 < flux.mean() < 1.0


# ------------------------------------------------------------------ robustness

def test_outputs_finite_in_degenerate_configurations():
    dirs = [np.array(v, np.float32) for v in
            ([0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 1e-7], [0.6, 0.8, -1e-7], [0, 0, 0])]
    dirs += [_polar(t, p) for t in (0.001, 45, 89.999, 90, 90.001, 179.999) for p in (0, 77)]
    pairs = [(a, b) for a in dirs for b in dirs]
    wi = np.stack([a for a, _ in pairs], 1)
    wo = np.stack([b for _, b in pairs], 1)
    n = wi.shape[1]
    specs = ALL_SPECS
    mats = bsdf.pack_materials([_material(s) for s in specs])
    rng = np.random.default_rng(0)
    for mid in range(len(specs)):
        m = jnp.full(n, mid, jnp.int32)
        f, p = EVAL_PDF(mats, m, jnp.asarray(wi), jnp.asarray(wo))
        for u0 in (0.0, 0.5, 0.999999):
            s = SAMPLE(mats, m, jnp.asarray(wi), jnp.full(n, u0, jnp.float32),
                       jnp.asarray(rng.random((2, n), np.float32)))
            for arr in (f, p, *s[:3]):
                assert np.all(np.isfinite(np.asarray(arr))), specs[mid][0]
            assert np.all(np.asarray(s.pdf) >= 0) and np.all(np.asarray(s.weight) >= 0)
        assert np.all(np.asarray(p) >= 0) and np.all(np.asarray(f) >= 0)


def test_mixed_table_selects_per_item():
    """A batch mixing every material equals batches of one material each."""
    mats = bsdf.pack_materials([_material(s) for s in ALL_SPECS])
    k = len(ALL_SPECS)
    n = 50 * k
    wi, wo = jnp.asarray(_unit(n, 20)), jnp.asarray(_unit(n, 21))
    mid = jnp.asarray(np.arange(n) % k, jnp.int32)
    rng = np.random.default_rng(22)
    ul, ud = jnp.asarray(rng.random(n, np.float32)), jnp.asarray(rng.random((2, n), np.float32))
    f, p = EVAL_PDF(mats, mid, wi, wo)
    s = SAMPLE(mats, mid, wi, ul, ud)
    for j, spec in enumerate(ALL_SPECS):
        sel = np.flatnonzero(np.arange(n) % k == j)
        single, zero = _table(spec), jnp.zeros(sel.size, jnp.int32)
        f1, p1 = EVAL_PDF(single, zero, wi[:, sel], wo[:, sel])
        s1 = SAMPLE(single, zero, wi[:, sel], ul[sel], ud[:, sel])
        # equal up to float32 rounding (XLA fuses the two batch shapes differently)
        np.testing.assert_allclose(np.asarray(f)[:, sel], np.asarray(f1), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(np.asarray(p)[sel], np.asarray(p1), rtol=1e-5, atol=1e-7)
        for a, b in zip(s, s1):
            np.testing.assert_allclose(np.asarray(a)[..., sel], np.asarray(b), rtol=1e-5,
                                       atol=1e-6)


# ------------------------------------------------------------------ a plastic at a guided vertex

@jax.jit
def _guided_plastic_draws(u):
    """`mixture.sample` at smooth-plastic vertices (normal +z, wi 60° off it) under a built
    one-leaf guide with an empty, hence uniform (1/4π), D-tree and α = 0.4, with uniforms
    ``u [6, N]``; and the plain BSDF samples of the same ``u_lobe``, ``u_dir``."""
    n = u.shape[1]
    tree = sdtree.new(np.zeros(3), np.ones(3))
    guide = mixture.make_guide(tree, jnp.full(tree.s_child.shape, 0.4, jnp.float32),
                               jnp.asarray(True), jnp.asarray(False))
    mats = bsdf.pack_materials([bsdf.make_material("plastic", {"diffuse_reflectance": 0.6}, [])])
    g = bsdf.gather(mats, jnp.zeros(n, jnp.int32))
    normal = jnp.broadcast_to(jnp.array([[0.0], [0.0], [1.0]]), (3, n))
    frame = (*vecmath.orthonormal_basis(normal), normal)
    wi = jnp.broadcast_to(jnp.asarray(_polar(60.0))[:, None], (3, n))
    vs = mixture.sample(guide, g, jnp.zeros(n, jnp.int32), frame, wi, u[0], u[1], u[2:4], u[4:6])
    f, p = bsdf.eval_pdf_at(g, wi, vecmath.to_local(vs.direction, *frame))
    return vs, bsdf.sample_at(g, wi, u[1], u[2:4]), f, p


def test_plastic_delta_lobe_at_a_guided_vertex():
    """A guided vertex's BSDF sample from a delta lobe is not a mixture sample (as in the PPG
    reference): probability α P_spec, weight the lobe's / α, p_bsdf = P_spec, p_guide = 0,
    delta. Every other sample has weight f cos / p_final, p_final = α p_bsdf + (1 − α)/4π,
    and the mean weight is the BSDF's albedo, that of its own samples."""
    n, a = 1 << 16, 0.4
    u = jnp.asarray(np.random.default_rng(13).random((6, n)), jnp.float32)
    vs, bs, f, p = (jax.tree_util.tree_map(np.asarray, x) for x in _guided_plastic_draws(u))
    delta = (np.asarray(u[0]) < a) & bs.delta
    assert 0.01 < delta.mean() < 0.2 and np.array_equal(vs.delta, delta)
    np.testing.assert_allclose(vs.pdf[delta], a * bs.pdf[delta], rtol=1e-6)
    np.testing.assert_allclose(vs.weight[:, delta], bs.weight[:, delta] / a, rtol=1e-6)
    np.testing.assert_allclose(vs.f_cos[:, delta], bs.weight[:, delta] * bs.pdf[delta], rtol=1e-6)
    assert np.all(vs.p_bsdf[delta] == bs.pdf[delta]) and np.all(vs.p_guide[delta] == 0)
    mixed = ~delta
    p_final = a * p[mixed] + (1 - a) / (4 * np.pi)
    np.testing.assert_allclose(vs.pdf[mixed], p_final, rtol=1e-4)
    np.testing.assert_allclose(vs.weight[:, mixed], f[:, mixed] / p_final, rtol=1e-4, atol=1e-7)
    w, w_bsdf = vs.weight[0].astype(np.float64), bs.weight[0].astype(np.float64)
    z = (w.mean() - w_bsdf.mean()) / np.sqrt((w.var() + w_bsdf.var()) / n)
    assert abs(z) < 5, (w.mean(), w_bsdf.mean())
