"""Mitsuba 3's ``envmap`` emitter against Mitsuba 3.

- Per image, against Mitsuba 3's Python API (an RGB EXR of odd size under a rotation, and a
  grey one of 5 × 2 pixels, padded to 3 rows, mirrored, with ``mis_compensation``): the
  radiance along many directions (near the poles and on the seam in φ among them) is Mitsuba's
  ``eval``, NEE's density there, its selection probability divided out, Mitsuba's
  ``pdf_direction``, and at the directions Mitsuba's ``sample_direction`` draws both are
  its; jaxppg's own samples follow its density (chi-square, which also checks that the
  density integrates to 1), and its selection weight is π r² ∫ lum(L) dω.
- Rendered by both renderers (block means and the image mean, `estimates.agreement`): a
  diffuse floor, a diffuse and a rough copper sphere lit by an envmap alone, a sky with a
  bright sun made here, by ``path`` with NEE on (with ``-m slow`` also off) and by the
  guided integrator (``-m slow``).
- Loading: defaults and errors naming the file, line and element.
"""
import jax
import jax.numpy as jnp
import numpy as np
import OpenEXR
import pytest

import jaxppg
from differential import _mitsuba
from estimates import agreement, load, render_with_variance
from jaxppg import vecmath
from jaxppg.guiding import parameters
from jaxppg.guiding.integrator import render_ppg
from jaxppg.render import lights
from mitsuba_reference import mitsuba_render
from sphere_chi2 import fine_grid, sphere_fit_pvalue
from test_scene_loader import bad, load_quiet, write_scene


def write_exr(path, pixels):
    """``pixels [H, W, 3]`` as an RGB EXR, ``[H, W]`` as a grey (Y) one."""
    pixels = np.asarray(pixels, np.float32)
    channels = {"RGB": pixels} if pixels.ndim == 3 else {"Y": pixels}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 channels).write(str(path))


EMITTERS = """<scene version="3.0.0">
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
        <integer name="height" value="4"/><rfilter type="box"/></film></sensor>
    <shape type="rectangle"><transform name="to_world"><scale value="0.5"/><translate y="1"/></transform>
        <emitter type="area"><rgb name="radiance" value="3, 2, 1"/></emitter></shape>
    <emitter type="envmap"><string name="filename" value="map.exr"/>PARAMETERS</emitter>
</scene>"""
# name: (image, the envmap's parameters); rotations about the unit axis (0.48, 0.6, 0.64)
MAPS = {
    "odd": ((7, 13, 3), '<float name="scale" value="2"/><transform name="to_world">'
                        '<rotate x="0.48" y="0.6" z="0.64" angle="40"/></transform>'),
    "padded": ((2, 5), '<boolean name="mis_compensation" value="true"/><transform name="to_world">'
                       '<scale x="-1"/><rotate x="0.48" y="0.6" z="0.64" angle="-70"/></transform>'),
}


def _image(shape, rng):
    """Random texels with one bright one."""
    pixels = rng.uniform(0.05, 1.5, shape)
    pixels[1, 3] = 40.0
    return pixels


def _directions(to_world, width, rng):
    """Unit world directions ``[3, N]``: random ones, and ones along the seam (u = 0), at the
    first column's texel centre and just before the seam, from near the poles to the equator
    (not nearer: Mitsuba's θ = acos d_y loses its precision there in float32)."""
    theta = np.concatenate([[0.03, np.pi - 0.03], np.linspace(0.1, np.pi - 0.1, 9)])
    u = np.array([0.0, 0.5 / width, 1 - 1e-4])
    tt, uu = np.meshgrid(theta, u)
    phi = 2 * np.pi * uu.ravel()
    local = np.stack([np.sin(phi) * np.sin(tt.ravel()), np.cos(tt.ravel()),
                      -np.cos(phi) * np.sin(tt.ravel())])
    special = np.asarray(to_world, np.float64)[:3, :3] @ local
    random = rng.normal(size=(3, 3000))
    d = np.concatenate([special, random], axis=1)
    return (d / np.linalg.norm(d, axis=0)).astype(np.float32)


CHUNK = 1 << 16


def _in_chunks(fn):
    """``fn`` of ``[3, N]`` directions, jitted and run on chunks of `CHUNK` (one program for
    every N), as a numpy array."""
    jitted = jax.jit(fn)

    def run(d):
        d = np.asarray(d, np.float32)
        n = d.shape[1]
        padded = np.pad(d, ((0, 0), (0, -n % CHUNK)), mode="edge")
        return np.concatenate([np.asarray(jitted(jnp.asarray(padded[:, i:i + CHUNK])))
                               for i in range(0, padded.shape[1], CHUNK)], axis=-1)[..., :n]
    return run


