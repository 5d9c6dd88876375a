"""The wavefront unidirectional path tracer (Mitsuba 3's ``path`` integrator), optionally guided.

A batch of N paths advances one bounce per iteration of a ``lax.while_loop`` until every path
has ended. Per bounce: closest hit, emission (MIS-weighted against NEE with the power
heuristic when NEE is on), next-event estimation with one shadow ray, direction sampling,
and Russian roulette from depth ``rr_depth`` on.

Depth semantics are Mitsuba 3's: ``max_depth`` counts path segments, so 1 renders only
directly visible emitters, 2 adds direct illumination, -1 is unbounded.

With a ``guide`` (`jaxppg.guiding.mixture.Guide`) the continuation direction comes from the
BSDF/SD-tree mixture, NEE is weighted against p_final, Russian roulette follows the PPG
reference (survival clamp(max β, 0.1, 0.99) before the tree is built, 0.99 after), and the
first ``record_vertices`` vertices of every path are kept for training
(`jaxppg.guiding.records`).
"""
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .. import accel, vecmath
from ..guiding import mixture, records
from . import bsdf, lights
from .geometry import spawn, surface_at

# Longest path traced when max_depth = -1; Russian roulette ends paths long before
# (survival ≤ 0.99 per bounce: 0.99^4096 ≈ 1e-18).
UNBOUNDED_DEPTH = 4096
SHADOW_EPSILON = 1e-4


class PathSettings(NamedTuple):
    """Static integrator settings (hashable: they shape the compiled program)."""
    max_depth: int = -1
    rr_depth: int = 5
    hide_emitters: bool = False
    nee: bool = True
    record_vertices: int = 0


class _State(NamedTuple):
    depth: jnp.ndarray        # [] bounce counter = index of the vertex being hit
    origin: jnp.ndarray       # [3, N]
    direction: jnp.ndarray    # [3, N]
    throughput: jnp.ndarray   # [3, N]
    radiance: jnp.ndarray     # [3, N]
    alive: jnp.ndarray        # [N] bool
    prev_pdf: jnp.ndarray     # [N] solid-angle pdf of the direction that was sampled last
    prev_delta: jnp.ndarray   # [N] bool: that direction came from a delta lobe (or the camera)
    rays: jnp.ndarray         # [] rays traced so far (closest-hit and shadow)
    records: Optional[records.VertexRecords]


def power_heuristic(pdf_a, pdf_b):
    """MIS weight pdf_a² / (pdf_a² + pdf_b²) (0 where pdf_a = 0)."""
    a2 = pdf_a * pdf_a
    denominator = a2 + pdf_b * pdf_b
    return jnp.where(denominator > 0, a2 / jnp.where(denominator > 0, denominator, 1.0), 0.0)


def _bsdf_sample(mats, mid, frame, wi, u):
    bs = bsdf.sample(mats, mid, wi, u[0], u[1:3])
    return mixture.VertexSample(direction=vecmath.to_world(bs.wo, *frame), weight=bs.weight,
                                pdf=bs.pdf, delta=bs.delta, f_cos=bs.weight * bs.pdf,
                                p_bsdf=bs.pdf, p_guide=jnp.zeros_like(bs.pdf),
                                leaf=jnp.zeros(bs.pdf.shape, jnp.int32))


def _survival(settings, guide, throughput):
    """Russian-roulette survival probability: Mitsuba's min(max β, 0.95), or the PPG rule."""
    peak = vecmath.max3(throughput)
    if guide is None:
        return jnp.minimum(peak, 0.95)
    return jnp.where(guide.built, 0.99, jnp.clip(peak, 0.1, 0.99))


