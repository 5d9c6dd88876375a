"""The path tracer against closed forms: a white furnace and a plane under a rectangular light."""
import numpy as np
import pytest

from estimates import block_means, bonferroni_z, load, render_with_variance, z_scores

FURNACE = """<scene version="3.0.0">
  <default name="max_depth" value="-1"/>
  <default name="hide" value="false"/>
  <integrator type="path">
    <integer name="max_depth" value="$max_depth"/>
    <boolean name="hide_emitters" value="$hide"/>
  </integrator>
  <sensor type="perspective">
    <float name="fov" value="90"/>
    <transform name="to_world"><lookat origin="0.1, 0.2, 0.3" target="1, 0.4, -1" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="12"/>
      <rfilter type="box"/></film>
  </sensor>
  <shape type="cube">
    <boolean name="flip_normals" value="true"/>
    <bsdf type="diffuse"><float name="reflectance" value="{albedo}"/></bsdf>
    <emitter type="area"><rgb name="radiance" value="{le}, {le}, {le}"/></emitter>
  </shape>
</scene>"""

ALBEDO, LE = 0.6, 0.5


def furnace_radiance(max_depth):
    """L = Le Σ_{k=0}^{D-1} a^k: the k-th term is light reflected k times; D = ∞ gives
    Le / (1 - a)."""
    if max_depth < 0:
        return LE / (1 - ALBEDO)
    return LE * sum(ALBEDO ** k for k in range(max_depth))


@pytest.mark.parametrize("nee", ["always", "never"])
@pytest.mark.parametrize("max_depth", [-1, 1, 3, 4])
def test_white_furnace(tmp_path, nee, max_depth):
    scene = load(FURNACE.format(albedo=ALBEDO, le=LE), tmp_path, max_depth=str(max_depth))
    spp = 64
    image, var, _ = render_with_variance(scene, spp, nee=nee, seed=3)
    assert_constant_image(image, var, furnace_radiance(max_depth))


def assert_constant_image(image, var, expected):
    """The image of per-pixel variances ``var`` agrees with the constant ``expected``."""
    assert np.all(np.isfinite(image))
    # the whole image's mean: one z-test with the pooled variance
    z_mean = z_scores(image.mean(), var.sum() / image.size ** 2, expected)
    assert abs(z_mean) < 5, (image.mean(), expected)
    # every 4×4 block (per-pixel z-scores are skewed at this spp: Russian roulette makes a
    # path's value rare-and-large, so an unlucky pixel has a low mean *and* a low variance)
    blocks, block_var = block_means(image, var, 4)
    z = z_scores(blocks, block_var, expected)
    assert np.max(np.abs(z)) < bonferroni_z(z.size), (blocks.min(), blocks.max(), expected)
    # the bound must be tight enough to see a 2% error (a lost cosine or pdf factor is far more)
    assert np.sqrt(var.sum()) / image.size < 0.02 * expected / 5


def test_hidden_emitters_let_camera_rays_through(tmp_path):
    """With ``hide_emitters`` camera rays pass through area lights (Mitsuba 3): inside the
    furnace, whose walls are lights, they see nothing behind them."""
    scene = load(FURNACE.format(albedo=ALBEDO, le=LE), tmp_path, hide="true")
    image, _, _ = render_with_variance(scene, 4, nee="always", seed=3)
    assert not np.any(image)


EMPTY = """<scene version="3.0.0">
  <sensor type="perspective">
    <film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="6"/>
      <rfilter type="box"/></film>
  </sensor>
  {environment}
</scene>"""


@pytest.mark.parametrize("radiance", [None, (0.5, 1.0, 2.0)], ids=["nothing", "environment"])
def test_a_scene_without_shapes_renders_its_environment(tmp_path, radiance):
    """No shapes: every camera ray escapes and sees the environment's constant radiance, or
    black without one."""
    environment = "" if radiance is None else (
        f'<emitter type="constant"><rgb name="radiance" value="{", ".join(map(str, radiance))}"/></emitter>')
    scene = load(EMPTY.format(environment=environment), tmp_path)
    image, _, _ = render_with_variance(scene, 2, nee="always", seed=0)
    assert image.shape == (6, 8, 3)
    np.testing.assert_array_equal(image, np.broadcast_to(np.float32(radiance or 0.0), image.shape))
    assert scene.num_triangles == 0


