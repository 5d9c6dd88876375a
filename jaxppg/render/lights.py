"""Emitters: one-sided area lights on triangles, the environment (``constant``, or an
``envmap``: `envmap`), and Mitsuba 3's delta lights (``point``, ``spot``, ``directional``).

Next-event estimation picks one emitter with probability proportional to its power Φ, then a
point uniformly on the triangle, a direction uniformly on the sphere (constant environment)
or by the envmap's own density p(ω) (`envmap.sample`):

- area triangle: Φ = π · lum(L_e) · area;
- environment: Φ = π r² ∫ lum(L_env(ω)) dω, r the radius of the scene's bounding sphere (the
  flux it sends into that sphere): π r² · 4π lum(L_env) for the constant one, the integral
  over the envmap's bilinear cells for an envmap (`envmap.make_envmap`);
- point light of intensity I: Φ = 4π · lum(I);
- spot light: Φ = 2π · lum(I) · (1 − (sin θ_c − sin θ_b) / (θ_c − θ_b)), the flux of its
  falloff profile (cutoff θ_c, beam width θ_b; 2π · lum(I) · (1 − cos θ_c) when they are equal);
- directional light of irradiance E: Φ = π r² · lum(E), the flux through the bounding
  sphere's cross-section (what Mitsuba 3's ``sample_ray`` carries).

Densities are in solid angle at the shading point: for a triangle, ``pmf / area · d² /
|cos θ_light|``; for the environment ``pmf / 4π`` (constant) or ``pmf · p(ω)`` (envmap). A
delta light's sample has ``delta`` set and its ``pdf`` is its selection probability: no
sampled direction reaches it, so its MIS weight is 1. Its radiance is Mitsuba 3's: I ·
falloff / d² towards the point or spot light at distance d (falloff 1 inside the beam width,
(θ_c − θ) / (θ_c − θ_b) out to the cutoff, 0 beyond, θ the angle from the cone's axis in the
frame of ``to_world``), E from the directional light at distance ∞.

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

from .. import backend, vecmath
from . import analytic, envmap, warp

class DeltaLights(NamedTuple):
    """D point, spot and directional lights (D may be 0), chosen after the environment."""
    cdf: jnp.ndarray             # [D] inclusive cdf of their selection, starting at env_pmf
    pmf: jnp.ndarray             # [D] selection probability
    position: jnp.ndarray        # [3, D] point and spot: the light's position
    to_local: jnp.ndarray        # [9, D] row-major inverse of to_world's linear part
    intensity: jnp.ndarray       # [3, D] I (point, spot) or E (directional)
    towards: jnp.ndarray         # [3, D] directional: unit direction towards the light
    cos_beam: jnp.ndarray        # [D] falloff 1 where cos θ >= this (point: -2, always)
    cos_cutoff: jnp.ndarray      # [D] falloff 0 where cos θ <= this (point: -2, never)
    cutoff: jnp.ndarray          # [D] θ_c in radians
    inv_transition: jnp.ndarray  # [D] 1 / (θ_c − θ_b) (0 where they are equal)
    infinite: jnp.ndarray        # [D] bool: directional


class Lights(NamedTuple):
    tri: jnp.ndarray            # [L] int32 emissive triangle ids (L >= 1; padded with pmf 0)
    cdf: jnp.ndarray            # [L] inclusive cdf of the triangle selection, ending at 1 - tri_start
    pmf_per_area: jnp.ndarray   # [T] selection probability / area (0 for non-emissive triangles)
    env_radiance: jnp.ndarray   # [3] constant environment radiance (zeros if none)
    env_pmf: jnp.ndarray        # [] probability of choosing the environment
    tri_start: jnp.ndarray      # [] env_pmf + the delta lights' pmfs: where the triangles' share starts
    delta: DeltaLights
    env_map: envmap.EnvMap | None = None   # the envmap environment (None: constant or none)


class EmitterSample(NamedTuple):
    direction: jnp.ndarray   # [3, N] unit, from the shading point towards the emitter
    distance: jnp.ndarray    # [N] to the sampled point (inf for the environment and directional lights)
    point: jnp.ndarray       # [3, N] the sampled point on the emitter (unused at distance inf)
    radiance: jnp.ndarray    # [3, N] emitted radiance towards the shading point (0 if back-facing)
    pdf: jnp.ndarray         # [N] solid-angle density including the emitter choice (0 if invalid);
                             #     for a delta light its selection probability
    delta: jnp.ndarray       # [N] bool: a delta light (MIS weight 1)


def _luminance(rgb):
    return vecmath.luminance(np.asarray(rgb, np.float64).T)


def _spot_flux_factor(cutoff, beam):
    """∫ falloff dω / (2π) of a spot light (angles in radians): 1 − (sin θ_c − sin θ_b) / (θ_c − θ_b)."""
    if cutoff - beam < 1e-6:
        return 1.0 - np.cos(cutoff)
    return 1.0 - (np.sin(cutoff) - np.sin(beam)) / (cutoff - beam)


def _delta_power(light, bbox_radius):
    """Power Φ of a delta light (see the module docstring), the weight of its selection."""
    lum = float(_luminance(light.intensity))
    if light.kind == "point":
        return 4.0 * np.pi * lum
    if light.kind == "spot":
        factor = _spot_flux_factor(np.radians(light.cutoff_angle), np.radians(light.beam_width))
        return 2.0 * np.pi * lum * factor
    return np.pi * bbox_radius ** 2 * lum


def _delta_tables(lights, pmf, env_pmf):
    """`DeltaLights` of the described ``lights`` with selection probabilities ``pmf``."""
    d = len(lights)
    position, towards = np.zeros((3, d)), np.zeros((3, d))
    to_local = np.tile(np.eye(3).reshape(9, 1), (1, d))
    cos_beam, cos_cutoff = np.full(d, -2.0), np.full(d, -2.0)
    cutoff, inv_transition = np.zeros(d), np.zeros(d)
    for i, light in enumerate(lights):
        linear = np.asarray(light.to_world, np.float64)[:3, :3]
        position[:, i] = np.asarray(light.to_world, np.float64)[:3, 3]
        if light.kind == "directional":
            axis = linear[:, 2]
            towards[:, i] = -axis / np.linalg.norm(axis)
        elif light.kind == "spot":
            # the cone's direction only: the inverse of the linear part scaled to unit size
            unit = linear / np.abs(linear).max()
            to_local[:, i] = np.linalg.inv(unit).ravel()
            theta_c, theta_b = np.radians(light.cutoff_angle), np.radians(light.beam_width)
            cos_beam[i], cos_cutoff[i], cutoff[i] = np.cos(theta_b), np.cos(theta_c), theta_c
            inv_transition[i] = 1.0 / (theta_c - theta_b) if theta_c > theta_b else 0.0
    intensity = np.asarray([light.intensity for light in lights], np.float64).reshape(d, 3).T
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return DeltaLights(cdf=f32(env_pmf + np.cumsum(pmf)), pmf=f32(pmf), position=f32(position),
                       to_local=f32(to_local), intensity=f32(intensity), towards=f32(towards),
                       cos_beam=f32(cos_beam), cos_cutoff=f32(cos_cutoff), cutoff=f32(cutoff),
                       inv_transition=f32(inv_transition),
                       infinite=jnp.asarray([light.kind == "directional" for light in lights], bool))


def make_lights(area, radiance, env_radiance, bbox_radius, delta_lights=(), env_map=None) -> Lights:
    """Host-side emitter tables from per-triangle ``area[T]`` and ``radiance[T, 3]`` (zeros for
    non-emissive triangles), the constant environment's radiance (``None`` for none), the
    scene's bounding radius, its delta lights (`jaxppg.scene.description.DeltaLightDescription`)
    and its envmap (`jaxppg.scene.description.EnvMapDescription`, or ``None``)."""
    area = np.asarray(area, np.float64)
    radiance = np.asarray(radiance, np.float64)
    tri_power = np.pi * _luminance(radiance) * area
    env_power = 0.0
    if env_radiance is not None:
        env_power = np.pi * float(_luminance(env_radiance)) * 4 * np.pi * bbox_radius ** 2
    env_table = None
    if env_map is not None:
        env_table, integral = envmap.make_envmap(env_map.pixels, env_map.scale, env_map.to_world,
                                                 env_map.mis_compensation)
        env_power = np.pi * bbox_radius ** 2 * integral
    delta_powers = np.array([_delta_power(light, bbox_radius) for light in delta_lights], np.float64)
    total = tri_power.sum() + env_power + delta_powers.sum()
    emissive = np.nonzero(tri_power > 0)[0]
    if total <= 0:
        pmf, env_pmf, delta_pmf = np.zeros_like(tri_power), 0.0, np.zeros_like(delta_powers)
    else:
        pmf, env_pmf, delta_pmf = tri_power / total, env_power / total, delta_powers / total
    if emissive.size == 0:
        emissive = np.zeros(1, np.int64)
    cdf = np.cumsum(pmf[emissive])
    pmf_per_area = np.where(area > 0, pmf / np.maximum(area, 1e-30), 0.0)
    env = np.zeros(3) if env_radiance is None else np.asarray(env_radiance, np.float64)
    return Lights(tri=jnp.asarray(emissive, jnp.int32), cdf=jnp.asarray(cdf, jnp.float32),
                  pmf_per_area=jnp.asarray(pmf_per_area, jnp.float32),
                  env_radiance=jnp.asarray(env, jnp.float32),
                  env_pmf=jnp.asarray(env_pmf, jnp.float32),
                  tri_start=jnp.asarray(env_pmf + delta_pmf.sum(), jnp.float32),
                  delta=_delta_tables(list(delta_lights), delta_pmf, env_pmf), env_map=env_table)


def sample_emitter(lights: Lights, tris, p, u_select, u_point, shapes=None) -> EmitterSample:
    """Sample an emitter as seen from points ``p[3, N]`` (uniforms ``u_select[N]``, ``u_point[2, N]``):
    the environment where ``u_select < env_pmf``, then the delta lights up to ``tri_start``,
    then the emitting primitives: triangles, and the analytic ``shapes`` (`analytic.Analytic`,
    whose rows follow the triangles'), sampled by `analytic.sample_point`."""
    n = p.shape[1]
    slot = backend.search_sorted(lights.cdf, u_select - lights.tri_start)
    # per lane from the emitter triangles' own rows (for a few emitters: selects, no gathers)
    emitter = lambda table: backend.take(backend.take(table, lights.tri), slot)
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
    no_delta = jnp.zeros((n,), bool)
    sample = EmitterSample(direction=d_tri, distance=dist, point=q,
                           radiance=jnp.where(emits, emitter(tris.radiance), 0.0),
                           pdf=jnp.where(emits, pdf_tri, 0.0), delta=no_delta)
    if shapes is not None:
        prim = backend.take(lights.tri, slot)
        sample = jax.lax.cond(jnp.any(prim >= shapes.first), _sample_shapes, lambda *a: a[-1],
                              lights, shapes, tris, prim, p, u_point, sample)
    if lights.delta.pmf.shape[0]:
        chosen = u_select < lights.tri_start
        sample = _merge(chosen, _sample_delta(lights.delta, p, u_select), sample)
    if lights.env_map is None:
        # uniform direction on the sphere (skipped without an environment: never chosen then)
        d_env = jax.lax.cond(lights.env_pmf > 0, warp.uniform_sphere,
                             lambda u: jnp.zeros((3,) + u.shape[1:], u.dtype), u_point)
        env_radiance = jnp.broadcast_to(lights.env_radiance[:, None], (3, n))
        env_pdf = jnp.full((n,), lights.env_pmf / (4.0 * jnp.pi))
    else:
        d_env, env_radiance, env_pdf = envmap.sample(lights.env_map, u_point)
        env_pdf = lights.env_pmf * env_pdf
    env = EmitterSample(direction=d_env, distance=jnp.full((n,), jnp.inf), point=q,
                        radiance=env_radiance, pdf=env_pdf, delta=no_delta)
    return _merge(u_select < lights.env_pmf, env, sample)


def _shape_pmf(lights, shapes, prim):
    """Selection probability of the analytic shapes ``prim`` (0 for other primitives)."""
    k = jnp.clip(prim - shapes.first, 0, shapes.kind.shape[0] - 1)
    return jnp.where(prim >= shapes.first,
                     backend.take(lights.pmf_per_area, prim) * backend.take(shapes.area, k), 0.0)


def _sample_shapes(lights, shapes, tris, prim, p, u_point, sample):
    """``sample`` with the lanes that chose an analytic shape ``prim`` sampled on it."""
    k = jnp.clip(prim - shapes.first, 0, shapes.kind.shape[0] - 1)
    q, n, pdf = analytic.sample_point(shapes, k, p, u_point)
    to_light = q - p
    dist = jnp.sqrt(vecmath.dot(to_light, to_light))
    d = to_light / jnp.where(dist > 0, dist, 1.0)
    pmf = _shape_pmf(lights, shapes, prim)
    emits = (-vecmath.dot(n, d) > 0) & (dist > 0) & (pmf * pdf > 0)
    shape = EmitterSample(direction=d, distance=dist, point=q,
                          radiance=jnp.where(emits, backend.take(tris.radiance, prim), 0.0),
                          pdf=jnp.where(emits, pmf * pdf, 0.0), delta=sample.delta)
    return _merge(prim >= shapes.first, shape, sample)


def _merge(chosen, a: EmitterSample, b: EmitterSample) -> EmitterSample:
    """Lane by lane, sample ``a`` where ``chosen [N]``, else ``b``."""
    return EmitterSample(*(jnp.where(chosen, x, y) for x, y in zip(a, b)))


def _sample_delta(delta: DeltaLights, p, u_select) -> EmitterSample:
    """The delta light whose cdf interval holds ``u_select``, as seen from ``p [3, N]``."""
    light = lambda table: backend.take(table, backend.search_sorted(delta.cdf, u_select))
    to_light = light(delta.position) - p
    dist = jnp.sqrt(vecmath.dot(to_light, to_light))
    d_point = to_light / jnp.where(dist > 0, dist, 1.0)
    # cos θ of the emitted direction -d in the cone's frame: normalize(to_world⁻¹ (-d)).z
    m = light(delta.to_local)
    local = jnp.stack([-vecmath.dot(m[3 * i:3 * i + 3], d_point) for i in range(3)])
    length = jnp.sqrt(vecmath.dot(local, local))
    cos = local[2] / jnp.where(length > 0, length, 1.0)
    ramp = (light(delta.cutoff) - jnp.arccos(jnp.clip(cos, -1.0, 1.0))) * light(delta.inv_transition)
    falloff = jnp.where(cos >= light(delta.cos_beam), 1.0, ramp)
    falloff = jnp.where(cos > light(delta.cos_cutoff), falloff, 0.0)
    infinite = light(delta.infinite)
    intensity = light(delta.intensity)
    inv_dist2 = 1.0 / jnp.where(dist > 0, dist * dist, 1.0)
    lit = infinite | ((falloff > 0) & (dist > 0))
    return EmitterSample(direction=jnp.where(infinite, light(delta.towards), d_point),
                         distance=jnp.where(infinite, jnp.inf, dist), point=p + to_light,
                         radiance=jnp.where(lit, jnp.where(infinite, intensity,
                                                           intensity * (falloff * inv_dist2)), 0.0),
                         pdf=jnp.where(lit, light(delta.pmf), 0.0),
                         delta=jnp.ones(dist.shape, bool))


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
    if lights.tri.shape[0] > backend.SELECT_MAX:
        return backend.take(table, prim)
    rows = backend.take(table, lights.tri)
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


def hit_emitter_pdf(lights: Lights, surface, direction, distance, shapes=None):
    """Solid-angle density with which NEE would have sampled the hit point (for MIS); 0 on
    a light's back, which NEE never samples (as Mitsuba's ``pdf_direction``). On the
    analytic ``shapes``, `analytic.direction_pdf` from the ray's origin."""
    cos_light = -vecmath.dot(surface.ns, direction)
    pdf = (_at_emitters(lights, lights.pmf_per_area, surface.prim) * distance ** 2
           / jnp.where(cos_light > 0, cos_light, 1.0))
    if shapes is not None:
        def on_shapes(pdf):
            k = jnp.clip(surface.prim - shapes.first, 0, shapes.kind.shape[0] - 1)
            origin = surface.p - distance * direction
            shape = _shape_pmf(lights, shapes, surface.prim) * analytic.direction_pdf(
                shapes, k, origin, surface.p, surface.ns)
            return jnp.where(surface.prim >= shapes.first, shape, pdf)
        pdf = jax.lax.cond(jnp.any(surface.prim >= shapes.first), on_shapes, lambda x: x, pdf)
    return jnp.where(surface.valid & (cos_light > 0), pdf, 0.0)


def env_emission(lights: Lights, direction):
    """Radiance arriving from the environment along ``direction [3, N]``: ``[3, N]`` from an
    envmap, the constant's ``[3, 1]`` (zeros without an environment)."""
    if lights.env_map is None:
        return lights.env_radiance[:, None]
    return envmap.radiance(lights.env_map, direction)


def env_emitter_pdf(lights: Lights, direction):
    """Solid-angle density of NEE for the environment along ``direction [3, N]``: ``[N]`` for an
    envmap, a scalar for the constant environment (the same in every direction)."""
    if lights.env_map is None:
        return lights.env_pmf / (4.0 * jnp.pi)
    return lights.env_pmf * envmap.pdf(lights.env_map, direction)
