"""Point, spot and directional lights (Mitsuba 3's delta emitters) against Mitsuba 3.

- Per light, against Mitsuba 3's Python API: for points around it, jaxppg's NEE sample of
  that light has Mitsuba's ``sample_direction`` direction, distance, radiance (a spot's
  falloff at angles inside its beam, across its ramp and beyond its cutoff, also under a
  non-uniform scale) and a delta density, its selection probability divided out; the
  selection probabilities are in proportion to the power Mitsuba's ``sample_ray`` carries.
- Rendered by both renderers (block means and the image mean, `estimates.agreement`): a floor,
  two walls and a box lit by each light alone (``path``, NEE on); with ``-m slow`` all three
  with an area light and the environment, by ``path`` and by the guided integrator.
- Loading: parameters, defaults and errors naming the file, line and element; with NEE off
  the lights give nothing and `jaxppg.render` says why.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxppg
from differential import _mitsuba, check_render
from estimates import load
from jaxppg import api, vecmath
from jaxppg.render import lights
from mitsuba_reference import mitsuba_render
from test_scene_loader import bad, load_quiet, write_scene

COMPONENTS = """<scene version="3.0.0">
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
        <integer name="height" value="4"/><rfilter type="box"/></film></sensor>
    <shape type="rectangle"><transform name="to_world"><scale x="3" y="2"/>
        <rotate x="1" angle="-90"/><translate y="-1"/></transform></shape>
    <emitter type="point"><point name="position" value="0.3, 1.5, 0.5"/>
        <rgb name="intensity" value="3, 2.5, 2"/></emitter>
    <emitter type="point"><transform name="to_world"><translate x="-1" y="0.5" z="0.2"/></transform>
        <float name="intensity" value="4"/></emitter>
    <emitter type="spot"><transform name="to_world"><lookat origin="-1, 2, 1" target="0, 0, 0" up="0, 1, 0"/>
        </transform><rgb name="intensity" value="8, 7, 10"/><float name="cutoff_angle" value="30"/>
        <float name="beam_width" value="20"/></emitter>
    <emitter type="spot"><transform name="to_world"><scale x="2" y="0.5" z="1"/>
        <rotate x="1" angle="70"/><translate y="1.5"/></transform></emitter>
    <emitter type="directional"><vector name="direction" value="0.3, -1, -0.2"/>
        <rgb name="irradiance" value="0.5, 0.6, 0.7"/></emitter>
    <emitter type="directional"><transform name="to_world">
        <lookat origin="0, 0, 0" target="-1, -2, 0.5" up="0, 0, 1"/></transform>
        <rgb name="irradiance" value="2, 1, 0.5"/></emitter>
</scene>"""
# angles (degrees) from each spot's axis in its own frame: the beam, the ramp, past the cutoff
SPOT_ANGLES = {2: (0, 5, 15, 19.9, 20.1, 22, 25, 28, 29.9, 30.1, 35, 90, 150),
               3: (0, 10, 14.9, 15.1, 17, 19.9, 20.1, 45)}


def _points(light, index, rng, count=64):
    """Points to light: around a point or directional light at random, at ``SPOT_ANGLES``
    (in turn, at random azimuths and distances) from a spot's axis."""
    if light.kind != "spot":
        return rng.uniform(-2, 2, (count, 3))
    theta = np.radians(np.resize(SPOT_ANGLES[index], count))
    phi = rng.uniform(0, 2 * np.pi, theta.size)
    local = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], 1)
    world = local @ light.to_world[:3, :3].T
    world /= np.linalg.norm(world, axis=1, keepdims=True)
    return light.to_world[:3, 3] + rng.uniform(0.5, 3, (theta.size, 1)) * world


