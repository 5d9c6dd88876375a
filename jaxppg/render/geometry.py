"""Surface interactions: what the path tracer knows about a ray's hit point."""
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import accel, backend, vecmath
from . import analytic


class Surface(NamedTuple):
    p: jnp.ndarray        # [3, N] hit position
    ng: jnp.ndarray       # [3, N] unit geometric normal (p0, p1, p2 counter-clockwise)
    ns: jnp.ndarray       # [3, N] unit shading normal (barycentric blend of vertex normals)
    prim: jnp.ndarray     # [N] triangle index (clamped to 0 on a miss; use `valid`)
    valid: jnp.ndarray    # [N] bool: the ray hit something


def surface_at(tris, hit) -> Surface:
    """Interpolate the hit of ``accel.intersect`` on triangles ``tris`` (a ``Triangles``).

    p = p0 + b1 e1 + b2 e2 (from barycentrics, more accurate than o + t d);
    ns = normalize((1 - b1 - b2) n0 + b1 n1 + b2 n2), or ng when the scene's vertex normals
    are all face normals (``tris.flat``: the same to float32 rounding, without 9 gathers).
    """
    valid = hit.prim >= 0
    prim = jnp.where(valid, hit.prim, 0)
    b1, b2 = hit.b1, hit.b2
    b0 = 1.0 - b1 - b2
    p0, e1, e2 = (backend.take(a, prim) for a in (tris.p0, tris.e1, tris.e2))
    p = p0 + b1 * e1 + b2 * e2
    ng = backend.take(tris.ng, prim)
    ns = jax.lax.cond(tris.flat, lambda *_: ng, _shading_normal, tris, prim, b0, b1, b2, ng)
    return Surface(p=p, ng=ng, ns=ns, prim=prim, valid=valid)


def closest_hit(arrays, o, d, tmax):
    """The closest hit with ``0 < t < tmax`` of rays ``o``, unit ``d`` among the scene's
    triangles (`accel.intersect`) and analytic shapes (`analytic.intersect`)."""
    hit = accel.intersect(arrays.accel, o, d, tmax)
    return hit if arrays.analytic is None else analytic.intersect(arrays.analytic, o, d, hit)


def occluded(arrays, o, d, tmax):
    """``bool [N]``: a triangle or an analytic shape is hit with ``0 < t < tmax``."""
    blocked = accel.occluded(arrays.accel, o, d, tmax)
    if arrays.analytic is None:
        return blocked
    return blocked | analytic.occluded(arrays.analytic, o, d, jnp.asarray(tmax, jnp.float32))


def surface(arrays, hit, o, d) -> Surface:
    """`surface_at` for `closest_hit`'s ``hit`` of rays ``o, d``, with the position and
    normals (shading = geometric) of analytic shapes where they were hit."""
    s = surface_at(arrays.tris, hit)
    if arrays.analytic is None:
        return s

    def on_analytic(s):
        p, n = analytic.surface(arrays.analytic, hit.prim, o, d, hit.t)
        shape = hit.prim >= arrays.analytic.first
        pick = lambda new, old: jnp.where(shape, new, old)
        return s._replace(p=pick(p, s.p), ng=pick(n, s.ng), ns=pick(n, s.ns))
    return jax.lax.cond(jnp.any(hit.prim >= arrays.analytic.first), on_analytic, lambda s: s, s)


def _shading_normal(tris, prim, b0, b1, b2, ng):
    n0, n1, n2 = (backend.take(a, prim) for a in (tris.n0, tris.n1, tris.n2))
    ns = vecmath.normalize(b0 * n0 + b1 * n1 + b2 * n2)
    return jnp.where(vecmath.dot(ns, ns) > 0, ns, ng)


# Mitsuba 3's RayEpsilon<float> (1500 float32 ulps of 1) and ShadowEpsilon (10 of those):
# the same offsets decide the same grazing and edge cases (e.g. how much of a closed light's
# inward emission leaks past its edges to NEE's shadow rays).
RAY_EPSILON = 1500 * 2.0 ** -24
SHADOW_EPSILON = 10 * RAY_EPSILON


def offset_floor(scene_scale):
    """The length below which `spawn`'s offset stops shrinking with |p|: min(1, scene_scale),
    ``scene_scale`` the largest |coordinate| of the scene's vertices. Mitsuba's offset uses 1,
    which a scene whose coordinates reach 1 keeps; a smaller scene gets its own size, so that
    its offsets shrink with it (at 1 in a scene of size 10⁻³ they would be 4 % of the scene and
    leap over its gaps, such as a light 10⁻⁵ below the ceiling)."""
    return jnp.minimum(1.0, scene_scale)


def spawn(p, ng, direction, floor=1.0):
    """Ray origin for leaving ``p`` along ``direction``: p pushed off the surface along ±ng
    by (floor + max|p_i|) · `RAY_EPSILON`, above the float32 error of p (with floor 1,
    Mitsuba's ``offset_p``; the path tracer passes the scene's `offset_floor`)."""
    scale = (floor + vecmath.max3(jnp.abs(p))) * RAY_EPSILON
    side = jnp.where(vecmath.dot(ng, direction) >= 0, 1.0, -1.0)
    return p + (side * scale) * ng


def shadow_ray(p, ng, direction, target, distance, floor=1.0):
    """Origin, direction and ``tmax`` of the ray from ``p`` (pushed off by `spawn` with
    ``floor``) to the point ``target`` at ``distance`` along ``direction``; aimed from the
    pushed origin so that it reaches ``target`` at its full length, and stopped
    `SHADOW_EPSILON` (relative) short of it, as Mitsuba's ``spawn_ray_to``.
    ``distance = inf`` (an environment) keeps ``direction``."""
    origin = spawn(p, ng, direction, floor)
    finite = jnp.isfinite(distance)
    to_target = jnp.where(finite, target - origin, direction)
    length = jnp.sqrt(vecmath.dot(to_target, to_target))
    aimed = to_target / jnp.where(length > 0, length, 1.0)
    return origin, aimed, jnp.where(finite, length * (1.0 - SHADOW_EPSILON), jnp.inf)
