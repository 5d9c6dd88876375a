"""Numerical hard cases: inputs at the edges of float32 and of the algorithm's ranges.

Every render here must leave nothing non-finite — in the image, in any float array of the
SD-tree, in θ — and reject no sample or record as non-finite; where the value is known
(a closed form, Mitsuba 3, the same scene at another scale) it must also be right, within
bounds from the estimators' own variance (`estimates`). Each compiled configuration is
rendered once per run (module-scoped fixtures share the renders); the `slow` tests render
the same cases larger.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxppg
from estimates import agreement, block_means, bonferroni_z, load, render_with_variance, z_scores
from jaxppg import vecmath
from jaxppg.accel import build_bvh, intersect
from jaxppg.guiding import alpha, directions, mixture, parameters, refine, sdtree, splat
from jaxppg.guiding.integrator import render_ppg
from jaxppg.render import bsdf, film as film_ops
from jaxppg.render.geometry import surface_at
from jaxppg.render.scene import Triangles
from test_bsdf import (ALL_SPECS, DELTA, EVAL_PDF, GGX, SAMPLE, _mitsuba, _si, _table, mi,
                       reflection_mismatch)
from test_bvh import reference as float64_hits
from test_render_closed_form import PLANE, camera_floor_points, rectangle_form_factor
from test_sdtree import TEST_CONFIG, install

SCENES = jaxppg.api.BUNDLED_SCENES


# ---------------------------------------------------------------- renders and their checks

def float_arrays(tree):
    """Every floating-point array of a pytree (the SD-tree, its payload included)."""
    return [np.asarray(a) for a in jax.tree.leaves(tree) if jnp.issubdtype(a.dtype, jnp.floating)]


def assert_clean(result):
    """A guided render: finite image, variance, SD-tree and θ (inside its clamp), and no
    sample or record rejected as non-finite."""
    assert np.all(np.isfinite(result.image)) and np.all(np.isfinite(result.variance))
    for a in float_arrays(result.tree):
        assert np.all(np.isfinite(a)), a.shape
    theta = np.asarray(result.tree.payload.theta)
    assert np.all(np.abs(theta) <= alpha.THETA_LIMIT)
    assert result.stats["rejected_samples"] == 0 and result.stats["rejected_records"] == 0


def guided(scene, spp, nee, seed, preset="improved", tree_config=None, **params):
    """`render_ppg` with a preset and reference-named overrides, checked by `assert_clean`."""
    result = render_ppg(scene, parameters.resolve(preset, {}, params), spp=spp, nee=nee, seed=seed,
                        tree_config=tree_config)
    assert_clean(result)
    return result


def unbiased_path(scene, spp, nee, seed):
    """`estimates.render_with_variance`, checked for non-finite output and rejections."""
    image, var, stats = render_with_variance(scene, spp, nee=nee, seed=seed)
    assert np.all(np.isfinite(image)) and stats["rejected_samples"] == 0
    return image, var


def assert_closed_form(image, var, expected, block=4, detectable=None):
    """Luminance blocks (``block``², Bonferroni) and the image mean against ``expected``
    ``[H, W]`` (per-pixel means over the footprints); with ``detectable``, the render has
    enough samples that a relative error of that size in the image mean is 5 standard
    errors."""
    lum, lum_var = image.mean(axis=2), var.mean(axis=2)
    if block:
        blocks, block_var = block_means(lum[..., None], lum_var[..., None], block)
        expected_blocks = block_means(expected[..., None], np.zeros_like(expected)[..., None], block)[0]
        z = z_scores(blocks, block_var, expected_blocks)
        assert np.max(np.abs(z)) < bonferroni_z(z.size), np.round(z[..., 0], 1)
    z_mean = z_scores(lum.mean(), lum_var.sum() / lum.size ** 2, expected.mean())
    assert abs(z_mean) < 5, (lum.mean(), expected.mean())
    if detectable:
        assert np.sqrt(lum_var.sum()) / lum.size < detectable * expected.mean() / 5


# ---------------------------------------------------------------- scenes at 10⁻³ and 10⁴

def scaled_cornell_box(scale):
    """The bundled Cornell box with every shape scaled by ``scale`` about the origin and the
    camera moved with it (a sensor's to_world may not scale): radiance is scale-free, so the
    image is the unscaled one's in expectation."""
    text = (SCENES / "cornell-box.xml").read_text()
    sensor, shapes = text.split('<lookat origin="0, 0, 3.9" target="0, 0, 0" up="0, 1, 0"/>')
    shapes = shapes.replace("</transform>", "", 1)
    return (sensor + f'<lookat origin="0, 0, {3.9 * scale!r}" target="0, 0, 0" up="0, 1, 0"/></transform>'
            + shapes.replace("</transform>", f'<scale value="{scale!r}"/></transform>'))


SCALES = (1.0, 1e-3, 1e4)
SCALE_SPP = 1024


@pytest.fixture(scope="module")
def scaled_renders(tmp_path_factory):
    """The Cornell box at each of `SCALES` (one compile: the same shapes), independent seeds."""
    folder = tmp_path_factory.mktemp("scaled")
    renders = {}
    for seed, scale in enumerate(SCALES):
        scene = load(scaled_cornell_box(scale), folder, name=f"box-{scale}.xml", res="16")
        renders[scale] = guided(scene, SCALE_SPP, "always", seed)
    return renders


@pytest.mark.slow
@pytest.mark.parametrize("scale", SCALES[1:])
def test_a_scaled_scene_renders_the_unscaled_image(scaled_renders, scale):
    """At 10⁻³ the ray offsets must shrink with the scene: Mitsuba's, (1 + max|p|) · 1500 ulps,
    are then 4 % of the box, so rays start on the far side of thinner gaps (the light hangs
    10⁻⁵ under the ceiling) and the image moves by 9 standard errors in a 4×4 block at
    1024 spp. At 10⁴ the offsets grow with |p| anyway; the SD-tree's cube scales with both."""
    ours, ref = scaled_renders[scale], scaled_renders[1.0]
    check = agreement(ours.image, ours.variance, ref.image, ref.variance, block=4)
    assert check.ok, str(check)
    assert check.se_relative < 0.08 / 5, str(check)
    np.testing.assert_allclose(np.asarray(ours.tree.cube_size), 2.01 * scale, rtol=1e-6)


# ---------------------------------------------------------------- a tiny light of huge radiance

TINY_HALF, TINY_LE, TINY_RHO, TINY_H = 0.05, 1e7, 0.8, 1.0
TINY_CAM, TINY_FOV = (0.0, 0.7, 1.4), 40.0


def tiny_light(tmp_path, res):
    """A 0.1 × 0.1 light of radiance 10⁷ a unit above a diffuse floor (0.01 sr seen from
    below; BSDF sampling finds it from 0.3 % of the floor's directions), and the floor's
    closed-form image ρ Le F per pixel (F the form factor to the light)."""
    scene = load(PLANE.format(fov=TINY_FOV, cam=", ".join(map(str, TINY_CAM)), res=res, rho=TINY_RHO,
                              sx=TINY_HALF, hz=TINY_HALF, h=TINY_H, le=TINY_LE), tmp_path)
    x, z = camera_floor_points(TINY_CAM, TINY_FOV, res, sub=16)
    expected = TINY_RHO * TINY_LE * rectangle_form_factor(x, z, TINY_HALF, TINY_HALF, TINY_H)
    return scene, expected.mean(axis=(1, 3))


@pytest.mark.slow
def test_tiny_light_of_huge_radiance_without_nee(tmp_path):
    """Samples of 8·10⁶, records of 10⁷ / p, D-tree sums and α's gradients of that size stay
    finite and the image is the closed form's (at 16² and 1024 spp only the image mean is
    testable: a far block sees the light a few times). Guided weights other than
    f cos / p_final, or a film that clipped the rare bright samples, would move the mean by
    more than the 30 % it can see; the slow test sees 5 %, block by block."""
    scene, expected = tiny_light(tmp_path, 16)
    result = guided(scene, 1024, "never", seed=1)
    assert_closed_form(result.image, result.variance, expected, block=None, detectable=0.3)


@pytest.mark.slow
def test_tiny_light_of_huge_radiance_without_nee_converges(tmp_path):
    scene, expected = tiny_light(tmp_path, 32)
    result = guided(scene, 8192, "never", seed=2)
    assert_closed_form(result.image, result.variance, expected, block=8, detectable=0.05)


# ---------------------------------------------------------------- light only through glass

GLASS_FURNACE = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="-1"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="45"/>
    <transform name="to_world"><lookat origin="2.2, 1.6, 2.6" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="{res}"/><integer name="height" value="{res}"/>
      <rfilter type="box"/></film>
  </sensor>
  <emitter type="constant"><rgb name="radiance" value="{le}"/></emitter>
  <bsdf type="dielectric" id="glass"><float name="int_ior" value="1.5"/></bsdf>
  <shape type="cube"><ref id="glass"/></shape>
  <shape type="cube">
    <transform name="to_world"><scale value="0.85"/></transform>
    <boolean name="flip_normals" value="true"/><ref id="glass"/>
  </shape>
  <shape type="cube">
    <transform name="to_world"><scale value="0.4"/>
      <rotate x="0.3" y="0.9" z="0.3162278" angle="35"/></transform>
    <bsdf type="diffuse"><float name="reflectance" value="1"/></bsdf>
  </shape>
</scene>"""
FURNACE_LE = (0.8, 1.0, 1.25)


@pytest.mark.slow
def test_light_only_through_glass_is_the_sky_in_a_white_furnace(tmp_path):
    """A white (albedo 1) box inside a closed glass shell under a uniform sky of radiance
    Le: nothing absorbs, so the radiance is Le everywhere, also what the camera sees of the
    box through the glass. NEE's shadow rays all end on the glass: every light path is a
    specular chain through the shell. A lobe weight not divided by the lobe's probability
    (F ρ for a reflection instead of ρ: the image mean 54 standard errors low), the same
    1 / η² on both sides of a transmission (a path into the cavity and out would carry 1.5⁻⁸
    instead of 1), or guided weights that are not f cos / p_final, move blocks far out of
    their bounds."""
    scene = load(GLASS_FURNACE.format(res=16, le=", ".join(map(str, FURNACE_LE))), tmp_path)
    result = guided(scene, 256, "always", seed=3)
    for c, le in enumerate(FURNACE_LE):
        expected = np.full(result.image.shape[:2], le)
        assert_closed_form(result.image[..., c:c + 1], result.variance[..., c:c + 1], expected,
                           detectable=0.02)


@pytest.mark.slow
@pytest.mark.parametrize("preset,nee", [("paper", "never"), ("improved", "kickstart")])
def test_light_only_through_glass_converges(tmp_path, preset, nee):
    scene = load(GLASS_FURNACE.format(res=32, le=", ".join(map(str, FURNACE_LE))), tmp_path)
    result = guided(scene, 1024, nee, seed=4, preset=preset)
    for c, le in enumerate(FURNACE_LE):
        expected = np.full(result.image.shape[:2], le)
        assert_closed_form(result.image[..., c:c + 1], result.variance[..., c:c + 1], expected,
                           block=8, detectable=0.005)


# ---------------------------------------------------------------- sliver and coincident triangles

DISK = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="2"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="{fov}"/>
    <transform name="to_world"><lookat origin="{cam}" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="{res}"/><integer name="height" value="{res}"/>
      <rfilter type="box"/></film>
  </sensor>
  {floors}
  <shape type="rectangle">
    <transform name="to_world"><scale x="{half}" y="{half}" z="1"/><rotate x="1" angle="90"/>
      <translate y="{h}"/></transform>
    <emitter type="area"><rgb name="radiance" value="{le}, {le}, {le}"/></emitter>
  </shape>
</scene>"""
FLOOR = """<shape type="obj"><string name="filename" value="{file}"/>
    <boolean name="face_normals" value="true"/>
    <bsdf type="{kind}">{inner}</bsdf></shape>"""
DISK_RADIUS, DISK_RHO, DISK_LE, DISK_HALF, DISK_H = 0.6, 0.8, 4.0, 0.3, 1.0


def write_fan(path, angles, apex=(0.0, 0.0), up=True):
    """An OBJ fan in the plane y = 0 from ``apex`` (x, z) to the points of the circle of radius
    `DISK_RADIUS` at ``angles`` (increasing), facing +y (or -y)."""
    rim = np.stack([DISK_RADIUS * np.cos(angles), np.zeros_like(angles), DISK_RADIUS * np.sin(angles)], 1)
    lines = [f"v {float(apex[0])!r} 0 {float(apex[1])!r}"]
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in rim.tolist()]
    k = len(angles)
    for j in range(k):
        a, b = 2 + j, 2 + (j + 1) % k
        lines.append(f"f 1 {b} {a}" if up else f"f 1 {a} {b}")
    path.write_text("\n".join(lines) + "\n")
    return path.name


