"""Emitters: one-sided area lights on triangles and the constant environment.

Next-event estimation picks one emitter with probability proportional to its power
(area triangle: π · lum(L_e) · area; environment: π · lum(L_env) · 4π r² with r the radius of
the scene's bounding sphere, the flux it sends into that sphere), then a point uniformly on
the triangle or a direction uniformly on the sphere. Densities are in solid angle at the
shading point: for a triangle, ``pmf / area · d² / |cos θ_light|``.

As in Mitsuba 3, an area light's side and ``cos θ_light`` are those of its *shading* normal
at the emitting point (``PositionSample3f.n``: a rectangle's transformed +z, a mesh's
interpolated vertex normal, the face normal of a mesh without normals), both when NEE samples
the point and when a ray hits it, so a mirroring ``to_world`` (which turns the winding, hence
the geometric normal, but not the shading normal) leaves the light facing the same way.
"""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import vecmath
from . import warp

# up to this many emitter triangles the selection compares against every cdf entry at once
COMPARE_ALL_EMITTERS = 32


class Lights(NamedTuple):
    tri: jnp.ndarray            # [L] int32 emissive triangle ids (L >= 1; padded with pmf 0)
    cdf: jnp.ndarray            # [L] inclusive cdf of the triangle selection, ending at 1 - env_pmf
    pmf_per_area: jnp.ndarray   # [T] selection probability / area (0 for non-emissive triangles)
    env_radiance: jnp.ndarray   # [3] constant environment radiance (zeros if none)
    env_pmf: jnp.ndarray        # [] probability of choosing the environment


class EmitterSample(NamedTuple):
    direction: jnp.ndarray   # [3, N] unit, from the shading point towards the emitter
    distance: jnp.ndarray    # [N] to the sampled point (inf for the environment)
    point: jnp.ndarray       # [3, N] the sampled point on the emitter (unused for the environment)
    radiance: jnp.ndarray    # [3, N] emitted radiance towards the shading point (0 if back-facing)
    pdf: jnp.ndarray         # [N] solid-angle density including the emitter choice (0 if invalid)


def _power_weights(area, radiance, env_radiance, bbox_radius):
    lum = 0.212671 * radiance[:, 0] + 0.715160 * radiance[:, 1] + 0.072169 * radiance[:, 2]
    tri_power = np.pi * lum * area
    env_power = 0.0
    if env_radiance is not None:
        env_lum = 0.212671 * env_radiance[0] + 0.715160 * env_radiance[1] + 0.072169 * env_radiance[2]
        env_power = np.pi * env_lum * 4 * np.pi * bbox_radius ** 2
    return tri_power, env_power


def make_lights(area, radiance, env_radiance, bbox_radius) -> Lights:
    """Host-side emitter tables from per-triangle ``area[T]`` and ``radiance[T, 3]`` (zeros for
    non-emissive triangles) and the environment radiance (``None`` for no environment)."""
    area = np.asarray(area, np.float64)
    radiance = np.asarray(radiance, np.float64)
    tri_power, env_power = _power_weights(area, radiance, env_radiance, bbox_radius)
    total = tri_power.sum() + env_power
    emissive = np.nonzero(tri_power > 0)[0]
    if total <= 0:
        pmf = np.zeros_like(tri_power)
        env_pmf = 0.0
    else:
        pmf = tri_power / total
        env_pmf = env_power / total
    if emissive.size == 0:
        emissive = np.zeros(1, np.int64)
    cdf = np.cumsum(pmf[emissive])
    pmf_per_area = np.where(area > 0, pmf / np.maximum(area, 1e-30), 0.0)
    env = np.zeros(3) if env_radiance is None else np.asarray(env_radiance, np.float64)
    return Lights(tri=jnp.asarray(emissive, jnp.int32), cdf=jnp.asarray(cdf, jnp.float32),
                  pmf_per_area=jnp.asarray(pmf_per_area, jnp.float32),
                  env_radiance=jnp.asarray(env, jnp.float32),
                  env_pmf=jnp.asarray(env_pmf, jnp.float32))