def _mitsuba_envmap(path):
    mi = _mitsuba()
    emitters = [e for e in mi.load_file(str(path)).emitters() if e.is_environment()]
    assert len(emitters) == 1
    return mi, emitters[0]


@pytest.mark.parametrize("name", MAPS)
def test_emitter_matches_mitsuba(tmp_path, name):
    shape, params = MAPS[name]
    rng = np.random.default_rng(7)
    write_exr(tmp_path / "map.exr", _image(shape, rng))
    scene = load(EMITTERS.replace("PARAMETERS", params), tmp_path)
    mi, emitter = _mitsuba_envmap(tmp_path / "scene.xml")
    lt, tris = scene.arrays.lights, scene.arrays.tris
    env_pmf = float(lt.env_pmf)
    assert 0.01 < env_pmf < 0.99
    radiance = _in_chunks(lambda d: lights.env_emission(lt, d))
    density = _in_chunks(lambda d: lights.env_emitter_pdf(lt, d) / lt.env_pmf)

    def reference(d):
        """Mitsuba's eval (si.wi = −d, towards the scene) and pdf_direction along ``d [3, N]``."""
        it, values, pdfs = mi.Interaction3f(), [], []
        for x in np.asarray(d, np.float64).T:
            si = mi.SurfaceInteraction3f()
            si.wi = mi.Vector3f(*(-x))
            values.append(np.array(emitter.eval(si)))
            ds = mi.DirectionSample3f()
            ds.d = mi.Vector3f(*x)
            pdfs.append(float(emitter.pdf_direction(it, ds)))
        return np.array(values).T, np.array(pdfs)

    def assert_matches(d, values, pdfs):
        np.testing.assert_allclose(radiance(d), values, rtol=1e-5, atol=1e-5 * values.max())
        np.testing.assert_allclose(density(d), pdfs, rtol=2e-4, atol=1e-6 * pdfs.max())

    width = shape[1]
    d = _directions(scene.description.env_map.to_world, width, rng)
    assert_matches(d, *reference(d))

    it, drawn = mi.Interaction3f(), []
    for u in rng.uniform(size=(1000, 2)):
        ds, weight = emitter.sample_direction(it, mi.Point2f(*u))
        drawn.append((np.array(ds.d), np.array(weight) * float(ds.pdf), float(ds.pdf)))
    assert_matches(np.array([x[0] for x in drawn], np.float32).T,
                   np.array([x[1] for x in drawn]).T, np.array([x[2] for x in drawn]))

    # jaxppg's samples: their radiance and density are its own along the sampled direction,
    # the first ones Mitsuba's, and they follow that density
    n = 4 * CHUNK
    u = jax.random.uniform(jax.random.key(2), (2, n))
    em = jax.jit(lights.sample_emitter)(lt, tris, jnp.zeros((3, n)), jnp.zeros(n), u)
    assert np.all(np.isinf(np.asarray(em.distance))) and not np.any(np.asarray(em.delta))
    direction, sampled, pdf = (np.asarray(x) for x in (em.direction, em.radiance, em.pdf))
    valid = pdf > 0
    np.testing.assert_allclose(pdf[valid] / env_pmf, density(direction)[valid], rtol=1e-3)
    np.testing.assert_allclose(sampled, radiance(direction), rtol=1e-4, atol=1e-5 * sampled.max())
    values, pdfs = reference(direction[:, :300])
    np.testing.assert_allclose(sampled[:, :300], values, rtol=1e-4, atol=1e-5 * values.max())
    p_value, integral = sphere_fit_pvalue(density, direction, valid)
    assert p_value > 1e-3 and abs(integral - 1) < 2e-3, (p_value, integral)

    # selection by power: π r² ∫ lum(L) dω against the area light's π lum(L_e) A
    dirs, dw = fine_grid(256, 512, 1)
    flux = np.sum(vecmath.luminance(radiance(dirs.reshape(3, -1))) * dw.ravel())
    r = 0.5 * np.linalg.norm(scene.bbox_max - scene.bbox_min)
    env_power = np.pi * r ** 2 * flux
    area_power = np.pi * vecmath.luminance(np.array([3.0, 2.0, 1.0])) * 1.0
    np.testing.assert_allclose(env_pmf, env_power / (env_power + area_power), rtol=1e-3)