def inside_polygon(x, z, angles):
    """Whether points (x, z) lie inside the convex polygon of the circle points at ``angles``:
    within the chord of the edge whose angular span holds them."""
    phi = np.mod(np.arctan2(z, x), 2 * np.pi)
    ends = np.append(angles, angles[0] + 2 * np.pi)
    j = np.clip(np.searchsorted(ends, phi, side="right") - 1, 0, len(angles) - 1)
    mid, half = (ends[j] + ends[j + 1]) / 2, (ends[j + 1] - ends[j]) / 2
    return np.hypot(x, z) * np.cos(phi - mid) <= DISK_RADIUS * np.cos(half)


DISK_CAM, DISK_FOV = (0.0, 0.7, 1.4), 40.0
RIM = 2 * np.pi * np.arange(48) / 48


def sliver_angles():
    """`RIM` with extra rim points 10⁻⁶ … 10⁻³ rad after each: slivers of aspect ratio up to
    10⁶ (0.6 long, 6·10⁻⁷ wide: ten float32 ulps at 0.6) between 48 ordinary wedges."""
    extra = RIM[:, None] + np.array([1e-6, 1e-5, 1e-4, 1e-3])[None, :]
    return np.sort(np.concatenate([RIM, extra.ravel()]))


def disk_scene(folder, floors, res):
    """The disk floors under the light and the closed-form image: ρ Le F inside the
    polygon of `RIM` (the slivers' extra rim points change its area by < 10⁻⁹), 0 outside."""
    text = DISK.format(fov=DISK_FOV, cam=", ".join(map(str, DISK_CAM)), res=res, floors="\n".join(floors),
                       half=DISK_HALF, h=DISK_H, le=DISK_LE)
    scene = load(text, folder, name="disk.xml")
    x, z = camera_floor_points(DISK_CAM, DISK_FOV, res, sub=32)
    lit = DISK_RHO * DISK_LE * rectangle_form_factor(x, z, DISK_HALF, DISK_HALF, DISK_H)
    return scene, np.where(inside_polygon(x, z, RIM), lit, 0.0).mean(axis=(1, 3))