def test_nee_samples_match_mitsuba_emitters(tmp_path):
    mi = _mitsuba()
    scene = load(COMPONENTS, tmp_path)
    reference = mi.load_file(str(tmp_path / "scene.xml"))
    described, table = scene.description.delta_lights, scene.arrays.lights.delta
    emitters = list(reference.emitters())
    names = {"point": "PointLight", "spot": "SpotLight", "directional": "DirectionalEmitter"}
    assert [str(e).split("[")[0] for e in emitters] == [names[light.kind] for light in described]
    pmf, cdf = np.asarray(table.pmf), np.asarray(table.cdf)
    rng = np.random.default_rng(1)
    sample = jax.jit(lights.sample_emitter)
    spots_lit = 0
    for i, (light, emitter) in enumerate(zip(described, emitters)):
        p = _points(light, i, rng).astype(np.float32)
        n = len(p)
        em = sample(scene.arrays.lights, scene.arrays.tris, jnp.asarray(p.T),
                    jnp.full((n,), cdf[i] - 0.5 * pmf[i]), jnp.full((2, n), 0.5))
        assert np.all(np.asarray(em.delta))
        ds_d, ds_dist, spec = [], [], []
        for q in p:
            it = mi.Interaction3f()
            it.p = mi.Point3f(*map(float, q))
            ds, value = emitter.sample_direction(it, mi.Point2f(0.5, 0.5))
            assert float(ds.pdf) == 1.0 and bool(ds.delta)
            np.testing.assert_allclose(np.array(emitter.eval_direction(it, ds)), np.array(value),
                                       rtol=1e-6)
            ds_d.append(np.array(ds.d))
            ds_dist.append(float(ds.dist))
            spec.append(np.array(value))
        spec = np.array(spec)
        radiance, pdf = np.asarray(em.radiance).T, np.asarray(em.pdf)
        np.testing.assert_allclose(radiance, spec, rtol=2e-5, atol=1e-6 * spec.max())
        # the delta density is the selection probability: 1 once that is divided out
        np.testing.assert_allclose(pdf / pmf[i], np.where(spec.max(axis=1) > 0, 1.0, 0.0), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(em.direction).T, ds_d, atol=2e-6)
        distance = np.asarray(em.distance)
        if light.kind == "directional":
            # Mitsuba aims its shadow ray at a point beyond the bounding sphere; jaxppg's is unbounded
            assert np.all(np.isinf(distance))
        else:
            np.testing.assert_allclose(distance, ds_dist, rtol=1e-6)
            if light.kind == "spot":
                spots_lit += int(np.sum(spec.max(axis=1) > 0))
    assert 0 < spots_lit < 2 * 64
    # selection in proportion to the flux of Mitsuba's sample_ray (luminance of its mean
    # weight: constant for point and directional lights, I·falloff / p_cone for spots), its
    # mean over a grid of the square that it warps to the cone
    u = (np.arange(128) + 0.5) / 128
    power = [np.mean([vecmath.luminance(np.array(emitter.sample_ray(0.0, 0.5, mi.Point2f(x, y),
                                                                    mi.Point2f(0.5, 0.5))[1]))
                      for x in u for y in u]) for emitter in emitters]
    np.testing.assert_allclose(pmf, np.array(power) / np.sum(power), rtol=1e-4)


ROOM = """<scene version="3.0.0">
    <default name="spp" value="64"/>
    <integrator type="path"><integer name="max_depth" value="4"/></integrator>
    <sensor type="perspective">
        <float name="fov" value="55"/>
        <transform name="to_world"><lookat origin="0.6, 1.6, 4" target="0, 0.4, -0.5" up="0, 1, 0"/></transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/>
            <rfilter type="box"/></film>
    </sensor>
    LIGHTS
    <shape type="rectangle">
        <transform name="to_world"><scale value="2"/><rotate x="1" angle="-90"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.6, 0.6, 0.55"/></bsdf>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale value="2"/><translate y="2" z="-2"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.4, 0.3"/></bsdf>
    </shape>
    <shape type="rectangle">
        <transform name="to_world"><scale value="2"/><rotate y="1" angle="90"/><translate x="-2" y="2"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.3, 0.5, 0.7"/></bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale value="0.3"/><rotate y="1" angle="30"/><translate x="0.2" y="0.3" z="-0.4"/></transform>
        <bsdf type="roughconductor"><float name="alpha" value="0.3"/></bsdf>
    </shape>
</scene>"""
POINT = '<emitter type="point"><point name="position" value="0.5, 1.6, 0.2"/><rgb name="intensity" value="4, 3.5, 3"/></emitter>'
# the cone's edge and its ramp (beam 25°, cutoff 35°) fall across the floor and both walls
SPOT = ('<emitter type="spot"><transform name="to_world"><lookat origin="1, 2.2, 1.5" target="-0.5, 0.4, -1"/>'
        '</transform><rgb name="intensity" value="14, 12, 10"/><float name="cutoff_angle" value="35"/>'
        '<float name="beam_width" value="25"/></emitter>')
DIRECTIONAL = ('<emitter type="directional"><vector name="direction" value="0.5, -1, -0.6"/>'
               '<rgb name="irradiance" value="1, 0.9, 0.8"/></emitter>')
AREA = ('<shape type="rectangle"><transform name="to_world"><scale value="0.3"/><rotate x="1" angle="90"/>'
        '<translate x="-1" y="1.9" z="-1"/></transform><emitter type="area"><rgb name="radiance" value="6, 6, 5"/>'
        '</emitter></shape><emitter type="constant"><rgb name="radiance" value="0.1, 0.12, 0.15"/></emitter>')
# name: (lights, integrator, jaxppg spp, slow)
RENDERS = {"point": (POINT, "path", 256, False), "spot": (SPOT, "path", 256, False),
           "directional": (DIRECTIONAL, "path", 256, False),
           "all": (POINT + SPOT + DIRECTIONAL + AREA, "path", 1024, True),
           "all-guided": (POINT + SPOT + DIRECTIONAL + AREA, "ppg", 1024, True)}


@pytest.mark.parametrize("name", [pytest.param(n, marks=[pytest.mark.slow] if RENDERS[n][3] else [])
                                  for n in RENDERS])