# a sky (brighter above the horizon) with a sun of 2 × 2 texels (1/128 of the image)
SKY_SIZE = (16, 32)
SKY = """<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="5"/></integrator>
    <sensor type="perspective"><float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0, 1.5, 4.5" target="0, 0.5, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/>
            <rfilter type="box"/></film>
    </sensor>
    <emitter type="envmap"><string name="filename" value="sky.exr"/><float name="scale" value="1.5"/>
        <transform name="to_world"><rotate y="1" angle="70"/></transform></emitter>
    <shape type="rectangle">
        <transform name="to_world"><scale value="5"/><rotate x="1" angle="-90"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.45, 0.4"/></bsdf>
    </shape>
    <shape type="sphere"><point name="center" value="-0.7, 0.6, 0"/><float name="radius" value="0.6"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.2, 0.5, 0.8"/></bsdf>
    </shape>
    <shape type="sphere"><point name="center" value="0.7, 0.6, 0"/><float name="radius" value="0.6"/>
        <bsdf type="roughconductor"><string name="material" value="Cu"/>
            <string name="distribution" value="ggx"/><float name="alpha" value="0.2"/></bsdf>
    </shape>
</scene>"""


def _sky(path):
    height, width = SKY_SIZE
    v = (np.arange(height)[:, None, None] + 0.5) / height
    pixels = np.broadcast_to(0.5 * np.concatenate([0.3 + 0.4 * v, 0.4 + 0.3 * v, 0.9 - 0.3 * v], -1),
                             (height, width, 3)).copy()
    pixels[height // 2:] *= 0.2
    pixels[4:6, 9:11] = [120.0, 105.0, 90.0]
    write_exr(path, pixels)


# (integrator, nee): jaxppg's spp, Mitsuba's, slow
RENDERS = {("path", "always"): (1024, 2048, False), ("path", "never"): (16384, 32768, True),
           ("ppg", "always"): (1024, 4096, True)}


@pytest.mark.parametrize("integrator,nee", [pytest.param(*case, marks=[pytest.mark.slow] if slow else [])
                                            for case, (*_, slow) in RENDERS.items()])
def test_envmap_lit_scene_matches_mitsuba(tmp_path, integrator, nee):
    spp, mitsuba_spp, _ = RENDERS[integrator, nee]
    _sky(tmp_path / "sky.exr")
    path = tmp_path / "sky.xml"
    path.write_text(SKY)
    scene = jaxppg.load_scene(path)
    if integrator == "path":
        ours, var_ours, _ = render_with_variance(scene, spp, nee=nee)
    else:
        result = render_ppg(scene, parameters.resolve("improved"), spp=spp, nee=nee)
        ours, var_ours = result.image, result.variance
    ref, var_ref = mitsuba_render(path, mitsuba_spp)
    check = agreement(ours, var_ours, ref, var_ref)
    assert check.se_relative < 0.0025, f"too few samples for the 1 % test: {check}"
    assert check.ok and abs(check.mean_ratio - 1) < 0.01, str(check)


def test_parameters_and_defaults(tmp_path):
    write_exr(tmp_path / "sky.exr", np.ones((4, 8, 3)))
    d = load_quiet(write_scene(tmp_path, '<emitter type="envmap"><string name="filename" '
                                         'value="sky.exr"/></emitter>'))
    assert d.env_radiance is None
    assert (d.env_map.scale, d.env_map.mis_compensation) == (1.0, False)
    np.testing.assert_array_equal(d.env_map.to_world, np.eye(4))
    assert d.env_map.pixels.shape == (4, 8, 3)


@pytest.mark.parametrize("body, marker, fragment", [
    ('<emitter type="envmap">\n<float name="scale" value="2"/></emitter>', '<emitter',
     "missing parameter 'filename'"),
    ('<emitter type="envmap">\n<string name="filename" value="none.exr"/></emitter>', 'name="filename"',
     'image file "none.exr" not found'),
    ('<emitter type="envmap"><string name="filename" value="sky.exr"/>\n<float name="scale" '
     'value="-1"/></emitter>', 'name="scale"', "'scale' must not be negative"),
    ('<emitter type="envmap"><string name="filename" value="sky.exr"/>\n<transform name="to_world">'
     '<scale value="2"/></transform></emitter>', 'name="to_world"', "may only rotate and mirror"),
    ('<emitter type="envmap"><string name="filename" value="sky.exr"/>\n<float name="gamma" '
     'value="2"/></emitter>', 'name="gamma"', "unsupported parameter 'gamma'"),
    ('<emitter type="constant"/>\n<emitter type="envmap"><string name="filename" value="sky.exr"/>'
     '</emitter>', '<emitter type="envmap"', "only one environment emitter per scene"),
])
def test_loading_errors_name_the_line(tmp_path, body, marker, fragment):
    write_exr(tmp_path / "sky.exr", np.ones((4, 8, 3)))
    bad(tmp_path, body, marker, fragment)


def test_negative_texels_are_refused(tmp_path):
    write_exr(tmp_path / "sky.exr", -np.ones((4, 8, 3)))
    bad(tmp_path, '<emitter type="envmap">\n<string name="filename" value="sky.exr"/></emitter>',
        'name="filename"', "holds negative values")
