"""The principled BSDF: Mitsuba 3's parameters and defaults, eval and pdf against Mitsuba 3's
own (``scalar_rgb``), sampling that follows the pdf (chi-square), sampled records equal to
Mitsuba's eval and pdf at the sampled direction, mean weight against Mitsuba's sampler, and
finite outputs everywhere."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxppg.render import bsdf, principled
from sphere_chi2 import sphere_fit_pvalue

mi = pytest.importorskip("mitsuba")
mi.set_variant("scalar_rgb")

SETS = {
    "defaults": {},
    "metallic": {"base_color": (0.9, 0.6, 0.3), "metallic": 1.0, "roughness": 0.3},
    "glass": {"base_color": (0.8, 0.9, 1.0), "spec_trans": 0.8, "roughness": 0.4, "eta": 1.33},
    "clearcoat": {"base_color": (0.2, 0.5, 0.8), "clearcoat": 0.8, "clearcoat_gloss": 0.4,
                  "roughness": 0.6, "specular": 0.3},
    "sheen": {"base_color": (0.7, 0.2, 0.4), "sheen": 0.9, "sheen_tint": 0.6, "roughness": 1.0,
              "flatness": 0.4},
    "smooth": {"base_color": (0.5, 0.4, 0.3), "roughness": 0.05, "specular": 0.9,
               "spec_tint": 0.5, "metallic": 0.3},
    "anisotropic": {"base_color": (0.6, 0.7, 0.2), "roughness": 0.5, "anisotropic": 0.7,
                    "metallic": 0.5, "spec_trans": 0.4, "eta": 0.8},
    "everything": {"base_color": (0.3, 0.8, 0.6), "roughness": 0.55, "anisotropic": 0.3,
                   "metallic": 0.2, "spec_trans": 0.3, "eta": 2.0, "spec_tint": 0.2,
                   "sheen": 0.5, "sheen_tint": 0.3, "flatness": 0.7, "clearcoat": 0.5,
                   "clearcoat_gloss": 0.5, "diffuse_reflectance_sampling_rate": 0.5,
                   "main_specular_sampling_rate": 2.0, "clearcoat_sampling_rate": 3.0},
}


def _padded(fn, size):
    """``fn`` jitted, the batch padded to ``size`` lanes, so that every test shares one compile
    (``sphere_fit_pvalue`` evaluates the pdf in chunks of 2^18)."""
    jitted = jax.jit(fn)

    def call(row, *args):
        n = args[0].shape[-1]
        assert n <= size

        def pad(a):
            a = jnp.asarray(a)
            return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, size - n)], mode="edge")
        rows = jnp.asarray(np.repeat(row[:, None], size, 1))
        out = jitted(rows, *(pad(a) for a in args))
        return jax.tree_util.tree_map(lambda a: np.asarray(a[..., :n]), out)
    return call


EVAL_PDF = _padded(principled.eval_pdf, 1 << 18)
SAMPLE = _padded(lambda *a: bsdf.opaque_sample(*principled.sample(*a)), 1 << 17)


def _row(props):
    return principled.pack_row(principled.parameters(props))


def _mitsuba(props):
    d = {"type": "principled"}
    for k, v in props.items():
        d[k] = {"type": "rgb", "value": list(v)} if isinstance(v, tuple) else v
    return mi.load_dict(d)


def _si(w):
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(*[float(c) for c in w])
    return si


def _mitsuba_eval_pdf(b, wi, wo):
    ctx = mi.BSDFContext()
    pairs = [(_si(wi[:, i]), mi.Vector3f(*[float(c) for c in wo[:, i]]))
             for i in range(wi.shape[1])]
    f = np.array([b.eval(ctx, si, w) for si, w in pairs]).T
    p = np.array([b.pdf(ctx, si, w) for si, w in pairs])
    return f, p


def _unit(v):
    return (v / np.linalg.norm(v, axis=0)).astype(np.float32)


def _polar(theta_deg, phi_deg=30.0):
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], np.float32)


def _eta(props):
    return principled.parameters(props).eta


def _direction_pairs(props, n=500, seed=1):
    """``n`` random pairs on the whole sphere, pairs near the peaks of the main lobes (wo the
    reflection or refraction of wi about normals tilted by about the GGX α), and hard cases:
    normal and grazing incidence, wo = ±wi, ±z, the mirror direction."""
    rng = np.random.default_rng(seed)
    wi, wo = _unit(rng.normal(size=(3, n))), _unit(rng.normal(size=(3, n)))
    k = 200
    pi = _unit(rng.normal(size=(3, k))).astype(np.float64)
    alpha = max(0.001, principled.parameters(props).roughness ** 2)
    m = np.concatenate([alpha * rng.normal(size=(2, k)), np.ones((1, k))])
    m /= np.linalg.norm(m, axis=0)
    m *= np.sign(pi[2])
    c = np.sum(pi * m, 0)
    eta = np.where(pi[2] > 0, _eta(props), 1.0 / _eta(props))
    disc = 1 - (1 - c * c) / eta ** 2
    refract = -pi / eta + m * (c / eta - np.sqrt(np.maximum(disc, 0)))
    po = np.where((np.arange(k) % 2 == 1) & (disc > 0), refract, 2 * c * m - pi)
    special_wi = [_polar(t) for t in (0.0, 0.5, 45.0, 89.9, 90.0, 135.0, 179.0)]
    sw, so = [], []
    for w in special_wi:
        for o in (np.array([-w[0], -w[1], w[2]]), -w, w, np.array([0, 0, 1.0]),
                  np.array([0, 0, -1.0]), _polar(80, 200), _polar(100, 200), _polar(90, 10)):
            sw.append(w)
            so.append(o)
    wi = np.concatenate([wi, _unit(pi), _unit(np.array(sw, np.float64).T)], 1)
    wo = np.concatenate([wo, _unit(po), _unit(np.array(so, np.float64).T)], 1)
    return wi, wo


def conditioning(props, wi, wo):
    """``[N]``: the float32 rounding error that a pair's value can carry relatively, beyond
    ~1e-6, from two ill-conditioned quantities (computed in float64):

    * the Fresnel factor at a half-vector h near the critical angle, where the transmitted
      cosine² c = 1 − (1 − (wi·h)²)/η_it² is a cancellation: 1 − F ∝ √c has the relative
      error ε / (2c) (and F itself as much, where F ≈ 1 − 2√c);
    * for reflection pairs, the mismatch |wi·h − wo·h| / |wi·h| of the float32 inputs, which
      leaves the pdf's |wi·h| / |wo·h| undetermined to that much (grazing mirror pairs).
    """
    w64i, w64o = wi.astype(np.float64), wo.astype(np.float64)
    eta = _eta(props)
    reflect = w64i[2] * w64o[2] > 0
    eta_path = np.where(w64i[2] > 0, eta, 1 / eta)
    h = w64i + w64o * np.where(reflect, 1.0, eta_path)
    h /= np.maximum(np.linalg.norm(h, axis=0), 1e-300)
    h *= np.where(h[2] < 0, -1.0, 1.0)
    di, do = np.sum(w64i * h, 0), np.sum(w64o * h, 0)
    eta_it = np.where(di >= 0, eta, 1 / eta)
    cos_t2 = 1 - (1 - di * di) / eta_it ** 2
    fresnel = 6e-8 / np.maximum(np.abs(cos_t2), 1e-300)
    mismatch = np.where(reflect, np.abs(di - do) / np.maximum(np.abs(di), 1e-300), 0.0)
    return np.minimum(fresnel + 2 * mismatch, 1.0)


def _bad(ours, ref, rtol, scale_atol=1e-6):
    """Indices (of the last axis) where ``ours`` and ``ref`` differ by more than ``rtol``
    relatively plus ``scale_atol`` of the largest reference value."""
    atol = scale_atol * max(np.abs(ref).max(), 1e-3)
    bad = np.abs(ours - ref) > rtol * np.abs(ref) + atol
    return np.flatnonzero(bad.reshape(-1, ref.shape[-1]).any(axis=0))


# ------------------------------------------------------------------ host side: parameters

def test_defaults_are_mitsubas():
    """Mitsuba 3's documented defaults; η from specular 0.5 is 2 / (1 − √0.04) − 1 = 1.5;
    with transmission, η = 1 and specular = 0 are moved off 1 (Mitsuba's 1.001 and 0.001)."""
    p = principled.parameters({})
    assert p.base_color == (0.5, 0.5, 0.5) and p.roughness == 0.5
    assert p.eta == pytest.approx(1.5, rel=1e-6)
    assert (p.anisotropic, p.metallic, p.spec_trans, p.spec_tint, p.sheen, p.sheen_tint,
            p.flatness, p.clearcoat, p.clearcoat_gloss) == (0.0,) * 9
    assert (p.diffuse_reflectance_sampling_rate, p.main_specular_sampling_rate,
            p.clearcoat_sampling_rate) == (1.0, 1.0, 1.0)
    assert principled.parameters({"base_color": 0.25}).base_color == (0.25,) * 3
    assert principled.parameters({"eta": 1.0}).eta == 1.0
    assert principled.parameters({"eta": 1.0, "spec_trans": 0.5}).eta == pytest.approx(1.001)
    assert principled.parameters({"specular": 0.0}).eta == 1.0
    assert principled.parameters({"specular": 0.0, "spec_trans": 0.5}).eta == pytest.approx(
        2 / (1 - np.sqrt(0.08e-3)) - 1, rel=1e-6)


def test_row_layout():
    """`pack_row` writes `COLUMNS` in order; `unpack` reads the same fields back per ray."""
    props = SETS["everything"]
    p = principled.parameters(props)
    row = principled.pack_row(p)
    assert row.dtype == np.float32 and row.shape == (principled.ROW,) == (len(principled.COLUMNS),)
    assert principled.COLUMNS[:4] == ("base_color_r", "base_color_g", "base_color_b", "roughness")
    named = dict(zip(principled.COLUMNS, row))
    assert named["eta"] == np.float32(2.0) and named["clearcoat_sampling_rate"] == 3.0
    back = principled.unpack(np.repeat(row[:, None], 2, 1))
    assert back.base_color.shape == (3, 2) and back.roughness.shape == (2,)
    assert np.allclose(back.base_color[:, 0], props["base_color"])
    assert back.main_specular_sampling_rate[1] == 2.0


@pytest.mark.parametrize("props,words", [
    ({"foo": 1.0}, ["foo", "principled"]),
    ({"eta": 1.5, "specular": 0.5}, ["eta", "specular"]),
    ({"roughness": 1.5}, ["roughness", "[0, 1]"]),
    ({"metallic": -0.1}, ["metallic"]),
    ({"base_color": (0.2, 1.2, 0.3)}, ["base_color"]),
    ({"base_color": "red"}, ["base_color"]),
    ({"sheen": (0.1, 0.2, 0.3)}, ["sheen"]),
    ({"eta": "bk7"}, ["eta"]),
    ({"eta": -1.0}, ["eta"]),
    ({"clearcoat_sampling_rate": -1.0}, ["clearcoat_sampling_rate"]),
    ({"metallic": 1.0, "main_specular_sampling_rate": 0.0}, ["main_specular_sampling_rate"]),
    ({"clearcoat": float("nan")}, ["clearcoat"]),
])
def test_bad_input_names_the_parameter(props, words):
    with pytest.raises(ValueError) as err:
        principled.parameters(props)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


@pytest.mark.parametrize("props", [{"foo": 1.0}, {"eta": 1.5, "specular": 0.5}])
def test_mitsuba_refuses_the_same(props):
    with pytest.raises(Exception):
        _mitsuba(props)


# ------------------------------------------------------------------ device side: vs Mitsuba

@pytest.mark.parametrize("name", list(SETS))
def test_eval_and_pdf_match_mitsuba(name):
    """f·cos (per channel) and pdf at ~750 pairs, to 1e-4 relative (plus 1e-6 of the largest
    value, and `conditioning`, which is < 1e-4 for all but a few pairs of each set)."""
    props = SETS[name]
    wi, wo = _direction_pairs(props)
    f, p = EVAL_PDF(_row(props), wi, wo)
    f_ref, p_ref = _mitsuba_eval_pdf(_mitsuba(props), wi, wo)
    n = wi.shape[1]
    assert (p_ref > 0).sum() > n // 3 and (f_ref > 0).any(axis=0).sum() > n // 6
    rtol = 1e-4 + conditioning(props, wi, wo)
    assert (rtol > 2e-4).mean() < 0.02
    bad_f, bad_p = _bad(f, f_ref, rtol), _bad(p, p_ref, rtol)
    assert bad_f.size == 0, (wi[:, bad_f[0]], wo[:, bad_f[0]], f[:, bad_f[0]], f_ref[:, bad_f[0]])
    assert bad_p.size == 0, (wi[:, bad_p[0]], wo[:, bad_p[0]], p[bad_p[0]], p_ref[bad_p[0]])


@pytest.mark.parametrize("name", list(SETS))
def test_samples_carry_mitsubas_eval_and_pdf(name):
    """Each valid sample's pdf is `eval_pdf`'s and Mitsuba's pdf at its direction, its weight
    f·cos / pdf with Mitsuba's f·cos; never a delta; invalid samples weigh 0."""
    props = SETS[name]
    n = 600
    rng = np.random.default_rng(3)
    wi = np.concatenate([_unit(rng.normal(size=(3, n - 3))),
                         np.stack([_polar(0), _polar(89.5), _polar(160)], 1)], 1)
    u = rng.random((3, n)).astype(np.float32)
    s = SAMPLE(_row(props), wi, u[0], u[1:])
    valid = s.pdf > 0
    assert valid.sum() > n // 3 and not s.delta.any()
    assert np.all(s.weight[:, ~valid] == 0)
    f, p = EVAL_PDF(_row(props), wi, s.wo)
    np.testing.assert_array_equal(s.pdf[valid], p[valid])
    np.testing.assert_allclose(s.weight[:, valid], f[:, valid] / p[valid], rtol=1e-6)
    wo = s.wo[:, valid]
    f_ref, p_ref = _mitsuba_eval_pdf(_mitsuba(props), wi[:, valid], wo)
    rtol = 1e-4 + conditioning(props, wi[:, valid], wo)
    assert _bad(s.pdf[valid], p_ref, rtol).size == 0
    assert _bad(s.weight[:, valid], f_ref / p_ref, 2 * rtol).size == 0


def _sample_batch(props, wi, n, seed):
    key1, key2 = jax.random.split(jax.random.PRNGKey(seed))
    wib = np.repeat(wi[:, None], n, 1)
    return SAMPLE(_row(props), wib, jax.random.uniform(key1, (n,)),
                  jax.random.uniform(key2, (2, n)))


def _pdf_at(props, wi):
    """The pdf for a fixed wi as a function of directions ``[3, K]``."""
    row = _row(props)
    return lambda dirs: EVAL_PDF(row, np.repeat(wi[:, None], dirs.shape[1], 1), dirs)[1]


CHI2 = [("metallic", 30.0, 0.0), ("glass", 40.0, 30.0), ("glass", 150.0, 30.0),
        ("clearcoat", 60.0, 30.0), ("sheen", 20.0, 30.0), ("anisotropic", 70.0, 50.0),
        ("anisotropic", 120.0, 50.0), ("everything", 80.0, 130.0)]


@pytest.mark.parametrize("name,theta,phi", CHI2)
def test_sampling_follows_pdf(name, theta, phi):
    """Chi-square of 100k sampled directions against `eval_pdf`'s pdf on a (θ, φ) grid (the
    rejected samples a category of their own), significance 1e-3; the pdf integrates to the
    accepted fraction."""
    wi = _polar(theta, phi)
    n = 100_000
    s = _sample_batch(SETS[name], wi, n, seed=int(theta))
    valid = s.pdf > 0
    pval, integral = sphere_fit_pvalue(_pdf_at(SETS[name], wi), s.wo, valid)
    frac = valid.mean()
    assert frac > 0.5
    assert abs(integral - frac) < 4 * np.sqrt(frac * (1 - frac) / n) + 2e-3, (integral, frac)
    assert pval > 1e-3, pval


def test_chi2_has_power():
    """Samples of roughness 0.5 judged against the pdf of roughness 0.6 fail."""
    wi = _polar(40.0)
    s = _sample_batch({"roughness": 0.5, "metallic": 1.0}, wi, 100_000, 5)
    pval, _ = sphere_fit_pvalue(_pdf_at({"roughness": 0.6, "metallic": 1.0}, wi), s.wo,
                                s.pdf > 0)
    assert pval < 1e-6


def _mitsuba_mean_weight(props, wi, n, seed):
    b, ctx, rng = _mitsuba(props), mi.BSDFContext(), np.random.default_rng(seed)
    u = rng.random((3, n))
    si = _si(wi)
    w = np.array([b.sample(ctx, si, u[0, i], mi.Point2f(u[1, i], u[2, i]))[1]
                  for i in range(n)]).T
    return w.mean(axis=1), w.std(axis=1) / np.sqrt(n)


MEAN_WEIGHT = [("defaults", 60.0), ("glass", 30.0), ("glass", 140.0), ("clearcoat", 75.0),
               ("sheen", 85.0), ("everything", 50.0), ("white_metal", 45.0)]


@pytest.mark.parametrize("name,theta", MEAN_WEIGHT)
def test_mean_weight_matches_mitsubas_sampler(name, theta):
    """E[weight] (the directional albedo) per channel equals Mitsuba 3's own estimate within
    4.5 standard errors of the difference (the model does not conserve energy: Burley's
    retro-reflection and sheen can exceed 1); a white metal's (F = 1, single-scattering
    GGX) is at most 1."""
    props = SETS.get(name, {"base_color": 1.0, "metallic": 1.0, "roughness": 0.7})
    wi = _polar(theta)
    n = 100_000
    w = _sample_batch(props, wi, n, seed=11).weight
    mean, se = w.mean(axis=1), w.std(axis=1) / np.sqrt(n)
    m_ref, se_ref = _mitsuba_mean_weight(props, wi, 20_000, 12)
    assert np.all(np.abs(mean - m_ref) < 4.5 * np.hypot(se, se_ref)), (mean, m_ref)
    if name == "white_metal":
        assert np.all(mean <= 1.0 + 4 * se) and np.all(mean > 0.5)


def test_outputs_finite_in_degenerate_configurations():
    """No NaN or Inf and no negative values for grazing, tangent, opposite (wi·wo = −1) and
    zero directions, with extreme uniforms, for every set (and η = 1 without transmission)."""
    dirs = [np.array(v, np.float32) for v in
            ([0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 1e-7], [0.6, 0.8, -1e-7], [0, 0, 0])]
    dirs += [_polar(t, p) for t in (0.001, 45, 89.999, 90, 90.001, 179.999) for p in (0, 77)]
    wi = np.stack([a for a in dirs for _ in dirs], 1)
    wo = np.stack([b for _ in dirs for b in dirs], 1)
    n = wi.shape[1]
    # every pair with each of 3 x 3 choices of u_lobe and u_dir, in one batch
    ends = (0.0, 0.5, 1.0 - 2.0 ** -24)
    u_lobe = np.repeat(np.array(ends, np.float32), 3 * n)
    u_dirs = [np.zeros((2, n)), np.full((2, n), ends[2]), np.random.default_rng(0).random((2, n))]
    u_dir = np.concatenate(u_dirs * 3, axis=1).astype(np.float32)
    for props in [*SETS.values(), {"eta": 1.0}, {"specular": 0.0, "metallic": 1.0}]:
        f, p = EVAL_PDF(_row(props), wi, wo)
        assert np.all(np.isfinite(f)) and np.all(np.isfinite(p))
        assert np.all(f >= 0) and np.all(p >= 0)
        s = SAMPLE(_row(props), np.tile(wi, 9), u_lobe, u_dir)
        for arr in s[:3]:
            assert np.all(np.isfinite(arr)), props
        assert np.all(s.pdf >= 0) and np.all(s.weight >= 0)