def test_lit_room_matches_mitsuba(tmp_path, name):
    """The point, spot and directional scenes share one compiled program (the same shapes)."""
    text, integrator, spp, _ = RENDERS[name]
    path = tmp_path / f"{name}.xml"
    path.write_text(ROOM.replace("LIGHTS", text))
    result = check_render(path, integrator, nee="always", spp=spp,
                          reference=mitsuba_render(path, 2 * spp))
    assert result.se_relative < 0.005, f"too few samples to see a 2.5 % error: {result}"
    assert result.ok and abs(result.mean_ratio - 1) < 0.01, str(result)


@pytest.mark.slow
def test_without_nee_delta_lights_give_nothing(tmp_path):
    scene = load(ROOM.replace("LIGHTS", POINT + SPOT), tmp_path, spp="1")
    with pytest.warns(UserWarning, match=r"2 delta light\(s\) \(point, spot\) .* nee='never' "
                                         "they light nothing"):
        image = jaxppg.render(scene, nee="never").image
    assert np.all(image == 0)


def test_kickstart_warns(tmp_path):
    scene = load(ROOM.replace("LIGHTS", DIRECTIONAL), tmp_path)
    with pytest.warns(UserWarning, match="nee='kickstart' they light only the first 128 spp"):
        api._warn_unreached_lights(scene, "kickstart")


LOADED = """<emitter type="point"/>
<emitter type="point"><transform name="to_world"><translate x="1" y="2" z="3"/></transform></emitter>
<emitter type="spot"><float name="cutoff_angle" value="40"/></emitter>
<emitter type="spot"><float name="beam_width" value="0"/><rgb name="intensity" value="2, 3, 4"/></emitter>
<emitter type="directional"><vector name="direction" value="0, 0, -2"/></emitter>
<emitter type="directional"/>
<emitter type="constant"/>"""


def test_parameters_and_defaults(tmp_path):
    d = load_quiet(write_scene(tmp_path, LOADED))
    kinds = [light.kind for light in d.delta_lights]
    assert kinds == ["point", "point", "spot", "spot", "directional", "directional"]
    assert d.env_radiance is not None
    np.testing.assert_array_equal([light.intensity for light in d.delta_lights],
                                  [[1, 1, 1]] * 3 + [[2, 3, 4]] + [[1, 1, 1]] * 2)
    np.testing.assert_array_equal(d.delta_lights[1].to_world[:3, 3], [1, 2, 3])
    assert (d.delta_lights[2].cutoff_angle, d.delta_lights[2].beam_width) == (40, 30)
    assert (d.delta_lights[3].cutoff_angle, d.delta_lights[3].beam_width) == (20, 0)
    np.testing.assert_allclose(d.delta_lights[4].to_world[:3, 2], [0, 0, -1])
    np.testing.assert_array_equal(d.delta_lights[5].to_world, np.eye(4))


@pytest.mark.parametrize("body, marker, fragment", [
    ('<emitter type="point">\n<point name="position" value="0, 1, 0"/>\n<transform name="to_world">'
     '<translate y="1"/></transform></emitter>', 'name="position"', "either 'position' or 'to_world'"),
    ('<emitter type="point">\n<rgb name="position" value="0, 1, 0"/></emitter>', 'name="position"',
     "parameter 'position' has the wrong type"),
    ('<emitter type="point">\n<rgb name="intensity" value="1, -1, 1"/></emitter>', 'name="intensity"',
     "must not be negative"),
    ('<emitter type="point">\n<rgb name="radiance" value="1"/></emitter>', 'name="radiance"',
     "unsupported parameter 'radiance'"),
    ('<emitter type="point">\n<point name="position" value="2e18, 0, 0"/></emitter>', 'name="position"',
     "beyond"),
    ('<emitter type="spot">\n<texture type="bitmap" name="texture"/></emitter>', "<texture",
     "projected 'texture' is not supported"),
    ('<emitter type="spot">\n<float name="beam_width" value="25"/></emitter>', 'name="beam_width"',
     "'beam_width' must be in [0, cutoff_angle = 20.0]"),
    ('<emitter type="spot">\n<float name="cutoff_angle" value="0"/></emitter>', 'name="cutoff_angle"',
     "'cutoff_angle' must be in (0, 180]"),
    ('<emitter type="spot">\n<transform name="to_world"><scale z="0"/></transform></emitter>',
     'name="to_world"', "singular"),
    ('<emitter type="directional">\n<vector name="direction" value="0, 0, 0"/></emitter>',
     'name="direction"', "'direction' must not be zero"),
    ('<emitter type="directional">\n<vector name="direction" value="0, 0, 1"/>\n<transform '
     'name="to_world"/></emitter>', 'name="direction"', "either 'direction' or 'to_world'"),
    ('<emitter type="directional">\n<shape type="cube"/></emitter>', "<shape", "unsupported element"),
])
def test_loading_errors_name_the_line(tmp_path, body, marker, fragment):
    bad(tmp_path, body, marker, fragment)


def test_scaled_directional_warns(tmp_path):
    path = write_scene(tmp_path, '<emitter type="directional"><transform name="to_world">'
                                 '<scale value="2"/></transform></emitter>')
    with pytest.warns(UserWarning, match="length 2"):
        d = jaxppg.scene.load_description(path)
    np.testing.assert_array_equal(d.delta_lights[0].to_world[:3, 2], [0, 0, 2])
