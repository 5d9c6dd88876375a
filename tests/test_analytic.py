"""Analytic spheres and disks: per-ray closest hits, distances, normals and uvs against
Mitsuba 3's own ``ray_intersect`` on the same scene (rays from outside and inside, aimed at
the silhouettes too), occlusion, and loader errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxppg
from jaxppg.errors import SceneError
from jaxppg.render import geometry, lights

mi = pytest.importorskip("mitsuba")
mi.set_variant("scalar_rgb")

SHAPES = """
  <shape type="sphere"><point name="center" x="-0.6" y="0.5" z="0.1"/><float name="radius" value="0.5"/></shape>
  <shape type="sphere"><transform name="to_world"><rotate x="0.6" y="0.8" angle="40"/><scale value="0.4"/>
    <translate x="0.7" y="0.4" z="-0.2"/></transform></shape>
  <shape type="sphere"><float name="radius" value="0.3"/><boolean name="flip_normals" value="true"/>
    <transform name="to_world"><scale x="-1" y="1" z="1"/><translate y="1.4"/></transform></shape>
  <shape type="disk"><transform name="to_world"><scale x="3" y="2"/><rotate x="1" angle="-90"/></transform></shape>
  <shape type="disk"><boolean name="flip_normals" value="true"/>
    <transform name="to_world"><matrix value="0.5 0.3 0 0.2  0 0.1 0.8 1.5  0.4 -0.6 0.1 -0.8  0 0 0 1"/></transform></shape>
  <shape type="rectangle"><transform name="to_world"><translate z="-2"/></transform></shape>
"""


def _scene(tmp_path, shapes=SHAPES):
    path = tmp_path / "analytic.xml"
    path.write_text(f"""<scene version="3.0.0">
  <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
    <integer name="height" value="4"/><rfilter type="box"/></film></sensor>{shapes}