def disk_floors(folder):
    """Two disks in the same place, triangulated differently so that their edges cross: a
    fan of `sliver_angles` from the centre facing up (one-sided diffuse), and an ordinary
    fan of `RIM` from an off-centre point facing down (two-sided diffuse of the same
    albedo). Whichever a ray finds first, it is the same floor."""
    return [FLOOR.format(file=write_fan(folder / "slivers.obj", sliver_angles()), kind="diffuse",
                         inner=f'<float name="reflectance" value="{DISK_RHO}"/>'),
            FLOOR.format(file=write_fan(folder / "twin.obj", RIM, apex=(0.17, -0.11), up=False),
                         kind="twosided",
                         inner=f'<bsdf type="diffuse"><float name="reflectance" value="{DISK_RHO}"/></bsdf>')]


@pytest.mark.slow
def test_coincident_sliver_floors_render_the_closed_form(tmp_path):
    """Path tracing with NEE on the two coincident disks of `disk_floors`: a ray through the
    slivers' shared edges that found no triangle would see black below (the disk darker by
    the share of such rays); a ray leaving one disk that hit its twin at t ≈ 0 from behind
    (one-sided: black) would darken the disk to 0 where it happens; an edge test stretched
    along a sliver would light pixels outside the disk."""
    scene, expected = disk_scene(tmp_path, disk_floors(tmp_path), 16)
    image, var = unbiased_path(scene, 256, "always", seed=5)
    assert_closed_form(image, var, expected, detectable=0.03)


@pytest.mark.slow
def test_coincident_sliver_floors_guided(tmp_path):
    scene, expected = disk_scene(tmp_path, disk_floors(tmp_path), 32)
    result = guided(scene, 1024, "never", seed=6)
    assert_closed_form(result.image, result.variance, expected, detectable=0.02)


def sliver_fan_triangles(wedges):
    """``(p0, p1, p2) [T, 3]`` float32 of a fan of ``wedges`` slivers about the origin in the
    plane y = 0, radius 10 (aspect ratio about ``wedges``), facing +y."""
    angles = 2 * np.pi * np.arange(wedges) / wedges
    rim = np.stack([10 * np.cos(angles), np.zeros(wedges), 10 * np.sin(angles)], 1)
    return [a.astype(np.float32) for a in (np.zeros_like(rim), np.roll(rim, -1, axis=0), rim)]


