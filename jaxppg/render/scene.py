"""The scene on the device: triangles in BVH order, materials, emitters, the camera, media.

`build_scene` turns the host-side `SceneDescription` of `jaxppg.scene` into a `Scene`:
a pytree of device arrays (`Scene.arrays`, passed into jitted code) plus the static settings
(image size, sample count, integrator parameters) that shape the compiled program.
"""
import dataclasses
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import accel
from . import analytic, bsdf, camera, lights, texture
from .media import Media, pack as pack_media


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
    uv: jnp.ndarray | None  # [6, T] corner uvs u0 v0 u1 v1 u2 v2 (None in untextured scenes)


class SceneArrays(NamedTuple):
    accel: object
    tris: Triangles
    materials: object
    textures: texture.Textures | None
    analytic: analytic.Analytic | None
    lights: lights.Lights
    camera: camera.Camera
    media: Media | None = None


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
                   uv=np.zeros((1, 3, 2), np.float32),
                   material=np.zeros(1, np.int32), emitter=np.full(1, -1, np.int32),
                   bsdfs=list(d.bsdfs) or [bsdf.Material("diffuse")])


def _analytic_bounds(shapes):
    """``(min, max)`` [3] of the spheres and disks ``(kind, to_world, flip, …)``."""
    lows, highs = [], []
    for kind, to_world, flip, *_ in shapes:
        center, radius, *_ = analytic.describe(kind, to_world, flip)
        m = np.asarray(to_world, np.float64)[:3, :2]
        half = radius if kind == analytic.SPHERE else np.sqrt((m * m).sum(axis=1))
        lows.append(center - half)
        highs.append(center + half)
    return np.min(lows, axis=0), np.max(highs, axis=0)


def build_scene(description, accelerator="auto") -> Scene:
    """Build the ray-query accelerator (`accel.build_accel`: ``auto``, ``embree`` or ``bvh``)
    and the device arrays for a `SceneDescription`. The primitives are the triangles in the
    accelerator's order, then the analytic shapes (`analytic.Analytic.first` on)."""
    d = description if len(description.p0) else _placeholder_triangle(description)
    bvh, order = accel.build_accel(d.p0, d.p1, d.p2, accelerator)
    p0, p1, p2 = (np.asarray(v, np.float64)[order] for v in (d.p0, d.p1, d.p2))
    e1, e2 = p1 - p0, p2 - p0
    cross = np.cross(e1, e2)
    double_area = np.linalg.norm(cross, axis=1)
    ng = cross / np.maximum(double_area, 1e-30)[:, None]
    emitter = np.asarray(d.emitter)[order]
    material = np.asarray(d.material)[order]
    normals = [np.asarray(n, np.float64)[order] for n in (d.n0, d.n1, d.n2)]
    uv = np.asarray(d.uv, np.float64)[order].reshape(-1, 6)
    area = 0.5 * double_area
    bounds = []
    if len(description.p0):
        points = np.concatenate([p0, p1, p2])
        bounds.append((points.min(axis=0), points.max(axis=0)))
    shapes = d.analytic
    if shapes:
        bounds.append(_analytic_bounds(shapes))
        k = len(shapes)
        zeros = np.zeros((k, 3))
        p0, e1, e2, ng = (np.concatenate([a, zeros]) for a in (p0, e1, e2, ng))
        normals = [np.concatenate([n, zeros]) for n in normals]
        emitter = np.concatenate([emitter, [s[4] for s in shapes]])
        material = np.concatenate([material, [s[3] for s in shapes]])
        uv = np.concatenate([uv, np.tile([0.0, 0.0, 1.0, 0.0, 0.0, 1.0], (k, 1))])
        area = np.concatenate([area, [analytic.describe(*s[:3])[4] for s in shapes]])
    radiance = np.zeros((len(emitter), 3))
    if len(d.area_radiance):
        radiance = np.where(emitter[:, None] >= 0, np.asarray(d.area_radiance)[np.maximum(emitter, 0)], 0.0)
    bbox_min, bbox_max = (np.min([b[0] for b in bounds], axis=0), np.max([b[1] for b in bounds], axis=0)) \
        if bounds else (np.zeros(3), np.zeros(3))
    radius = 0.5 * float(np.linalg.norm(bbox_max - bbox_min))
    if shapes:
        extent = np.float32(max(np.abs(bbox_min).max(), np.abs(bbox_max).max()))
        bvh = dataclasses.replace(bvh, scene_scale=jnp.maximum(bvh.scene_scale, extent))
    tris = Triangles(p0=_soa(p0), e1=_soa(e1), e2=_soa(e2), ng=_soa(ng),
                     n0=_soa(normals[0]), n1=_soa(normals[1]), n2=_soa(normals[2]),
                     material=jnp.asarray(material, jnp.int32), radiance=_soa(radiance),
                     flat=jnp.asarray(_flat(ng[:len(order)], d.n0, d.n1, d.n2, order)), uv=None)
    textures = texture.pack(d.bsdfs)
    if textures is not None:
        tris = tris._replace(uv=_soa(uv))
    arrays = SceneArrays(accel=bvh, tris=tris, materials=bsdf.pack_materials(d.bsdfs),
                         textures=textures,
                         analytic=analytic.pack(shapes, len(order)) if shapes else None,
                         lights=lights.make_lights(area, radiance, d.env_radiance, radius,
                                                   d.delta_lights, d.env_map),
                         camera=camera.make_camera(d.camera),
                         media=pack_media(d.media, order, len(emitter)))
    return Scene(description=description, arrays=arrays, bbox_min=bbox_min, bbox_max=bbox_max)
