"""Absorbing homogeneous media under ``volpath`` (`jaxppg.render.media`): Beer–Lambert closed
forms that jaxppg meets exactly and Mitsuba 3 within its noise, renders of absorbing glass
against Mitsuba 3's ``volpath``, the guided integrator, and what the loader refuses or warns."""
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import jaxppg
from estimates import bonferroni_z, render_with_variance, z_scores
from jaxppg.render import media
from jaxppg.scene.description import load_description
from mitsuba_reference import mitsuba_render
from test_render_vs_mitsuba import _on_stage, _write_spheres, assert_renders_agree
from test_scene_loader import expect_error, write_scene

SIGMA_T, SCALE = np.array([0.1, 0.4, 0.9]), 0.5      # the ink's σ_t = SIGMA_T · SCALE
INK = """<medium type="homogeneous" id="ink">
    <rgb name="sigma_t" value="0.1, 0.4, 0.9"/><float name="scale" value="0.5"/>
    <float name="albedo" value="0"/>
</medium>"""
NESTED_INK = INK.replace('id="ink"', 'name="camera medium"')
# a 1×1-pixel camera at the origin looking along +z, 0.5° wide (ray lengths within 2e-5 of
# the axis'), with a near clip that Mitsuba's rays start at, far below the tolerances
SENSOR = """<sensor type="perspective">
    <float name="fov" value="0.5"/><float name="near_clip" value="1e-6"/>
    MEDIUM
    <sampler type="independent"><integer name="sample_count" value="16"/></sampler>
    <film type="hdrfilm"><integer name="width" value="1"/><integer name="height" value="1"/>
        <rfilter type="box"/></film>
</sensor>"""
IN_INK = SENSOR.replace("MEDIUM", '<ref id="ink"/>')
VOLPATH = '<integrator type="volpath"/>'
FACING_CAMERA = '<rotate y="1" angle="180"/><translate z="3"/>'   # a rectangle at z = 3, normal -z
LIGHT = f"""<shape type="rectangle">
    <transform name="to_world"><scale value="10"/>{FACING_CAMERA}</transform>
    <emitter type="area"><rgb name="radiance" value="2, 3, 4"/></emitter>
</shape>"""
RADIANCE = np.array([2.0, 3.0, 4.0])


def _pixels(scene, spp, integrator="path"):
    image = jaxppg.render(scene, spp=spp, integrator=integrator, nee="always")[0]
    return np.asarray(image, np.float64).reshape(-1, 3)


def _mitsuba_agrees(path, expected, spp=4096):
    """Mitsuba 3's render of ``path`` is ``expected`` ``[pixels, 3]`` within a Bonferroni
    bound on its own standard error, per pixel and channel."""
    mean, var = mitsuba_render(path, spp)
    mean, var = mean.reshape(-1, 3), var.reshape(-1, 3)
    z = z_scores(mean, var, expected)
    assert np.all(np.abs(z) < bonferroni_z(z.size)), (mean, expected, z)


# the light covers the left pixel (camera x > 0) of a 2×1 film; the right one sees the sky
TWO_PIXELS = SENSOR.replace('name="width" value="1"', 'name="width" value="2"')
LIGHT_AND_SKY = LIGHT.replace(FACING_CAMERA, FACING_CAMERA + '<translate x="10"/>') + """
<emitter type="constant"><rgb name="radiance" value="1, 2, 3"/></emitter>"""


@pytest.mark.parametrize("medium", ['<ref id="ink"/>', NESTED_INK], ids=["ref", "nested"])
def test_camera_in_medium_sees_beer_lambert(tmp_path, medium):
    """A camera inside the ink sees the light 3 away as L · exp(−σ_t · 3), per channel, and
    the sky through infinite ink as black, exactly, and Mitsuba 3's volpath within its noise."""
    path = write_scene(tmp_path, "\n".join([VOLPATH, INK, LIGHT_AND_SKY]),
                       sensor=TWO_PIXELS.replace("MEDIUM", medium))
    expected = np.array([RADIANCE * np.exp(-SIGMA_T * SCALE * 3), np.zeros(3)])
    np.testing.assert_allclose(_pixels(jaxppg.load_scene(path), 4), expected, rtol=1e-4)
    _mitsuba_agrees(path, expected)


POINT_LIT = f"""<shape type="rectangle">
    <transform name="to_world"><scale value="10"/>{FACING_CAMERA}</transform>
    <bsdf type="diffuse"><rgb name="reflectance" value="0.5"/></bsdf>
    EXTERIOR
</shape>
<emitter type="point"><point name="position" x="0" y="0" z="0.5"/>
    <rgb name="intensity" value="5, 6, 7"/></emitter>"""