def test_hits_on_slivers_are_where_the_ray_meets_the_plane():
    """Hit points of rays on a fan of 4096 slivers (aspect ratio 650) within float32
    rounding of the exact ray–plane intersection (float64). Interpolating barycentrics of
    which the apex's is formed as 1 − b1 − b2 places them anywhere along the sliver: up to
    2·10⁻⁴ away at this aspect ratio, over ten times the bound."""
    tris = sliver_fan_triangles(4096)
    accel, order = build_bvh(*tris)
    p0, p1, p2 = (np.asarray(t, np.float64)[order].T for t in tris)
    up = np.broadcast_to(np.array([[0.0], [1.0], [0.0]]), p0.shape)
    soa = lambda a: jnp.asarray(a, jnp.float32)
    rows = Triangles(p0=soa(p0), e1=soa(p1 - p0), e2=soa(p2 - p0), ng=soa(up), n0=soa(up), n1=soa(up),
                     n2=soa(up), material=jnp.zeros(p0.shape[1], jnp.int32),
                     radiance=soa(np.zeros_like(p0)), flat=jnp.asarray(True), uv=None)
    rng = np.random.default_rng(0)
    n = 20000
    target = np.stack([rng.uniform(-3, 3, n), np.zeros(n), rng.uniform(-3, 3, n)])
    o = np.broadcast_to(np.array([[0.3], [0.7], [1.4]]), (3, n))
    o32, d32 = soa(o), soa((target - o) / np.linalg.norm(target - o, axis=0))
    hit = intersect(accel, o32, d32, jnp.full(n, jnp.inf))
    assert np.all(np.asarray(hit.prim) >= 0)
    p = np.asarray(surface_at(rows, hit).p, np.float64)
    o64, d64 = np.asarray(o32, np.float64), np.asarray(d32, np.float64)
    exact = o64 + d64 * (-o64[1] / d64[1])
    # float32 rounding of |o| + t|d| and of the vertices (|p| ≤ 10), with a margin of 16
    bound = 16 * 2.0 ** -24 * (np.abs(o64).max(axis=0) + np.linalg.norm(exact - o64, axis=0) + 10)
    assert np.all(np.linalg.norm(p - exact, axis=0) < bound)


@pytest.mark.parametrize("width", [1e-1, 1e-5, 1e-6])
def test_a_needle_is_hit_only_where_it_is(width):
    """A needle triangle from the origin to x = 1 of ``width`` at its far end, with a floor
    below that gives the scene a size of 10: rays straight down along its axis hit it
    exactly where the float64 test does. An edge tolerance scaled by the triangle's steepest
    barycentric (1 / width) instead of by each edge's own stretches the far end by the
    aspect ratio: at width 10⁻⁵ to x = 6 and beyond."""
    p0 = np.array([[0, 0, 0], [-10, -5, -10], [-10, -5, -10]], np.float32)
    p1 = np.array([[1, 0, width / 2], [10, -5, 10], [10, -5, -10]], np.float32)
    p2 = np.array([[1, 0, -width / 2], [-10, -5, 10], [10, -5, 10]], np.float32)
    accel, order = build_bvh(p0, p1, p2)
    x = np.concatenate([np.linspace(0.01, 0.99, 50), np.linspace(1.001, 8, 50)]).astype(np.float32)
    # within half the needle's half-width at x (its continuation past x = 1)
    z = (width / 4 * np.minimum(x, 1) * np.sin(np.arange(x.size))).astype(np.float32)
    o = np.stack([x, np.ones_like(x), z])
    d = np.tile(np.array([[0.0], [-1.0], [0.0]], np.float32), (1, x.size))
    hit = intersect(accel, jnp.asarray(o), jnp.asarray(d), jnp.full(x.size, jnp.inf))
    t_ref = float64_hits(p0[:1], p1[:1], p2[:1], o, d, np.full(x.size, np.inf))[0][:, 0]
    np.testing.assert_array_equal(order[np.asarray(hit.prim)] == 0, np.isfinite(t_ref))
    assert np.isfinite(t_ref).sum() == 50


# ---------------------------------------------------------------- BSDFs at grazing angles, α = 10⁻⁴

GRAZING_COSINES = (1.0, 0.5, 1e-3, 1e-7, 0.0, -1e-7, -1e-3, -0.5, -1.0)
AZIMUTHS = (0.3, 0.3 + np.pi, 2.0)      # the second is the first's mirror azimuth
HARD_SPECS = ALL_SPECS + [("twosided_roughconductor_1e-4", "twosided", {},
                           ("roughconductor", {**GGX, "alpha": 1e-4}))]
# the default run takes one parameter set per kind and distribution of the later BSDFs; the
# others run with -m slow
_SLOW_HARD = {"roughconductor_beckmann_0.01", "roughconductor_beckmann_0.05",
              "roughconductor_beckmann_0.8", "roughdielectric_beckmann_0.02",
              "roughdielectric_beckmann_0.8", "plastic_rgb_nonlinear", "plastic_inverted",
              "roughplastic_0.05", "roughplastic_0.8", "roughplastic_beckmann_inverted",
              "conductor_Au", "roughconductor_Cu", "thindielectric_inverted"}
HARD_PARAMS = [pytest.param(s, id=s[0], marks=pytest.mark.slow) if s[0] in _SLOW_HARD
               else pytest.param(s, id=s[0]) for s in HARD_SPECS]


def direction(cos, phi):
    sin = np.sqrt(max(1.0 - cos * cos, 0.0))
    return np.array([sin * np.cos(phi), sin * np.sin(phi), cos], np.float32)


GRAZING = np.stack([direction(c, p) for c in GRAZING_COSINES for p in AZIMUTHS], 1)   # [3, 27]


def mitsuba_eval_pdf(b, wi, wo):
    """Mitsuba 3's ``(f cos [3, N], pdf [N])`` of BSDF ``b`` at the pairs ``(wi, wo) [3, N]``."""
    ctx = mi.BSDFContext()
    f = np.array([b.eval(ctx, _si(a), mi.Vector3f(*c)) for a, c in zip(wi.T, wo.T)], np.float64).T
    p = np.array([b.pdf(ctx, _si(a), mi.Vector3f(*c)) for a, c in zip(wi.T, wo.T)], np.float64)
    return f.reshape(3, -1), p