def floor_scene(integrator, bsdf, rest=""):
    """The XML template of a 20 × 20 floor (y = 0, facing up) of ``bsdf`` seen by a camera at
    ``{cam}`` looking at the origin (``{fov}``, ``{res}``² pixels, box filter), with the
    ``path`` integrator's ``integrator`` parameters and the ``rest`` of the scene spliced in
    (their own ``{…}`` fields stay to be formatted)."""
    return ('<scene version="3.0.0">\n  <integrator type="path">' + integrator + """</integrator>
  <sensor type="perspective">
    <float name="fov" value="{fov}"/>
    <transform name="to_world"><lookat origin="{cam}" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="{res}"/><integer name="height" value="{res}"/>
      <rfilter type="box"/></film>
  </sensor>
  <shape type="rectangle">
    <transform name="to_world"><scale value="10"/><rotate x="1" angle="-90"/></transform>
    """ + bsdf + "\n  </shape>\n  " + rest + "\n</scene>")


MASKED_PLANE = floor_scene(
    '<boolean name="hide_emitters" value="{hide}"/>',
    """<bsdf type="mask"><float name="opacity" value="{opacity}"/>
      <bsdf type="diffuse"><float name="reflectance" value="{rho}"/></bsdf></bsdf>""",
    '<emitter type="constant"><rgb name="radiance" value="{le}, {le}, {le}"/></emitter>')


PLANE = floor_scene(
    '<integer name="max_depth" value="2"/>',
    '<bsdf type="diffuse"><float name="reflectance" value="{rho}"/></bsdf>',
    """<shape type="rectangle">
    <transform name="to_world"><scale x="{sx}" y="{hz}" z="1"/><rotate x="1" angle="90"/>
      <translate y="{h}"/></transform>
    <emitter type="area"><rgb name="radiance" value="{le}, {le}, {le}"/></emitter>
  </shape>""")


@pytest.mark.parametrize("nee", ["always", "never"])
@pytest.mark.parametrize("hide", [False, True])
def test_environment_through_a_mask(tmp_path, nee, hide):
    """A plane of opacity o over a diffuse ρ under a constant environment Le: the camera sees
    o ρ Le reflected and, through the holes, (1 − o) Le of the environment, which
    ``hide_emitters`` hides there as it does to camera rays that miss (Mitsuba 3)."""
    opacity, rho, le = 0.6, 0.5, 2.0
    scene = load(MASKED_PLANE.format(fov=40, cam="0, 1, 0.3", res=8, hide=str(hide).lower(), opacity=opacity,
                                     rho=rho, le=le), tmp_path)
    image, var, _ = render_with_variance(scene, 512, nee=nee, seed=2)
    assert_constant_image(image, var, opacity * rho * le + (0.0 if hide else (1 - opacity) * le))


def corner_form_factor(a, b, h):
    """Form factor from a floor point to the parallel rectangle [0, a] × [0, b] at height h
    (the point under a corner): (1/2π)[A/√(1+A²) atan(B/√(1+A²)) + B/√(1+B²) atan(A/√(1+B²))],
    A = a/h, B = b/h. It is odd in a and in b, so signed extents add up rectangles."""
    A, B = a / h, b / h
    sa, sb = np.sqrt(1 + A * A), np.sqrt(1 + B * B)
    return (A / sa * np.arctan(B / sa) + B / sb * np.arctan(A / sb)) / (2 * np.pi)