POINT_LIT_CASES = {"camera in ink": (IN_INK, "", 3 + 2.5),
                   "plane's exterior ink": (SENSOR.replace("MEDIUM", ""),
                                            '<ref name="exterior" id="ink"/>', 2.5)}


def _point_lit(tmp_path, case):
    """The scene of a `POINT_LIT_CASES` case and its pixel's closed form,
    ρ/π · I / r² · exp(−σ_t · length in ink): the camera 3 from the plane, the light r = 2.5."""
    sensor, exterior, inked = POINT_LIT_CASES[case]
    body = "\n".join([VOLPATH, INK, POINT_LIT.replace("EXTERIOR", exterior)])
    lit = 0.5 / np.pi * np.array([[5.0, 6.0, 7.0]]) / 2.5 ** 2
    return write_scene(tmp_path, body, sensor=sensor), lit * np.exp(-SIGMA_T * SCALE * inked)


@pytest.mark.parametrize("case", POINT_LIT_CASES)
def test_shadow_ray_in_medium_is_attenuated(tmp_path, case):
    """A diffuse plane lit by a point light, the camera in the ink (both segments
    attenuated) or in vacuum before a plane whose exterior is ink (NEE's shadow ray leaves
    the plane in the medium of its direction, Mitsuba's ``target_medium``): the closed form
    exactly, and Mitsuba 3's volpath within its noise. The sampled continuation escapes."""
    path, expected = _point_lit(tmp_path, case)
    np.testing.assert_allclose(_pixels(jaxppg.load_scene(path), 4), expected, rtol=1e-4)
    _mitsuba_agrees(path, expected)


def test_guided_integrator_renders_media(tmp_path):
    """``--integrator ppg`` traces the same media: the point-lit plane's closed form."""
    path, expected = _point_lit(tmp_path, "camera in ink")
    np.testing.assert_allclose(_pixels(jaxppg.load_scene(path), 1, "ppg"), expected, rtol=1e-4)


def test_clear_channel_keeps_the_sky():
    """A channel of σ_t = 0 keeps what lies at infinity (vacuum too); the loader warns that
    Mitsuba's free-flight weight is 0 · ∞ there."""
    table = media.Media(sigma_t=jnp.array([[0.0], [0.5], [1.0]]), interior=jnp.zeros(1, jnp.int32),
                        exterior=jnp.zeros(1, jnp.int32), sensor=jnp.asarray(0))
    got = media.transmittance(table, jnp.array([0, -1, 0]), jnp.array([jnp.inf, jnp.inf, 2.0]))
    np.testing.assert_array_equal(got[:, :2], [[1, 1], [0, 1], [0, 1]])
    np.testing.assert_allclose(got[:, 2], np.exp(-np.array([0.0, 0.5, 1.0]) * 2), rtol=1e-6)


def test_sensor_medium_before_near_clip_warns(tmp_path):
    """Mitsuba's camera rays start at the near clip plane, inside the medium too."""
    sensor = IN_INK.replace('<float name="near_clip" value="1e-6"/>', "")
    with pytest.warns(UserWarning, match=r"near_clip plane \(0.01 away\).* 0.45% brighter"):
        load_description(write_scene(tmp_path, VOLPATH + INK, sensor=sensor))


def test_clear_channel_warns(tmp_path):
    body = "\n".join([VOLPATH, INK.replace("0.1, 0.4, 0.9", "0, 0.4, 0.9")])
    with pytest.warns(UserWarning, match="sigma_t is 0 in a channel"):
        load_description(write_scene(tmp_path, body, sensor=IN_INK))


SLAB = """<shape type="cube">
    <transform name="to_world"><scale x="4" y="4" z="0.25"/><translate z="1.5"/></transform>
    <bsdf type="dielectric"><float name="int_ior" value="1.5"/>
        <float name="ext_ior" value="1"/></bsdf>
    <ref name="interior" id="ink"/>
</shape>"""


