"""The scene on the device: triangles in BVH order, materials, emitters and the camera.

`build_scene` turns the host-side `SceneDescription` of `jaxppg.scene` into a `Scene`:
a pytree of device arrays (`Scene.arrays`, passed into jitted code) plus the static settings
(image size, sample count, integrator parameters) that shape the compiled program.
"""
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import accel
from . import bsdf, camera, lights


class Triangles(NamedTuple):
    p0: jnp.ndarray        # [3, T] first vertex
    e1: jnp.ndarray        # [3, T] p1 - p0
    e2: jnp.ndarray        # [3, T] p2 - p0
    ng: jnp.ndarray        # [3, T] unit geometric normal, e1 × e2 / |e1 × e2|
    n0: jnp.ndarray        # [3, T] shading normals at the vertices
    n1: jnp.ndarray
    n2: jnp.ndarray
    material: jnp.ndarray  # [T] int32 index into the material table
    radiance: jnp.ndarray  # [3, T] area emission (zeros for non-emissive triangles)
    flat: jnp.ndarray      # [] bool: all vertex normals equal the face normals (to 1e-6)


class SceneArrays(NamedTuple):
    accel: object
    tris: Triangles
    materials: object
    lights: lights.Lights
    camera: camera.Camera


@dataclass(frozen=True)
class Scene:
    """A loaded scene: device arrays plus the settings that the compiled renderer depends on."""
    description: object
    arrays: SceneArrays
    bbox_min: np.ndarray
    bbox_max: np.ndarray

    @property
    def width(self):
        return self.description.camera.width

    @property
    def height(self):
        return self.description.camera.height

    @property
    def num_triangles(self):
        return len(self.description.p0)


def _soa(a):
    return jnp.asarray(np.ascontiguousarray(np.asarray(a, np.float32).T))


def _flat(ng, n0, n1, n2, order, tolerance=1e-6):
    """Whether every shading normal is its triangle's face normal, so that the renderer can
    skip interpolating them (`geometry.surface_at`)."""
    return bool(all(np.abs(np.asarray(n, np.float64)[order] - ng).max(initial=0.0) <= tolerance
                    for n in (n0, n1, n2)))


def _placeholder_triangle(d):
    """A scene without shapes as one degenerate, black triangle (the accelerator leaves it
    out, so no ray hits it) with one diffuse material: every table keeps a row to gather."""
    zeros = np.zeros((1, 3), np.float32)
    return replace(d, p0=zeros, p1=zeros, p2=zeros, n0=zeros, n1=zeros, n2=zeros,
                   material=np.zeros(1, np.int32), emitter=np.full(1, -1, np.int32),
                   bsdfs=list(d.bsdfs) or [bsdf.Material("diffuse")])


def build_scene(description, accelerator="auto") -> Scene:
    """Build the ray-query accelerator (`accel.build_accel`: ``auto``, ``embree`` or ``bvh``)
    and the device arrays for a `SceneDescription`."""
    d = description if len(description.p0) else _placeholder_triangle(description)
    bvh, order = accel.build_accel(d.p0, d.p1, d.p2, accelerator)
    p0, p1, p2 = (np.asarray(v, np.float64)[order] for v in (d.p0, d.p1, d.p2))
    e1, e2 = p1 - p0, p2 - p0
    cross = np.cross(e1, e2)
    double_area = np.linalg.norm(cross, axis=1)
    ng = cross / np.maximum(double_area, 1e-30)[:, None]
    emitter = np.asarray(d.emitter)[order]
    radiance = np.zeros((len(order), 3))
    if len(d.area_radiance):
        radiance = np.where(emitter[:, None] >= 0, np.asarray(d.area_radiance)[np.maximum(emitter, 0)], 0.0)
    points = np.concatenate([p0, p1, p2])
    bbox_min, bbox_max = points.min(axis=0), points.max(axis=0)
    radius = 0.5 * float(np.linalg.norm(bbox_max - bbox_min))
    tris = Triangles(p0=_soa(p0), e1=_soa(e1), e2=_soa(e2), ng=_soa(ng),
                     n0=_soa(np.asarray(d.n0)[order]), n1=_soa(np.asarray(d.n1)[order]),
                     n2=_soa(np.asarray(d.n2)[order]),
                     material=jnp.asarray(np.asarray(d.material)[order], jnp.int32),
                     radiance=_soa(radiance), flat=jnp.asarray(_flat(ng, d.n0, d.n1, d.n2, order)))
    arrays = SceneArrays(accel=bvh, tris=tris, materials=bsdf.pack_materials(d.bsdfs),
                         lights=lights.make_lights(0.5 * double_area, radiance, d.env_radiance, radius),
                         camera=camera.make_camera(d.camera))
    return Scene(description=description, arrays=arrays, bbox_min=bbox_min, bbox_max=bbox_max)
