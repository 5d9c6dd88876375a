"""Analytic shapes: Mitsuba 3's ``sphere`` and ``disk``, intersected exactly (no tessellation).

A sphere has centre c and radius r (Mitsuba's: c = to_world · 0, r = |to_world · x̂|, a
mirroring to_world flipping its normals); its outward normal is (p − c) / r and its uv
(φ / 2π, θ / π) of the hit in object space. A disk is the unit disk of the object's z = 0
plane under any affine to_world, with normal to_world⁻ᵀ ẑ and uv (ρ, φ / 2π) in object space.
``flip_normals`` turns either normal.

The shapes take the primitive ids that follow the triangles' (`Analytic.first` + k), so that
the per-primitive tables (material, emission, emitter selection) hold a row for each; a hit
on one carries its uv in the `accel.Hit`'s (b1, b2).
"""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import backend, vecmath
from ..accel import Hit
from . import warp

SPHERE, DISK = 0, 1


class Analytic(NamedTuple):
    """K analytic shapes on the device."""
    first: jnp.ndarray      # [] int32: the primitive id of shape 0
    kind: jnp.ndarray       # [K] int32, `SPHERE` or `DISK`
    to_object: jnp.ndarray  # [12, K] world → object affine map, row-major 3 × 4
    to_world: jnp.ndarray   # [12, K] its inverse
    center: jnp.ndarray     # [3, K] sphere centre (disk: its centre)
    radius: jnp.ndarray     # [K] sphere radius
    normal: jnp.ndarray     # [3, K] disk normal
    sign: jnp.ndarray       # [K] +1, or −1 where the normals are flipped
    area: jnp.ndarray       # [K] surface area


def describe(kind, to_world, flip):
    """``(center, radius, normal, sign, area)`` of a sphere or disk (host, float64) from its
    ``to_world`` [4, 4] and ``flip_normals``, with Mitsuba 3's conventions; a disk whose
    to_world is singular has area 0."""
    m = np.asarray(to_world, np.float64)
    linear, center = m[:3, :3], m[:3, 3]
    if kind == SPHERE:
        radius = float(np.linalg.norm(linear[:, 0]))
        mirrored = np.linalg.det(linear) < 0
        return center, radius, np.zeros(3), -1.0 if flip != mirrored else 1.0, 4 * np.pi * radius ** 2
    du, dv = linear[:, 0], linear[:, 1]
    if not abs(np.linalg.det(linear)) > 0:     # singular: no normal, nothing to intersect
        return center, 0.0, np.zeros(3), 1.0, 0.0
    normal = np.linalg.inv(linear).T @ np.array([0.0, 0.0, 1.0])
    normal /= np.linalg.norm(normal)
    area = np.pi * np.linalg.norm(np.cross(du, dv))
    return center, 0.0, normal * (-1.0 if flip else 1.0), 1.0, area


def pack(shapes, first) -> Analytic:
    """The device table of ``shapes`` (each ``(kind, to_world, flip, …)``), whose primitive
    ids start at ``first``."""
    rows = [describe(*s[:3]) for s in shapes]
    to_object = [np.linalg.inv(np.asarray(s[1], np.float64))[:3].reshape(12) for s in shapes]
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float64), jnp.float32)
    return Analytic(first=jnp.asarray(first, jnp.int32),
                    kind=jnp.asarray(np.array([s[0] for s in shapes], np.int32)),
                    to_object=f32(np.array(to_object).T),
                    to_world=f32(np.array([np.asarray(s[1], np.float64)[:3].reshape(12)
                                           for s in shapes]).T),
                    center=f32(np.array([r[0] for r in rows]).T),
                    radius=f32([r[1] for r in rows]), normal=f32(np.array([r[2] for r in rows]).T),
                    sign=f32([r[3] for r in rows]), area=f32([r[4] for r in rows]))


def _affine(m, p, translate=True):
    """The 3 × 4 row-major map ``m [12, ...]`` applied to ``p [3, N]`` (without its
    translation for a direction)."""
    rows = [m[4 * i] * p[0] + m[4 * i + 1] * p[1] + m[4 * i + 2] * p[2] for i in range(3)]
    return jnp.stack([r + m[4 * i + 3] if translate else r for i, r in enumerate(rows)])


def _quadratic(b, c):
    """Roots x0 ≤ x1 of x² + b x + c = 0 in the cancellation-free form, and whether real."""
    disc = b * b - 4.0 * c
    q = -0.5 * (b + jnp.where(b < 0, -1.0, 1.0) * jnp.sqrt(jnp.maximum(disc, 0.0)))
    x0p, x1p = q, c / jnp.where(q != 0, q, 1.0)
    return jnp.minimum(x0p, x1p), jnp.maximum(x0p, x1p), disc >= 0


