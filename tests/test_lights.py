"""Area lights: what next-event estimation samples is what a ray that hits the light finds.

For a point drawn by `lights.sample_emitter`, the ray from the shading point along the drawn
direction hits that point; there `hit_emission` must give the sampled radiance and
`hit_emitter_pdf` the sampled density (one definition of the side a light emits from, and of
its solid-angle density, for NEE and for MIS). The lights face every way: a mirroring
``to_world`` (which turns the winding, not the emitting side), ``flip_normals``, a smooth
mesh (shading normals away from the face normals) and a mesh with ``face_normals``.
"""
import jax
import jax.numpy as jnp
import numpy as np

from estimates import load
from jaxppg import accel
from jaxppg.render import geometry, lights

SMOOTH_SPHERE = "\n".join(
    [f"v {x} {y} {z}" for x, y, z in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]
    + [f"vn {x} {y} {z}" for x, y, z in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]
    + [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in
       [(1, 3, 5), (3, 2, 5), (2, 4, 5), (4, 1, 5), (3, 1, 6), (2, 3, 6), (4, 2, 6), (1, 4, 6)]]) + "\n"

LIGHTS = """<scene version="3.0.0">
  <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
    <integer name="height" value="4"/><rfilter type="box"/></film></sensor>
  <shape type="rectangle">
    <transform name="to_world"><scale x="-0.3" y="0.2" z="1"/><rotate x="1" angle="-90"/><translate y="-0.6"/></transform>
    <emitter type="area"><rgb name="radiance" value="2, 3, 4"/></emitter>
  </shape>
  <shape type="rectangle">
    <boolean name="flip_normals" value="true"/>
    <transform name="to_world"><scale value="0.25"/><rotate y="1" angle="60"/><translate x="0.7"/></transform>
    <emitter type="area"><rgb name="radiance" value="5, 1, 1"/></emitter>
  </shape>
  <shape type="obj">
    <string name="filename" value="octahedron.obj"/>
    <transform name="to_world"><scale x="-0.2" y="0.3" z="0.25"/><translate x="-0.6" y="0.4"/></transform>
    <emitter type="area"><rgb name="radiance" value="1, 2, 1"/></emitter>
  </shape>
  <shape type="obj">
    <string name="filename" value="octahedron.obj"/>
    <boolean name="face_normals" value="true"/>
    <transform name="to_world"><scale value="0.15"/><translate z="-0.7"/></transform>
    <emitter type="area"><rgb name="radiance" value="1, 1, 3"/></emitter>
  </shape>
</scene>"""


def test_nee_samples_what_a_ray_to_the_light_finds(tmp_path):
    (tmp_path / "octahedron.obj").write_text(SMOOTH_SPHERE)
    scene = load(LIGHTS, tmp_path)
    arrays = scene.arrays
    n = 20000
    keys = jax.random.split(jax.random.key(3), 3)
    p = jax.random.uniform(keys[0], (3, n), minval=-1.0, maxval=1.0)
    em = lights.sample_emitter(arrays.lights, arrays.tris, p, jax.random.uniform(keys[1], (n,)),
                               jax.random.uniform(keys[2], (2, n)))
    hit = accel.intersect(arrays.accel, p, em.direction, jnp.full((n,), jnp.inf))
    surface = geometry.surface_at(arrays.tris, hit)
    # the lanes whose ray reaches the sampled point unoccluded (and not grazing it)
    reached = np.asarray(surface.valid & (jnp.abs(hit.t - em.distance) < 1e-4 * em.distance)
                         & (jnp.abs(geometry.vecmath.dot(surface.ns, em.direction)) > 0.05))
    assert reached.mean() > 0.5
    emitted = np.asarray(lights.hit_emission(arrays.lights, arrays.tris, surface, em.direction))
    pdf = np.asarray(lights.hit_emitter_pdf(arrays.lights, surface, em.direction, hit.t))
    sampled_radiance, sampled_pdf = np.asarray(em.radiance), np.asarray(em.pdf)
    front = sampled_pdf > 0
    # the rectangles are one-sided: points behind them draw samples that face away
    assert 0.05 < (~front[reached]).mean() < 0.5
    np.testing.assert_array_equal(emitted[:, reached] > 0, sampled_radiance[:, reached] > 0)
    np.testing.assert_allclose(emitted[:, reached], sampled_radiance[:, reached], rtol=1e-6)
    # the same density, but for rays that land on the neighbouring face at an edge of the
    # faceted mesh (a few in 10⁴)
    both = reached & front
    assert np.isclose(pdf[both], sampled_pdf[both], rtol=1e-3).mean() > 0.999