def half_vector_resolution(spec, wi, wo):
    """``[N]``: δ / α, how far float32 inputs leave a GGX value undetermined (0 without GGX).

    The half vector m ∝ wi + η wo (η the IOR ratio across the interface for a transmission,
    else 1) turns by up to δ = √3 u (1 + η) / |wi + η wo| radians when each component of wi
    and wo moves by its rounding, half an ulp (u = 2⁻²⁴), and |d ln D / dθm| ≤ 2 / α: the
    value at the float32 pair is settled to a relative 4 δ / α at most (a grazing mirror
    pair of α = 10⁻⁴ has |wi + wo| ~ 10⁻⁴, δ ~ 10⁻³: not at all, and two implementations,
    or a sample's density for the normal it drew and the density of the rounded direction
    it returns, differ by factors there)."""
    _, kind, props, nested = spec
    props = nested[1] if kind == "twosided" else props
    if "alpha" not in props:
        return np.zeros(wi.shape[1])
    w64i, w64o = wi.astype(np.float64), wo.astype(np.float64)
    eta = 1.0
    if kind == "roughdielectric":
        ior = bsdf.make_material(kind, props, []).eta
        eta = np.where(w64i[2] * w64o[2] > 0, 1.0, np.where(w64i[2] > 0, ior, 1 / ior))
    length = np.maximum(np.linalg.norm(w64i + eta * w64o, axis=0), 1e-300)
    return np.sqrt(3) * 2.0 ** -24 * (1 + eta) / length / props["alpha"]


def assert_close(ours, ref, what, rtol=2e-4):
    """``|ours − ref| ≤ rtol · max(|ours|, |ref|) + 10⁻⁷`` element-wise (``rtol`` may be per
    pair)."""
    ours = np.asarray(ours, np.float64)
    bad = np.abs(ours - ref) > rtol * np.maximum(np.abs(ours), np.abs(ref)) + 1e-7
    if bad.ndim > 1:
        bad = bad.any(axis=0)
    assert not np.any(bad), (what, np.flatnonzero(bad)[:5], ours[..., bad][..., :3], ref[..., bad][..., :3])


def mitsuba_samples(b, wi, per):
    """Mitsuba 3's sampled directions ``[3, N]`` and their validity, ``per`` for each ``wi``."""
    rng = np.random.default_rng(7)
    ctx = mi.BSDFContext()
    wis, wos, ok = [], [], []
    for w in wi.T:
        for u in rng.random((per, 3)):
            s, weight = b.sample(ctx, _si(w), float(u[0]), mi.Point2f(float(u[1]), float(u[2])))
            wis.append(w)
            wos.append(np.array(s.wo, np.float32))
            ok.append(np.any(np.array(weight) > 0))
    return np.stack(wis, 1), np.stack(wos, 1), np.array(ok)


def ours_eval_pdf(mats, wi, wo):
    """jaxppg's ``(f cos, pdf)`` of table ``mats``'s material 0, in float64."""
    return tuple(np.asarray(x, np.float64) for x in EVAL_PDF(
        mats, jnp.zeros(wi.shape[1], jnp.int32), jnp.asarray(wi), jnp.asarray(wo)))


@pytest.mark.parametrize("spec", HARD_PARAMS)
def test_grazing_and_near_specular_eval_pdf_match_mitsuba(spec):
    """f cos and pdf for directions at cos θ = ±1, ±0.5, ±10⁻³, ±10⁻⁷ and exactly 0 (every
    pair), and at Mitsuba's own sampled directions from each (for α = 10⁻⁴: the specular
    peaks, D up to 10⁸), against Mitsuba 3's eval and pdf within 2·10⁻⁴, the pdf widened by
    `test_bsdf.reflection_mismatch`, both by what float32 inputs settle
    (`half_vector_resolution`; unsettled pairs need only be finite). A one-sided BSDF that
    took cos θ = 0 or −10⁻⁷ for its front, a dielectric that took −10⁻⁷ for the outside, or
    an unguarded 1 / cos θi (inf at cos θi = 0) would differ by far more."""
    b = _mitsuba(spec)
    wi = np.repeat(GRAZING, GRAZING.shape[1], axis=1)
    wo = np.tile(GRAZING, (1, GRAZING.shape[1]))
    s_wi, s_wo, valid = mitsuba_samples(b, GRAZING, per=8)
    wi, wo = np.concatenate([wi, s_wi[:, valid]], 1), np.concatenate([wo, s_wo[:, valid]], 1)
    f, p = ours_eval_pdf(_table(spec), wi, wo)
    assert np.all(np.isfinite(f)) and np.all(np.isfinite(p)) and np.all(f >= 0) and np.all(p >= 0)
    resolution = half_vector_resolution(spec, wi, wo)
    keep = resolution < 0.25
    assert keep.mean() > 0.75
    wi, wo, f, p, rtol = wi[:, keep], wo[:, keep], f[:, keep], p[keep], 2e-4 + 4 * resolution[keep]
    f_ref, p_ref = mitsuba_eval_pdf(b, wi, wo)
    assert_close(f, f_ref, "f cos", rtol=rtol)
    assert_close(p, p_ref, "pdf", rtol=rtol + 2 * reflection_mismatch(wi, wo))
    if spec[0] in DELTA:
        assert not np.any(f_ref) and not np.any(p_ref)