def _sphere_t(center, radius, o, d, tmax):
    """Distance to the sphere along unit ``d``, inf where it misses within (0, tmax): the
    quadratic solved about the ray's point closest to the centre, as Mitsuba 3 does."""
    plane_t = -vecmath.dot(o - center, d)
    offset = o + plane_t * d - center
    near, far, real = _quadratic(2.0 * vecmath.dot(offset, d),
                                 vecmath.dot(offset, offset) - radius * radius)
    near, far = near + plane_t, far + plane_t
    t = jnp.where(near > 0, near, far)
    return jnp.where(real & (t > 0) & (t < tmax), t, jnp.inf)


def _disk_t(to_object, o, d, tmax):
    """Distance to the disk along ``d``, inf where it misses within (0, tmax)."""
    lo, ld = _affine(to_object, o), _affine(to_object, d, translate=False)
    t = -lo[2] / jnp.where(ld[2] != 0, ld[2], jnp.inf)
    x, y = lo[0] + t * ld[0], lo[1] + t * ld[1]
    return jnp.where((t > 0) & (t < tmax) & (x * x + y * y <= 1.0), t, jnp.inf)


def _shape_t(a, k, o, d, tmax):
    """Distance to shape ``k`` along unit ``d``, inf where it misses within (0, tmax)."""
    sphere = _sphere_t(a.center[:, k, None], a.radius[k], o, d, tmax)
    return jnp.where(a.kind[k] == SPHERE, sphere, _disk_t(a.to_object[:, k, None], o, d, tmax))


def intersect(a: Analytic, o, d, hit: Hit) -> Hit:
    """``hit`` (the triangles' closest hit of rays ``o``, unit ``d``) replaced where an
    analytic shape is closer, with the shape's uv as (b1, b2)."""
    def step(k, best):
        t, prim = best
        t_k = _shape_t(a, k, o, d, t)
        closer = t_k < t
        return jnp.where(closer, t_k, t), jnp.where(closer, a.first + k, prim)
    t, prim = jax.lax.fori_loop(0, a.kind.shape[0], step, (hit.t, hit.prim))
    return _uv(a, o, d, hit._replace(t=t, prim=prim))


def _uv(a, o, d, hit):
    """``hit`` with the uv of an analytic hit in (b1, b2) (skipped when no ray hit one)."""
    def with_uv(hit):
        k = jnp.clip(hit.prim - a.first, 0, a.kind.shape[0] - 1)
        local = _affine(backend.take(a.to_object, k), surface(a, hit.prim, o, d, hit.t)[0])
        sphere = backend.take(a.kind, k) == SPHERE
        phi = jnp.arctan2(local[1], local[0]) * (0.5 / jnp.pi)
        phi = jnp.where(phi < 0, phi + 1.0, phi)
        length = jnp.sqrt(vecmath.dot(local, local))
        theta = jnp.arccos(jnp.clip(local[2] / jnp.where(length > 0, length, 1.0), -1.0, 1.0))
        u = jnp.where(sphere, phi, jnp.sqrt(local[0] ** 2 + local[1] ** 2))
        v = jnp.where(sphere, theta / jnp.pi, phi)
        analytic = hit.prim >= a.first
        return hit._replace(b1=jnp.where(analytic, u, hit.b1), b2=jnp.where(analytic, v, hit.b2))
    return jax.lax.cond(jnp.any(hit.prim >= a.first), with_uv, lambda h: h, hit)


def occluded(a: Analytic, o, d, tmax):
    """``bool [N]``: some analytic shape is hit with ``0 < t < tmax``."""
    def step(k, blocked):
        return blocked | jnp.isfinite(_shape_t(a, k, o, d, tmax))
    return jax.lax.fori_loop(0, a.kind.shape[0], step, jnp.zeros(tmax.shape, bool))


def surface(a: Analytic, prim, o, d, t):
    """``(p, n) [3, N]`` at analytic hits ``prim`` (≥ `Analytic.first`) at ``t`` along the
    rays: a sphere's hit re-projected onto it, p = c + r n, n = ±(o + t d − c) / |…|; a
    disk's p = o + t d with its normal."""
    k = jnp.clip(prim - a.first, 0, a.kind.shape[0] - 1)
    center, radius, sign = backend.take(a.center, k), backend.take(a.radius, k), backend.take(a.sign, k)
    along = o + t * d
    radial = vecmath.normalize(along - center)
    sphere = backend.take(a.kind, k) == SPHERE
    p = jnp.where(sphere, center + radius * radial, along)
    n = jnp.where(sphere, sign * radial, backend.take(a.normal, k))
    return p, n


# Mitsuba 3's RayEpsilon: a point this close (relative) to a sphere counts as inside it
_INSIDE = 1500 * 2.0 ** -24
# below sin²(1.5°) the cone's cos θ comes from its Taylor series (no cancellation)
_SMALL_CONE = 0.00068523