@pytest.mark.slow
def test_absorbing_glass_slab(tmp_path):
    """A camera in vacuum looks through a glass slab (η 1.5, 0.5 thick) filled with ink at a
    light: L (1 − R)² T / (1 − R² T²) with R = 0.04 at normal incidence and T = exp(−σ_t · 0.5)
    (the light's inter-reflections inside the slab), for jaxppg and for Mitsuba 3 within
    their noise."""
    path = write_scene(tmp_path, "\n".join([VOLPATH, INK, SLAB, LIGHT]),
                       sensor=SENSOR.replace("MEDIUM", ""))
    r, t = 0.04, np.exp(-SIGMA_T * SCALE * 0.5)
    expected = RADIANCE * (1 - r) ** 2 * t / (1 - r ** 2 * t ** 2)
    ours, var, _ = render_with_variance(jaxppg.load_scene(path), 4096)
    z = z_scores(ours.reshape(3), var.reshape(3), expected)
    assert np.all(np.abs(z) < bonferroni_z(3)), (ours.reshape(3), expected, z)
    _mitsuba_agrees(path, expected)


@pytest.mark.slow
def test_absorbing_rough_glass_slab_matches_mitsuba(tmp_path):
    """The same slab of rough glass (GGX α 0.3) and denser ink before a point light: the
    light comes by NEE from the slab's far face, whose shadow rays leave the ink (Mitsuba's
    ``target_medium`` of the light's direction); jaxppg's pixel and Mitsuba 3's agree within
    their noise."""
    rough = SLAB.replace('<bsdf type="dielectric">', '<bsdf type="roughdielectric"><string '
                         'name="distribution" value="ggx"/><float name="alpha" value="0.3"/>')
    light = ('<emitter type="point"><point name="position" x="0" y="0" z="3"/>'
             '<rgb name="intensity" value="5, 6, 7"/></emitter>')
    path = write_scene(tmp_path, "\n".join([VOLPATH, INK.replace('value="0.5"', 'value="2"'),
                                            rough, light]), sensor=SENSOR.replace("MEDIUM", ""))
    ours, var, _ = render_with_variance(jaxppg.load_scene(path), 4096)
    ref, var_ref = mitsuba_render(path, 8192)
    z = z_scores(ours.reshape(3), var.reshape(3), ref.reshape(3), var_ref.reshape(3))
    assert np.all(np.abs(z) < bonferroni_z(3)), (ours.reshape(3), ref.reshape(3), z)


# two absorbing glass spheres and an ink-filled glass cube on the stage, under volpath
STAGE_MEDIA = _on_stage(
    '<bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.45, 0.4"/></bsdf>',
    '<bsdf type="dielectric"/>\n        <ref name="interior" id="ink"/>',
    """<bsdf type="roughdielectric"><string name="distribution" value="ggx"/>
            <float name="alpha" value="0.2"/></bsdf>
        <medium type="homogeneous" name="interior">
            <rgb name="sigma_t" value="0.9, 0.5, 0.1"/><float name="scale" value="2"/>
            <rgb name="albedo" value="0"/></medium>""",
    INK.replace('value="0.5"', 'value="3"') + """
    <shape type="cube">
        <transform name="to_world"><scale value="0.3"/><rotate y="1" angle="30"/>
            <translate x="0.1" y="0.3" z="1.3"/></transform>
        <bsdf type="dielectric"><float name="int_ior" value="1.33"/></bsdf>
        <ref name="interior" id="ink"/>
    </shape>""").replace('<integrator type="path">', '<integrator type="volpath">')
STAGE_MEDIA_SPP = 512


@pytest.mark.parametrize("integrator", ["path", pytest.param("ppg", marks=[pytest.mark.slow])])
def test_absorbing_glass_matches_mitsuba(tmp_path, integrator):
    """A smooth and a rough (GGX α 0.2) glass sphere and a water cube, each filled with an
    absorbing medium, on the stage under an area light and the environment, NEE on: the
    path tracer's and the guided one's renders agree with Mitsuba 3's volpath."""
    assert_renders_agree(_write_spheres(tmp_path / "media.xml", STAGE_MEDIA), STAGE_MEDIA_SPP,
                         integrator)


# --- the loader -------------------------------------------------------------------------

def test_media_description(tmp_path):
    """Media by reference and nested, on both sides of shapes and on the sensor, indexed in
    order of use; σ_t is sigma_t · scale."""
    body = "\n".join([VOLPATH, INK, """<shape type="cube"><ref name="exterior" id="ink"/>
        <medium type="homogeneous" name="interior"><spectrum name="sigma_t" value="2"/>
            <float name="albedo" value="0"/></medium></shape>
        <shape type="sphere"><ref name="interior" id="ink"/></shape>
        <shape type="rectangle"/>"""])
    described = load_description(write_scene(tmp_path, body, sensor=IN_INK)).media
    np.testing.assert_allclose(described.sigma_t, [SIGMA_T * SCALE, [2.0, 2.0, 2.0]])
    np.testing.assert_array_equal(described.triangles, [[1, 0]] * 12 + [[-1, -1]] * 2)
    np.testing.assert_array_equal(described.analytic, [[0, -1]])
    assert described.sensor == 0