def sample_emitter(lights: Lights, tris, p, u_select, u_point) -> EmitterSample:
    """Sample an emitter as seen from points ``p[3, N]`` (uniforms ``u_select[N]``, ``u_point[2, N]``)."""
    n = p.shape[1]
    choose_env = u_select < lights.env_pmf
    # few triangles: all comparisons in one fused pass (the binary search is a loop of gathers)
    method = "compare_all" if lights.cdf.shape[0] <= COMPARE_ALL_EMITTERS else "scan"
    slot = jnp.clip(jnp.searchsorted(lights.cdf, u_select - lights.env_pmf, side="right", method=method),
                    0, lights.tri.shape[0] - 1)
    # per lane from the emitter triangles' own rows (for a few emitters: selects, no gathers)
    emitter = lambda table: vecmath.take(vecmath.take(table, lights.tri), slot)
    # uniform point on the triangle: b1 = 1 - sqrt(u0), b2 = u1 sqrt(u0)
    su = jnp.sqrt(u_point[0])
    b1, b2 = 1.0 - su, u_point[1] * su
    q = emitter(tris.p0) + b1 * emitter(tris.e1) + b2 * emitter(tris.e2)
    to_light = q - p
    dist2 = vecmath.dot(to_light, to_light)
    dist = jnp.sqrt(dist2)
    d_tri = to_light / jnp.where(dist > 0, dist, 1.0)
    cos_light = -vecmath.dot(_emitter_normal(tris, emitter, b1, b2), d_tri)
    pmf_per_area = emitter(lights.pmf_per_area)
    pdf_tri = pmf_per_area * dist2 / jnp.where(jnp.abs(cos_light) > 0, jnp.abs(cos_light), 1.0)
    emits = (cos_light > 0) & (dist > 0) & (pmf_per_area > 0)
    le_tri = jnp.where(emits, emitter(tris.radiance), 0.0)
    pdf_tri = jnp.where(emits, pdf_tri, 0.0)
    # uniform direction on the sphere (skipped without an environment: never chosen then)
    d_env = jax.lax.cond(lights.env_pmf > 0, warp.uniform_sphere,
                         lambda u: jnp.zeros((3,) + u.shape[1:], u.dtype), u_point)
    pdf_env = lights.env_pmf / (4.0 * jnp.pi)
    le_env = jnp.broadcast_to(lights.env_radiance[:, None], (3, n))
    return EmitterSample(direction=jnp.where(choose_env, d_env, d_tri),
                         distance=jnp.where(choose_env, jnp.inf, dist), point=q,
                         radiance=jnp.where(choose_env, le_env, le_tri),
                         pdf=jnp.where(choose_env, pdf_env, pdf_tri))


def _emitter_normal(tris, emitter, b1, b2):
    """Shading normal at barycentrics ``(b1, b2)`` of the sampled emitter triangles:
    normalize(b0 n0 + b1 n1 + b2 n2), the face normal where that is zero or the scene is flat."""
    ng = emitter(tris.ng)

    def interpolated(b1, b2, ng):
        n = (1.0 - b1 - b2) * emitter(tris.n0) + b1 * emitter(tris.n1) + b2 * emitter(tris.n2)
        n = vecmath.normalize(n)
        return jnp.where(vecmath.dot(n, n) > 0, n, ng)

    return jax.lax.cond(tris.flat, lambda b1, b2, ng: ng, interpolated, b1, b2, ng)


def _at_emitters(lights: Lights, table, prim):
    """``table[..., prim]`` for a per-triangle table that is 0 off the emitter triangles: for a
    few emitters by comparing ``prim`` with each (selects, no gather), else gathered."""
    if lights.tri.shape[0] > vecmath.SELECT_MAX:
        return vecmath.take(table, prim)
    rows = vecmath.take(table, lights.tri)
    value = jnp.zeros(table.shape[:-1] + prim.shape, table.dtype)
    for i in range(lights.tri.shape[0]):
        value = jnp.where(prim == lights.tri[i], rows[..., i:i + 1], value)
    return value


def is_emitter(lights: Lights, tris, prim):
    """Whether triangles ``prim [N]`` belong to an area light (emit on either side)."""
    return vecmath.max3(_at_emitters(lights, tris.radiance, prim)) > 0


def hit_emission(lights: Lights, tris, surface, direction):
    """Radiance emitted by the hit surfaces back along ``-direction`` (one-sided: towards +ns)."""
    front = vecmath.dot(surface.ns, direction) < 0
    return jnp.where(surface.valid & front, _at_emitters(lights, tris.radiance, surface.prim), 0.0)


def hit_emitter_pdf(lights: Lights, surface, direction, distance):
    """Solid-angle density with which NEE would have sampled the hit point (for MIS); 0 on
    a light's back, which NEE never samples (as Mitsuba's ``pdf_direction``)."""
    cos_light = -vecmath.dot(surface.ns, direction)
    pdf = (_at_emitters(lights, lights.pmf_per_area, surface.prim) * distance ** 2
           / jnp.where(cos_light > 0, cos_light, 1.0))
    return jnp.where(surface.valid & (cos_light > 0), pdf, 0.0)


def env_emitter_pdf(lights: Lights):
    """Solid-angle density of NEE for the environment in any direction."""
    return lights.env_pmf / (4.0 * jnp.pi)