def _cone(center, radius, p):
    """``(cos θ_max, outside)`` of the cone that a sphere subtends at ``p``."""
    to_center = center - p
    dist2 = vecmath.dot(to_center, to_center)
    sin2 = radius * radius / jnp.maximum(dist2, 1e-30)
    return jnp.sqrt(jnp.maximum(1.0 - sin2, 0.0)), sin2, dist2


def sample_point(a: Analytic, k, p, u):
    """A point on emitting shapes ``k [N]`` (indices into ``a``) for next-event estimation at
    ``p [3, N]``, uniforms ``u [2, N]``: ``(q, n, pdf)`` with the point q, the shape's normal
    n there and the solid-angle density of the direction p → q given the shape.

    A sphere seen from outside is sampled uniformly in the cone it subtends (as Mitsuba 3
    does), pdf 1 / (2π (1 − cos θ_max)); from inside, and a disk always, uniformly by area,
    pdf d² / (A |cos θ_q|)."""
    center, radius, sign = backend.take(a.center, k), backend.take(a.radius, k), backend.take(a.sign, k)
    sphere = backend.take(a.kind, k) == SPHERE
    cos_max, sin2_max, dist2 = _cone(center, radius, p)
    outside = sphere & (dist2 > jnp.square(radius * (1.0 + jnp.where(sign < 0, 1.0, -1.0) * _INSIDE)))
    # the cone: θ from the axis towards the centre, then the sphere point it aims at
    sin2 = jnp.where(sin2_max > _SMALL_CONE, 1.0 - jnp.square(1.0 + (cos_max - 1.0) * u[0]),
                     sin2_max * u[0])
    cos_t = jnp.sqrt(jnp.maximum(1.0 - sin2, 0.0))
    inv_sin_max = 1.0 / jnp.sqrt(jnp.maximum(sin2_max, 1e-30))
    cos_alpha = sin2 * inv_sin_max + cos_t * jnp.sqrt(jnp.maximum(1.0 - sin2 * inv_sin_max ** 2, 0.0))
    axis = (p - center) / jnp.sqrt(jnp.maximum(dist2, 1e-30))
    s, t = vecmath.orthonormal_basis(axis)
    ring = warp.ring(cos_alpha, u[1])
    cone_dir = ring[0] * s + ring[1] * t + ring[2] * axis
    # by area: a sphere's uniform direction, a disk's uniform point (r = √u₀)
    sphere_dir = warp.uniform_sphere(u)
    cos_phi, sin_phi = backend.sincos_2pi(u[1])
    r = jnp.sqrt(u[0])
    disk_local = jnp.stack([r * cos_phi, r * sin_phi, jnp.zeros_like(r)])
    disk_q = _affine(backend.take(a.to_world, k), disk_local)
    radial = jnp.where(outside, cone_dir, sphere_dir)
    q = jnp.where(sphere, center + radius * radial, disk_q)
    n = jnp.where(sphere, sign * radial, backend.take(a.normal, k))
    to_q = q - p
    d2 = vecmath.dot(to_q, to_q)
    cos_q = jnp.abs(vecmath.dot(n, to_q)) / jnp.sqrt(jnp.maximum(d2, 1e-30))
    by_area = d2 / (backend.take(a.area, k) * jnp.maximum(cos_q, 1e-30))
    cone_pdf = 1.0 / (2.0 * jnp.pi * jnp.maximum(1.0 - cos_max, 1e-30))
    return q, n, jnp.where(outside, cone_pdf, jnp.where(cos_q > 0, by_area, 0.0))


def direction_pdf(a: Analytic, k, p, q, n):
    """The density `sample_point` gives the direction from ``p`` to the point ``q`` (normal
    ``n``) on shapes ``k``: as Mitsuba 3's ``pdf_direction``, the cone's where p is outside
    the sphere (sin θ_max < 1 − ε), else by area."""
    center, radius = backend.take(a.center, k), backend.take(a.radius, k)
    sphere = backend.take(a.kind, k) == SPHERE
    cos_max, sin2_max, _ = _cone(center, radius, p)
    cone = sphere & (sin2_max < jnp.square(1.0 - 2.0 ** -24))
    to_q = q - p
    d2 = vecmath.dot(to_q, to_q)
    cos_q = jnp.abs(vecmath.dot(n, to_q)) / jnp.sqrt(jnp.maximum(d2, 1e-30))
    by_area = d2 / (backend.take(a.area, k) * jnp.maximum(cos_q, 1e-30))
    return jnp.where(cone, 1.0 / (2.0 * jnp.pi * jnp.maximum(1.0 - cos_max, 1e-30)),
                     jnp.where(cos_q > 0, by_area, 0.0))