def test_path_integrator_ignores_media_as_mitsuba_does(tmp_path):
    """Mitsuba 3's ``path`` ignores media, scattering ones too (a camera in a medium sees
    the light unattenuated): jaxppg warns and builds the scene without them, the program
    of a scene without media."""
    scattering = INK.replace('<float name="albedo" value="0"/>', "")
    body = "\n".join(['<integrator type="path"/>', scattering, LIGHT])
    path = write_scene(tmp_path, body, sensor=IN_INK)
    with pytest.warns(UserWarning, match="'path' integrator ignores media"):
        scene = jaxppg.load_scene(path)
    assert scene.description.media is None and scene.arrays.media is None
    mean, _ = mitsuba_render(path, 16)
    np.testing.assert_allclose(mean.reshape(3), RADIANCE, rtol=1e-6)


def test_unused_scattering_medium_loads(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_description(write_scene(tmp_path, VOLPATH + '<medium type="homogeneous" '
                                                                'id="fog"/>')).media is None


MEDIUM_ERRORS = [
    ('<medium type="homogeneous" id="m"><float name="sigma_t" value="1"/></medium>',
     '<medium type="homogeneous" id="m">', "albedo 0.75, the default"),
    ('<medium type="homogeneous" id="m">\n<rgb name="albedo" value="0.5, 0, 0"/></medium>',
     '<rgb name="albedo"', "scatters"),
    ('<medium type="heterogeneous" id="m"/>', "heterogeneous", "unsupported medium type"),
    ('<medium type="homogeneous" id="m"><float name="albedo" value="0"/>\n<phase type="hg"/>'
     '</medium>', "<phase", "phase function"),
    ('<medium type="homogeneous" id="m"><float name="albedo" value="0"/>\n'
     '<volume type="gridvolume" name="sigma_t"/></medium>', "<volume", "a volume"),
    ('<medium type="homogeneous" id="m"><float name="albedo" value="0"/>\n<boolean '
     'name="has_spectral_extinction" value="false"/><rgb name="sigma_t" value="0.1, 0.2, 0.3"/>'
     '</medium>', "has_spectral_extinction", "averages the channels"),
]


@pytest.mark.parametrize("medium, marker, fragment", MEDIUM_ERRORS)
def test_volpath_refuses_what_it_cannot_render(tmp_path, medium, marker, fragment):
    """Under volpath a medium jaxppg cannot render is an error naming its element."""
    path = write_scene(tmp_path, "\n".join([VOLPATH, medium, '<shape type="sphere">'
                                            '<ref name="interior" id="m"/></shape>']))
    expect_error(path, marker, fragment)


@pytest.mark.parametrize("body, marker, fragment", [
    (INK + '<shape type="cube">\n<ref id="ink"/></shape>', '<ref id="ink"',
     'name="interior" or name="exterior"'),
    (INK + '<shape type="cube"><ref name="interior" id="ink"/>\n<medium type="homogeneous" '
     'name="interior"/></shape>', 'name="interior"/>', "at most one interior medium"),
    (INK + '<shape type="cube"><bsdf type="thindielectric"/></shape>', "volpath",
     "'thindielectric' BSDF is not supported"),
    (INK.replace("0.1, 0.4", "1.1, 0.4"), "<rgb", "must lie in [0, 1]"),
    (INK.replace('value="0.5"', 'value="-1"'), "scale", "must not be negative"),
])
def test_medium_errors(tmp_path, body, marker, fragment):
    expect_error(write_scene(tmp_path, VOLPATH.replace("/>", ">\n</integrator>") + body),
                 marker, fragment)


def test_rgb_sigma_t_beyond_one_is_refused_by_mitsuba_too(tmp_path):
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    with pytest.raises(RuntimeError, match=r"range \[0, 1\]"):
        mi.load_dict({"type": "homogeneous", "sigma_t": {"type": "rgb", "value": [1.1, 0.4, 0.9]}})


def test_sensor_medium_errors(tmp_path):
    two = SENSOR.replace("MEDIUM", '<ref id="ink"/>\n' + NESTED_INK)
    expect_error(write_scene(tmp_path, VOLPATH + INK, sensor=two), '<medium',
                 "more than one <medium>")
    hidden = VOLPATH.replace("/>", '><boolean name="hide_emitters" value="true"/></integrator>')
    expect_error(write_scene(tmp_path, hidden + INK, sensor=IN_INK), "volpath", "hide_emitters")