def _bounce(scene, settings: PathSettings, guide, key, state: _State) -> _State:
    tris, mats, lt = scene.tris, scene.materials, scene.lights
    n = state.alive.shape[0]
    u = jax.random.uniform(jax.random.fold_in(key, state.depth), (10, n))
    d = state.direction
    hit = accel.intersect(scene.accel, state.origin, d, jnp.full((n,), jnp.inf))
    rays = state.rays + jnp.sum(state.alive, dtype=jnp.int32)
    s = surface_at(tris, hit)
    rec = state.records
    nee_on = settings.nee if guide is None else (settings.nee & guide.nee_on)

    # Emission found by the sampled direction: a hit area light, or the environment on a miss.
    show = jnp.logical_not(settings.hide_emitters) | (state.depth > 0)
    emitted = jnp.where(s.valid, lights.hit_emission(tris, s, d), lt.env_radiance[:, None])
    mis_weighted = jnp.zeros((n,), bool)
    w_emit = 1.0
    if settings.nee:
        light_pdf = jnp.where(s.valid, lights.hit_emitter_pdf(lt, tris, s, d, hit.t),
                              lights.env_emitter_pdf(lt))
        mis_weighted = ~state.prev_delta & nee_on
        w_emit = jnp.where(mis_weighted, power_heuristic(state.prev_pdf, light_pdf), 1.0)
    found = jnp.where(state.alive & show, state.throughput * w_emit * emitted, 0.0)
    radiance = state.radiance + found
    if rec is not None:
        rec = records.credit(rec, state.depth - mis_weighted.astype(jnp.int32), found)

    depth_ok = True if settings.max_depth < 0 else state.depth + 1 < settings.max_depth
    active = state.alive & s.valid & depth_ok
    frame = (*vecmath.orthonormal_basis(s.ns), s.ns)
    wi = vecmath.to_local(-d, *frame)
    mid = tris.material[s.prim]
    leaf = None if guide is None else mixture.sdtree.leaf_index(guide.tree, s.p)[0]

    if settings.nee:
        em = lights.sample_emitter(lt, tris, s.p, u[0], u[1:3])
        wo = vecmath.to_local(em.direction, *frame)
        f = bsdf.evaluate(mats, mid, wi, wo)
        if guide is None:
            p_dir = bsdf.pdf(mats, mid, wi, wo)
        else:
            p_dir = mixture.mis_pdf(guide, mats, mid, leaf, wi, wo, em.direction)
        usable = active & nee_on & (em.pdf > 0) & (vecmath.max3(f) > 0)
        shadow_origin = spawn(s.p, s.ng, em.direction)
        tmax = jnp.where(usable, em.distance * (1.0 - SHADOW_EPSILON), 0.0)
        visible = usable & ~accel.occluded(scene.accel, shadow_origin, em.direction, tmax)
        rays = rays + jnp.sum(usable, dtype=jnp.int32)
        inv_pdf = jnp.where(em.pdf > 0, 1.0 / jnp.where(em.pdf > 0, em.pdf, 1.0), 0.0)
        direct = jnp.where(visible, state.throughput * f * em.radiance
                           * (power_heuristic(em.pdf, p_dir) * inv_pdf), 0.0)
        radiance = radiance + direct
        if rec is not None:
            rec = records.credit(rec, state.depth, direct)

    if guide is None:
        vs = _bsdf_sample(mats, mid, frame, wi, u[3:6])
    else:
        vs = mixture.sample(guide, mats, mid, leaf, frame, wi, u[6], u[3], u[4:6], u[7:9])
    throughput = state.throughput * vs.weight
    if rec is not None:
        rec = records.write_vertex(rec, state.depth, active & (vs.pdf > 0), s.p, vs, throughput)
    depth = state.depth + 1
    survival = _survival(settings, guide, throughput)
    roulette = depth >= settings.rr_depth
    survives = jnp.where(roulette, u[9] < survival, True)
    throughput = jnp.where(roulette, throughput / jnp.where(survival > 0, survival, 1.0), throughput)
    alive = active & survives & (vecmath.max3(throughput) > 0)
    return _State(depth=depth, origin=spawn(s.p, s.ng, vs.direction), direction=vs.direction,
                  throughput=jnp.where(alive, throughput, 0.0), radiance=radiance, alive=alive,
                  prev_pdf=vs.pdf, prev_delta=vs.delta, rays=rays, records=rec)


def trace(scene, settings: PathSettings, key, origin, direction, guide=None):
    """Radiance ``[3, N]`` arriving along the rays ``(origin, direction)``, the number of rays
    traced, and (with a guide and ``settings.record_vertices > 0``) the vertex records."""
    n = origin.shape[1]
    limit = UNBOUNDED_DEPTH if settings.max_depth < 0 else settings.max_depth
    keep = guide is not None and settings.record_vertices > 0
    state = _State(depth=jnp.asarray(0, jnp.int32), origin=origin, direction=direction,
                   throughput=jnp.ones((3, n)), radiance=jnp.zeros((3, n)),
                   alive=jnp.ones((n,), bool), prev_pdf=jnp.zeros((n,)),
                   prev_delta=jnp.ones((n,), bool), rays=jnp.asarray(0, jnp.int32),
                   records=records.empty(settings.record_vertices, n) if keep else None)
    state = jax.lax.while_loop(lambda st: jnp.any(st.alive) & (st.depth < limit),
                               lambda st: _bounce(scene, settings, guide, key, st), state)
    return state.radiance, state.rays, state.records