@pytest.mark.parametrize("spec", HARD_PARAMS)
def test_sampling_at_grazing_angles(spec):
    """From wi at grazing and exactly tangent cosines: every output finite, weights ≥ 0;
    a delta lobe draws what Mitsuba 3 draws with the same uniforms (direction, weight and
    probability: at cos θ = 0 a smooth dielectric reflects tangentially, F = 1); a smooth
    draw reports the pdf and the weight f cos / pdf that `eval_pdf` gives at its direction
    (within what float32 settles, `half_vector_resolution`)."""
    per = 64
    wi = np.repeat(GRAZING, per, axis=1)
    n = wi.shape[1]
    u = np.random.default_rng(8).random((3, n)).astype(np.float32)
    mats, mid = _table(spec), jnp.zeros(n, jnp.int32)
    s = SAMPLE(mats, mid, jnp.asarray(wi), jnp.asarray(u[0]), jnp.asarray(u[1:]))
    wo, weight, pdf = (np.asarray(x, np.float64) for x in s[:3])
    assert all(np.all(np.isfinite(x)) for x in (wo, weight, pdf))
    assert np.all(weight >= 0) and np.all(pdf >= 0)
    if spec[0] in DELTA:
        b, ctx = _mitsuba(spec), mi.BSDFContext()
        ref = [b.sample(ctx, _si(wi[:, i]), float(u[0, i]), mi.Point2f(float(u[1, i]), float(u[2, i])))
               for i in range(n)]
        w_ref = np.array([r[1] for r in ref], np.float64).T
        valid = np.any(w_ref > 0, axis=0)
        np.testing.assert_array_equal(np.any(weight > 0, axis=0), valid)
        np.testing.assert_allclose(wo[:, valid], np.array([r[0].wo for r in ref]).T[:, valid], atol=2e-6)
        np.testing.assert_allclose(weight, w_ref, rtol=2e-5, atol=1e-7)
        np.testing.assert_allclose(pdf[valid], np.array([r[0].pdf for r in ref])[valid], rtol=2e-5)
        return
    # a smooth plastic's specular draws are delta samples (checked against Mitsuba in
    # tests/test_bsdf.py); the rest must match `eval_pdf`
    smooth = ~np.asarray(s.delta)
    ok = (pdf > 0) & smooth
    assert np.all(weight[:, ~ok & smooth] == 0) and ok.sum() > 0.3 * smooth.sum() > 0
    wo32 = np.asarray(s.wo)
    resolution = half_vector_resolution(spec, wi, wo32)
    keep = ok & (resolution < 0.25)
    assert keep.sum() > 0.5 * ok.sum()
    wi, wo32, rtol = wi[:, keep], wo32[:, keep], 2e-4 + 4 * resolution[keep]
    f, p = ours_eval_pdf(mats, wi, wo32)
    assert_close(pdf[keep], p, "sampled pdf", rtol=rtol + 2 * reflection_mismatch(wi, wo32))
    # the weight f cos / pdf: D cancels in it, G1(wo) and the Fresnel term remain
    assert_close(weight[:, keep], f / np.where(p > 0, p, 1.0), "weight", rtol=1e-3)


# ---------------------------------------------------------------- α at its clamps

@pytest.mark.parametrize("side", [1, -1])
def test_theta_at_its_clamp(side):
    """θ starts at the clamp ±20 in two leaves, α = sigmoid(±20) (1 − α or α = 2·10⁻⁹), and
    100 Adam steps of records with F / q = 10⁹ (a tiny light of huge radiance) and one
    density zero follow. Leaf 0's records push outwards (p_bsdf = 1, p_guide = 0 at +20):
    θ must stay exactly at the clamp. Leaf 1's push inwards: the KL gradient there is
    (F/q) α ≈ 10⁹ (float64 closed form, docs/algorithm.md §7.4), so Adam moves θ inwards
    by its rate 0.01 per step and its first moment holds that gradient; forming the smaller
    of α and 1 − α by a subtraction from 1 (0 in float32 at |θ| = 20) would leave only the
    L2 term 0.01 θ = ±0.2 in it. Everything stays finite."""
    steps = 100
    n = 2 * steps
    pushes_out = np.arange(2 * n) < n                 # leaf 0, then leaf 1
    p_bsdf = np.where(pushes_out == (side > 0), 1.0, 0.0)
    records = alpha.SelectionSamples(jnp.asarray(np.repeat([0, 1], n), jnp.int32), jnp.ones(2 * n),
                                     jnp.full(2 * n, 1e9), jnp.ones(2 * n), jnp.asarray(p_bsdf, jnp.float32),
                                     jnp.asarray(1.0 - p_bsdf, jnp.float32))
    start = alpha.new_leaf_state(4)
    start = start._replace(theta=start.theta.at[:2].set(side * alpha.THETA_LIMIT))
    state = jax.jit(alpha.train, static_argnames="loss")(start, records, loss="kl")
    assert all(np.all(np.isfinite(a)) for a in float_arrays(state))
    theta = np.asarray(state.theta, np.float64)
    assert theta[0] == side * alpha.THETA_LIMIT
    np.testing.assert_allclose(theta[1], side * (alpha.THETA_LIMIT - alpha.LEARNING_RATE * steps), rtol=1e-4)
    np.testing.assert_array_equal(np.asarray(state.adam[0].count)[:2], [steps, steps])
    a = 1 / (1 + np.exp(-theta[1]))
    gradient = 1e9 * (a if side > 0 else 1 - a) * side + alpha.L2_WEIGHT * theta[1]
    np.testing.assert_allclose(float(state.adam[0].mu[1]), gradient * (1 - 0.9 ** steps), rtol=1e-3)


# ---------------------------------------------------------------- p_guide = 0 < p_bsdf and the reverse

TILT = np.radians(60.0)       # the surface normal's angle from +z


def hemisphere_guide(selection):
    """A one-leaf guide whose sampling D-tree is uniform over the directions with ω_z ≥ 0
    (the root's quadrants u ≥ ½: p_guide = 1 / 2π there, 0 below), BSDF selection
    probability ``selection``."""
    tree = sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG)
    tree = install(tree, [(np.array([[-1, -1, -1, -1]]), np.array([[0.0, 1.0, 0.0, 1.0]]), np.array([1]))])
    return mixture.make_guide(tree, jnp.full(tree.s_child.shape, selection, jnp.float32),
                              jnp.asarray(True), jnp.asarray(False))