def rectangle_form_factor(x, z, hx, hz, h):
    """Form factor from floor point (x, z) to the rectangle [-hx, hx] × [-hz, hz] at height h."""
    f = corner_form_factor
    return (f(hx - x, hz - z, h) - f(-hx - x, hz - z, h) - f(hx - x, -hz - z, h)
            + f(-hx - x, -hz - z, h))


def camera_floor_points(origin, fov_deg, res, sub=8, above=None):
    """Floor (y = 0) points seen through each of ``sub²`` positions in every pixel, and where
    the ray to it crosses the plane y = ``above`` on its way (when ``above`` is given)."""
    origin = np.asarray(origin, np.float64)
    forward = -origin / np.linalg.norm(origin)
    left = np.cross([0.0, 1.0, 0.0], forward)
    left /= np.linalg.norm(left)
    up = np.cross(forward, left)
    t = np.tan(np.radians(fov_deg) / 2)
    offsets = (np.arange(res * sub) + 0.5) / (res * sub)
    sx, sy = np.meshgrid(offsets, offsets)
    d = (-(2 * sx - 1) * t)[..., None] * left + (-(2 * sy - 1) * t)[..., None] * up + forward
    s = -origin[1] / d[..., 1]
    p = origin + s[..., None] * d
    floor = p[..., 0].reshape(res, sub, res, sub), p[..., 2].reshape(res, sub, res, sub)
    if above is None:
        return floor
    q = origin + ((above - origin[1]) / d[..., 1])[..., None] * d
    return floor, (q[..., 0].reshape(res, sub, res, sub), q[..., 2].reshape(res, sub, res, sub))


# (nee, height, mirrored): a light facing down from high up, with and without NEE; with NEE,
# the same light mirrored by a negative x scale (which turns its winding but, as in Mitsuba 3,
# not the side it emits from), and a light just above the floor, whose shadow rays are short
# and, near its edges, grazing
CASES = [("always", 1.0, False), ("never", 1.0, False), ("always", 1.0, True), ("always", 0.1, False)]


@pytest.mark.parametrize("nee,h,mirrored", CASES)
def test_plane_under_rectangular_light(tmp_path, nee, h, mirrored):
    rho, le, hx, hz = 0.8, 4.0, 0.5, 0.3
    cam, fov, res = (0.0, 0.7, 1.4), 40.0, 16
    scene = load(PLANE.format(fov=fov, cam=", ".join(map(str, cam)), res=res, rho=rho,
                              sx=-hx if mirrored else hx, hz=hz, h=h, le=le), tmp_path)
    # L = ρ/π · E = ρ/π · π Le F = ρ Le F, averaged over each pixel's footprint; where the
    # camera sees the light's back (black: an emitter without a BSDF reflects nothing), 0
    (x, z), (lx, lz) = camera_floor_points(cam, fov, res, sub=32, above=h)
    hidden = (np.abs(lx) < hx) & (np.abs(lz) < hz)
    expected = np.where(hidden, 0.0, rho * le * rectangle_form_factor(x, z, hx, hz, h)).mean(axis=(1, 3))
    spp = (256 if nee == "always" else 2048) * (4 if h < 1 else 1)   # near: brighter, noisier
    image, var, _ = render_with_variance(scene, spp, nee=nee, seed=1)
    lum, lum_var = image.mean(axis=2), var.mean(axis=2)
    assert np.allclose(image[..., 0], image[..., 2])
    # 4×4-pixel blocks: far from the light a BSDF-sampled pixel sees it only a few times
    blocks, block_var = block_means(lum[..., None], lum_var[..., None], 4)
    expected_blocks = block_means(expected[..., None], np.zeros_like(expected)[..., None], 4)[0]
    z = z_scores(blocks, block_var, expected_blocks)
    assert np.max(np.abs(z)) < bonferroni_z(z.size), np.round(z[..., 0], 1)
    z_mean = z_scores(lum.mean(), lum_var.sum() / lum.size ** 2, expected.mean())
    assert abs(z_mean) < 5
    assert np.sqrt(lum_var.sum()) / lum.size < 0.03 * expected.mean() / 5