</scene>""")
    return path


def _rays(n, rng):
    """Origins around and inside the shapes, aimed at random points near them."""
    origin = rng.uniform([-2.5, -1.0, -2.5], [2.5, 2.5, 2.5], size=(n, 3))
    origin[: n // 8] = [-0.6, 0.5, 0.1] + rng.normal(scale=0.2, size=(n // 8, 3))  # inside
    target = rng.uniform([-1.5, -0.2, -1.0], [1.5, 1.8, 1.0], size=(n, 3))
    d = target - origin
    return origin, d / np.linalg.norm(d, axis=1, keepdims=True)


@jax.jit
def _query(arrays, o, d):
    hit = geometry.closest_hit(arrays, o, d, jnp.full(o.shape[1], jnp.inf))
    s = geometry.surface(arrays, hit, o, d)
    blocked = geometry.occluded(arrays, o, d, jnp.where(hit.prim >= 0, 0.999 * hit.t, jnp.inf))
    return hit, s, blocked


def test_hits_match_mitsuba(tmp_path):
    path = _scene(tmp_path)
    scene = jaxppg.load_scene(path)
    origin, direction = _rays(4000, np.random.default_rng(5))
    hit, s, blocked = _query(scene.arrays, jnp.asarray(origin.T, jnp.float32),
                             jnp.asarray(direction.T, jnp.float32))
    t, prim, uv = np.asarray(hit.t), np.asarray(hit.prim), np.stack([hit.b1, hit.b2], 1)
    first = int(scene.arrays.analytic.first)
    theirs = mi.load_file(str(path))
    misses = mismatches = 0
    for i, (o, d) in enumerate(zip(origin, direction)):
        si = theirs.ray_intersect(mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d)))
        if not si.is_valid():
            misses += 1
            mismatches += prim[i] >= 0
            continue
        if prim[i] < 0 or abs(t[i] - si.t) > 1e-4 * max(1.0, si.t):
            mismatches += 1      # a grazing ray may hit in one renderer and not the other
            continue
        np.testing.assert_allclose(np.asarray(s.ng)[:, i], np.array(si.n), atol=2e-4)
        np.testing.assert_allclose(np.asarray(s.p)[:, i], np.array(si.p), atol=2e-4)
        if prim[i] >= first:
            got, want = uv[i], np.array(si.uv)
            if np.array(si.n)[1] ** 2 < 0.999 or "sphere" not in str(si.shape):  # φ undefined at the poles
                wrapped = np.abs(got - want)
                wrapped[1 if "disk" in str(si.shape) else 0] %= 1.0
                assert np.all(np.minimum(wrapped, 1 - wrapped) < 2e-3), (i, got, want, str(si.shape))
    assert 0.1 < misses / len(origin) < 0.9
    assert mismatches <= 2, mismatches
    # a ray stopped just short of its closest hit is unoccluded
    assert not np.asarray(blocked)[prim >= 0].any()


def test_occlusion_matches_mitsuba(tmp_path):
    path = _scene(tmp_path)
    scene = jaxppg.load_scene(path)
    rng = np.random.default_rng(11)
    origin, direction = _rays(2000, rng)
    tmax = rng.uniform(0.1, 4.0, size=len(origin))
    blocked = jax.jit(geometry.occluded)(scene.arrays, jnp.asarray(origin.T, jnp.float32),
                                         jnp.asarray(direction.T, jnp.float32),
                                         jnp.asarray(tmax, jnp.float32))
    theirs = mi.load_file(str(path))
    def mitsuba_test(o, d, m):
        ray = mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d))
        ray.maxt = float(m)
        return bool(theirs.ray_test(ray))
    want = np.array([mitsuba_test(*r) for r in zip(origin, direction, tmax)])
    assert (np.asarray(blocked) != want).sum() <= 2
    assert 0.1 < want.mean() < 0.9


@pytest.mark.parametrize("xml,message", [
    ('<shape type="sphere"><float name="radius" value="0"/></shape>', "degenerate"),
    ('<shape type="disk"><transform name="to_world"><scale x="0"/></transform></shape>', "degenerate"),
    ('<shape type="sphere"><float name="radius" value="1e30"/></shape>', "larger than"),
    ('<shape type="sphere"><string name="filename" value="x.obj"/></shape>', "unsupported parameter 'filename'"),
    ('<shape type="sphere"><rgb name="center" value="1"/></shape>', "wrong type"),
])
def test_bad_analytic_shapes_are_refused(tmp_path, xml, message):
    with pytest.raises(SceneError, match=message):
        jaxppg.load_scene(_scene(tmp_path, xml))


def test_sphere_with_nonuniform_scale_warns(tmp_path):
    xml = '<shape type="sphere"><transform name="to_world"><scale x="1" y="2" z="1"/></transform></shape>'
    with pytest.warns(UserWarning, match="non-uniformly"):
        jaxppg.load_scene(_scene(tmp_path, xml))


IRRADIANCE_CASES = {
    # emitter XML, point, normal, closed-form irradiance / L
    "sphere_outside": ('<shape type="sphere"><point name="center" x="0" y="2" z="0"/>'
                       '<float name="radius" value="0.5"/>', (0.0, 0.0, 0.0), (0, 1, 0),
                       np.pi * 0.25 / 4.0),                            # π sin²α, sin α = r / d
    "sphere_inside": ('<shape type="sphere"><float name="radius" value="3"/>'
                      '<boolean name="flip_normals" value="true"/>', (0.4, -1.0, 0.7), (0, 0, 1),
                      np.pi),                                          # a uniformly glowing sky
    "disk_on_axis": ('<shape type="disk"><transform name="to_world"><scale value="0.8"/>'
                     '<rotate x="1" angle="90"/><translate y="1.5"/></transform>',
                     (0.0, 0.0, 0.0), (0, 1, 0), np.pi * 0.64 / (1.5 ** 2 + 0.64)),
}


@pytest.mark.parametrize("case", list(IRRADIANCE_CASES))
def test_nee_on_analytic_lights_gives_closed_form_irradiance(tmp_path, case):
    """NEE's estimate of the irradiance from an analytic area light, Σ L cos / pdf over its
    samples, is the closed form (sphere seen from outside: cone sampling; from inside and
    disks: area sampling), and a ray towards each sample hits the light where
    `hit_emitter_pdf` gives the sampled density back."""
    xml, point, normal, expected = IRRADIANCE_CASES[case]
    path = _scene(tmp_path, xml + '<emitter type="area"><rgb name="radiance" value="2"/></emitter></shape>')
    arrays = jaxppg.load_scene(path).arrays
    n = 1 << 17
    keys = jax.random.split(jax.random.key(1), 2)
    p = jnp.broadcast_to(jnp.asarray(point, jnp.float32)[:, None], (3, n))
    em = lights.sample_emitter(arrays.lights, arrays.tris, p, jax.random.uniform(keys[0], (n,)),
                               jax.random.uniform(keys[1], (2, n)), arrays.analytic)
    cos = np.maximum(np.asarray(em.direction).T @ np.asarray(normal, np.float64), 0.0)
    pdf = np.asarray(em.pdf)
    terms = np.where(pdf > 0, np.asarray(em.radiance)[0] * cos / np.where(pdf > 0, pdf, 1.0), 0.0)
    estimate, se = terms.mean(), terms.std() / np.sqrt(n)
    assert abs(estimate - 2.0 * expected) < 5 * se + 1e-6, (estimate, 2.0 * expected, se)
    assert se < 0.01 * 2.0 * expected        # the test resolves a 5 % error at 5σ
    hit = geometry.closest_hit(arrays, p, em.direction, jnp.full((n,), jnp.inf))
    s = geometry.surface(arrays, hit, p, em.direction)
    reached = np.asarray(s.valid & (jnp.abs(hit.t - em.distance) < 1e-3 * em.distance)) & (pdf > 0)
    assert reached.mean() > 0.9
    back = np.asarray(lights.hit_emitter_pdf(arrays.lights, s, em.direction, hit.t, arrays.analytic))
    np.testing.assert_allclose(back[reached], pdf[reached], rtol=2e-3)