@jax.jit
def _mixture_draws(guide, u):
    """Directions at a white-ish diffuse vertex (ρ = 0.7) whose normal is tilted `TILT` from +z,
    wi along the normal, drawn by `mixture.sample` with uniforms ``u [6, N]``."""
    n = u.shape[1]
    normal = jnp.broadcast_to(jnp.array([[np.sin(TILT)], [0.0], [np.cos(TILT)]], jnp.float32), (3, n))
    frame = (*vecmath.orthonormal_basis(normal), normal)
    mats = bsdf.pack_materials([bsdf.make_material("diffuse", {"reflectance": 0.7}, [])])
    g = bsdf.gather(mats, jnp.zeros(n, jnp.int32))
    wi = jnp.broadcast_to(jnp.array([[0.0], [0.0], [1.0]]), (3, n))
    return mixture.sample(guide, g, jnp.zeros(n, jnp.int32), frame, wi, u[0], u[1], u[2:4], u[4:6]), normal


@pytest.mark.parametrize("selection", [0.0, float(jax.nn.sigmoid(-20.0)), 0.5, float(jax.nn.sigmoid(20.0))],
                         ids=["guide-only", "theta=-20", "half", "theta=+20"])
def test_mixture_where_one_density_is_zero(selection):
    """The guide covers ω_z ≥ 0, the BSDF the hemisphere about a normal 60° from +z: the
    guide is 0 where the BSDF is not (ω_z < 0 above the surface) and the reverse (ω_z > 0
    below it). Every weight is finite and equals f cos / p_final, a guide draw below the
    surface weighs 0, and E[weight] = ρ whenever α > 0 covers what the guide misses. With
    α = 0 the mixture misses exactly that part, and E[weight] = ρ (1 + cos 60°) / 2, the
    sky view factor of the tilted surface: a weight of f cos / p_guide instead of
    f cos / p_final would give 2ρ there. At α = sigmoid(−20) = 2·10⁻⁹ the missing part is
    drawn once in 10⁹ samples (with a weight of 10⁹): in 2¹⁶ samples the mean is that of
    α = 0."""
    n = 1 << 16
    u = jnp.asarray(np.random.default_rng(9).random((6, n)), jnp.float32)
    vs, normal = _mixture_draws(hemisphere_guide(selection), u)
    weight, pdf, f_cos = (np.asarray(x, np.float64) for x in (vs.weight, vs.pdf, vs.f_cos))
    assert all(np.all(np.isfinite(x)) for x in (weight, pdf, f_cos, np.asarray(vs.direction)))
    assert np.all(weight >= 0) and np.all(pdf >= 0)
    drawn = pdf > 0
    np.testing.assert_allclose(weight[:, drawn], f_cos[:, drawn] / pdf[drawn], rtol=1e-6)
    below = np.sum(np.asarray(vs.direction) * np.asarray(normal), axis=0) < 0
    assert np.all(weight[:, below] == 0)
    rho = 0.7
    expected = rho if 1e-6 < selection else rho * (1 + np.cos(TILT)) / 2
    w = weight[0]
    z = z_scores(w.mean(), w.var() / n, expected)
    assert abs(z) < 5, (w.mean(), expected)
    assert w.std() / np.sqrt(n) < 0.05 * expected / 5      # able to see a 5 % error


# ---------------------------------------------------------------- float32 film over 10⁴ spp

FILM_SPP, FILM_PIXELS = 10_000, 16        # samples and pixels of each population
FILM_KINDS = ("typical", "fireflies", "huge", "tiny", "nearly constant")


def film_samples(kind, seed=10):
    """``[FILM_SPP, FILM_PIXELS]`` float32 samples of a pixel population."""
    rng = np.random.default_rng(seed)
    shape = (FILM_SPP, FILM_PIXELS)
    if kind == "typical":          # exponential: σ = μ
        x = rng.exponential(1.0, shape)
    elif kind == "fireflies":      # 10⁻³ of the samples 10⁴ times the rest
        x = np.where(rng.random(shape) < 1e-3, 1e4, rng.random(shape))
    elif kind == "huge":
        x = 1e9 * rng.gamma(2.0, 1.0, shape)
    elif kind == "tiny":
        x = 1e-9 * rng.gamma(2.0, 1.0, shape)
    else:                          # σ / μ = 10⁻³: a directly seen light, a furnace
        x = 0.7 + 7e-4 * rng.normal(size=shape)
    return x.astype(np.float32)


# the drivers' samples per pixel and call: one pass at a time; at 16² and 10⁴ spp, 1000
PER_CALL = [1, 1000]


@pytest.fixture(scope="module", params=PER_CALL, ids=[f"per_call={m}" for m in PER_CALL])
def film_errors(request):
    """For each of `FILM_KINDS`: the float32 film's mean and sample variance of its samples,
    fed ``per_call`` samples per pixel at a time, against the float64 ones of the same
    samples, in units of their own standard errors (per pixel: σ / √n for the mean,
    s² √(2 / (n − 1)) for the variance). One film holds all the populations."""
    per_call = request.param
    x = np.concatenate([film_samples(kind) for kind in FILM_KINDS], axis=1)
    accumulate = jax.jit(film_ops.accumulate)
    film = film_ops.empty_film(x.shape[1])
    for k in range(0, FILM_SPP, per_call):
        chunk = np.broadcast_to(x[k:k + per_call][None], (3, per_call, x.shape[1]))
        film = accumulate(film, jnp.asarray(chunk.reshape(3, -1)))
    assert np.all(np.asarray(film.samples) == FILM_SPP)
    mean, var = (np.asarray(f(film), np.float64)[0] for f in (film_ops.mean, film_ops.sample_variance))
    x64 = x.astype(np.float64)
    mean64, var64 = x64.mean(axis=0), x64.var(axis=0, ddof=1)
    err_mean = np.abs(mean - mean64) / np.sqrt(var64 / FILM_SPP)
    err_var = np.abs(var - var64) / (var64 * np.sqrt(2 / (FILM_SPP - 1)))
    per_kind = lambda e: e.reshape(len(FILM_KINDS), FILM_PIXELS).max(axis=1)
    return dict(zip(FILM_KINDS, zip(per_kind(err_mean), per_kind(err_var))))


@pytest.mark.parametrize("kind", FILM_KINDS[:-1])
def test_float32_film_over_ten_thousand_samples(film_errors, kind):
    """10⁴ float32 samples per pixel: the mean and the sample variance the film
    gives are within 1 % of their own statistical errors of the float64 values of the same
    samples (measured: below 0.1 %), at any scale and with fireflies; a film that lost the
    low bits of its running sums (float16, or adding 10⁴ ones to 2²⁴) would be off by several."""
    err_mean, err_var = film_errors[kind]
    assert err_mean < 0.01 and err_var < 0.01, (err_mean, err_var)


def test_float32_film_variance_of_a_nearly_constant_pixel(film_errors):
    """A pixel whose samples barely vary (σ / μ = 10⁻³): its mean, and its sample variance,
    within 10 % of its statistical error of the float64 value, as the inverse-variance
    weights (docs/algorithm.md §9.3) read it. Σx² − (Σx)²/n in float32 cancels here: it gave
    8.9 times the variance with one sample per call and 31 % off with 1000 (557 and 22 of
    the variance's statistical errors)."""
    err_mean, err_var = film_errors["nearly constant"]
    assert err_mean < 0.5
    assert err_var < 0.1, err_var


# ---------------------------------------------------------------- empty D-tree leaves, full capacity

def test_full_tree_with_empty_leaves():
    """An SD-tree filled to its capacities (63 spatial nodes: 32 leaves, and a D-tree pool
    that cuts the rebuild at depth 5), then recorded into: a quarter of the leaves get
    nothing (weight 0), a quarter records of zero radiance (weight, no energy), a quarter
    one direction only (every other quadrant empty), a quarter a spread of directions. After
    the build every float is finite, the first two kinds are uniform (1 / 4π), and every
    draw of any leaf lands where its pdf is positive, with the pdf `sdtree.pdf` gives there;
    the one-direction leaves draw only from the quadrant holding it. A build that divided
    by an empty root's total, or a descent that entered an empty quadrant (rounding leaves
    a uniform at 1 − ε), would give NaN, inf or a density of 0 at a drawn direction."""
    tree = sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG)
    tree, _ = refine.refine(tree._replace(build_weight=tree.build_weight.at[0].set(1e6)), 0, 4,
                            s_tree_threshold=100)
    tree, stats = refine.refine(tree, 0, 4, s_tree_threshold=1e9, d_tree_threshold=1e-4)
    assert bool(stats.dir_overflow) and int(stats.leaves) == 32
    leaves = np.flatnonzero(np.asarray(sdtree.is_leaf(tree)))
    lo, hi = (np.asarray(a)[:, leaves] for a in (tree.s_lo, tree.s_hi))
    centre = (lo + hi) / 2
    kind = np.arange(32) % 4                         # 0 nothing, 1 zero radiance, 2 one direction, 3 spread
    rng = np.random.default_rng(11)
    per = 512
    rows = np.repeat(np.flatnonzero(kind > 0), per)
    x = centre[:, rows] + (hi - lo)[:, rows] * rng.uniform(-0.4, 0.4, (3, rows.size))
    spread = rng.normal(size=(3, rows.size))
    one = np.array([0.3, -0.5, 0.81])
    w = np.where(kind[rows] == 2, one[:, None], spread)
    w = w / np.linalg.norm(w, axis=0)
    value = np.where(kind[rows] == 1, 0.0, rng.exponential(1.0, rows.size) * 1e6)
    tree, rejected = splat.record(tree, jnp.asarray(x, jnp.float32), jnp.asarray(w, jnp.float32),
                                  jnp.asarray(value, jnp.float32), jnp.ones(rows.size), jax.random.key(0))
    tree = refine.build(tree)
    assert int(rejected) == 0
    assert all(np.all(np.isfinite(a)) for a in float_arrays(tree))
    np.testing.assert_array_equal(np.asarray(tree.samp_weight)[leaves] > 0, kind > 0)
    n = 4096
    leaf = jnp.asarray(np.repeat(leaves, n), jnp.int32)
    drawn, p_drawn = sdtree.sample(tree, leaf, jnp.asarray(rng.random((2, leaf.size)), jnp.float32))
    drawn, p_drawn = np.asarray(drawn), np.asarray(p_drawn).reshape(32, n)
    assert np.all(np.isfinite(drawn)) and np.all(p_drawn > 0)
    np.testing.assert_allclose(np.asarray(sdtree.pdf(tree, leaf, jnp.asarray(drawn))).reshape(32, n),
                               p_drawn, rtol=1e-6)
    np.testing.assert_allclose(p_drawn[kind < 2], 1 / (4 * np.pi), rtol=1e-6)
    roots = tree.samp_root[leaf]
    quadrant = lambda dirs: np.asarray(sdtree.leaf_quadrant(tree.sampling, roots, directions.to_square(
        jnp.asarray(dirs, jnp.float32)))).reshape(32, n)
    holding = quadrant(np.broadcast_to((one / np.linalg.norm(one))[:, None], drawn.shape))
    assert np.all((quadrant(drawn) == holding)[kind == 2])


@pytest.mark.slow
def test_a_full_sd_tree_renders_the_unbiased_image(scaled_renders, tmp_path):
    """The Cornell box with 7 spatial nodes (4 leaves) and 64 D-tree nodes for all of them:
    both overflow from the first refinement on, most leaf quadrants stay coarse, and the
    image must still be the default tree's (the guide only changes the noise); a truncated
    rebuild that left a leaf without a valid root, or a split that wrote past the capacity,
    would not be."""
    scene = load(scaled_cornell_box(1.0), tmp_path, res="16")
    result = guided(scene, SCALE_SPP, "always", seed=len(SCALES),
                    tree_config=sdtree.SDTreeConfig(spatial_capacity=7, dir_capacity=64))
    iterations = result.stats["iterations"]
    assert any(it["stree_overflow"] for it in iterations) and all(it["dtree_overflow"] for it in iterations)
    ref = scaled_renders[1.0]
    check = agreement(result.image, result.variance, ref.image, ref.variance, block=4)
    assert check.ok, str(check)
