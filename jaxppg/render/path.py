"""The wavefront unidirectional path tracer (Mitsuba 3's ``path`` integrator), optionally guided.

A batch of N paths advances one bounce per iteration of a ``lax.while_loop`` until every path
has ended. Per bounce: closest hit, emission (MIS-weighted against NEE with the power
heuristic when NEE is on), next-event estimation with one shadow ray (the only way to reach
point, spot and directional lights: their samples have MIS weight 1), direction sampling,
and Russian roulette from depth ``rr_depth`` on.

In a scene with absorbing media (``volpath``, `jaxppg.render.media`) each path also carries
the medium it is in: every segment it travels inside one, NEE's shadow segment included,
multiplies its throughput by the medium's transmittance exp(−σ_t t), and a surface of a
shape with media switches it as Mitsuba's ``target_medium`` does. Without media the state
has no medium and the program is the plain path tracer's.

Depth semantics are Mitsuba 3's: ``max_depth`` counts path segments, so 1 renders only
directly visible emitters, 2 adds direct illumination, -1 is unbounded. ``hide_emitters``
hides what camera rays see directly, also as in Mitsuba 3: the environment is black to them,
also through a mask's holes (to a path that has crossed only null lobes), and area lights
are transparent to them (they go on to what lies behind).

The continuation direction comes from a direction sampler (`jaxppg.render.sampler`): the
BSDF's own by default, or a guide (the guided integrator's BSDF/SD-tree mixture,
`jaxppg.guiding.mixture.Guide`), against whose density NEE is weighted and whose rule
Russian roulette follows; with ``record_vertices`` > 0 the first vertices of every path are
kept (`jaxppg.render.vertices`) for a guide to learn from.
"""
from functools import partial
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .. import backend, vecmath
from . import bsdf, lights, media as media_ops, texture
from . import vertices
from .sampler import BsdfSampler
from .geometry import closest_hit, occluded, offset_floor, shadow_ray, spawn, surface

# Longest path traced when max_depth = -1; Russian roulette ends paths long before
# (survival ≤ 0.99 per bounce: 0.99^4096 ≈ 1e-18).
UNBOUNDED_DEPTH = 4096


class PathSettings(NamedTuple):
    """Static integrator settings (hashable: they shape the compiled program)."""
    max_depth: int = -1
    rr_depth: int = 5
    hide_emitters: bool = False
    nee: bool = True
    record_vertices: int = 0


class Tally(NamedTuple):
    """Counts summed over a batch: rays traced (closest-hit and shadow), and at vertices
    of a guided trace that sampled a non-delta direction, their number and Σ α, the BSDF's
    selection probability there (1 while the SD-tree is not built), for the stats."""
    rays: jnp.ndarray         # [] int32
    vertices: jnp.ndarray     # [] int32
    alpha_sum: jnp.ndarray    # [] float32


def _empty_tally():
    return Tally(rays=jnp.asarray(0, jnp.int32), vertices=jnp.asarray(0, jnp.int32),
                 alpha_sum=jnp.asarray(0.0, jnp.float32))


class _State(NamedTuple):
    depth: jnp.ndarray        # [] bounce counter = index of the vertex being hit
    origin: jnp.ndarray       # [3, N]
    direction: jnp.ndarray    # [3, N]
    throughput: jnp.ndarray   # [3, N]
    radiance: jnp.ndarray     # [3, N]
    alive: jnp.ndarray        # [N] bool
    prev_pdf: jnp.ndarray     # [N] solid-angle pdf of the direction that was sampled last
    prev_delta: jnp.ndarray   # [N] bool: that direction came from a delta lobe (or the camera)
    tally: Tally
    records: Optional[vertices.VertexRecords]
    index: Optional[jnp.ndarray] = None   # [N] uint32 lane of each path in the batch; None: 0..N-1
    medium: Optional[jnp.ndarray] = None  # [N] int32 medium the path is in; None: no media
    ids: Optional[jnp.ndarray] = None     # [lanes] uint32 path id (RNG stream) per lane; None: the lane
    # [N] bool: the path has crossed only null lobes (mask holes) so far: the environment it
    # finds is what the camera sees directly; None: no hidden emitters or no masks
    background: Optional[jnp.ndarray] = None


def _uniforms(seed, depth, index, dims):
    """``[dims, N]`` uniforms in [0, 1) for bounce ``depth``: `vecmath.counter_uniforms` of
    the path ids ``index [N]`` (uint32) with counters dims·depth + 1 … dims·depth + dims, and
    ``seed`` a uint32 drawn from the path tracer's key. Independent of the lane order, so
    compaction does not change the image."""
    counter = (depth * dims).astype(jnp.uint32) + jnp.arange(1, dims + 1, dtype=jnp.uint32)
    return vecmath.counter_uniforms(seed, counter, index)


def power_heuristic(pdf_a, pdf_b):
    """MIS weight pdf_a² / (pdf_a² + pdf_b²) (0 where pdf_a = 0)."""
    a2 = pdf_a * pdf_a
    denominator = a2 + pdf_b * pdf_b
    return vecmath.divide_where(denominator > 0, a2, denominator)


def _emission(lt, tris, s, d):
    """Radiance ``[3, N]`` found along ``d``: the hit area light's, or the environment's."""
    return jnp.where(s.valid, lights.hit_emission(lt, tris, s, d), lights.env_emission(lt, d))


def _found(seen, throughput, w_emit, emitted):
    """β · w_MIS · L_e of the emission found along the sampled direction, where ``seen``."""
    return jnp.where(seen, throughput * w_emit * emitted, 0.0)


def _emission_weight(mis_weighted, bsdf_pdf, light_pdf):
    """w_MIS of emission found by a sampled direction of density ``bsdf_pdf``: the power
    heuristic against NEE's ``light_pdf`` where ``mis_weighted``, else 1; one number per lane."""
    return jnp.where(mis_weighted, power_heuristic(bsdf_pdf, light_pdf), 1.0)


def _light_weight(light_pdf, bsdf_pdf, delta):
    """w_MIS / p_light of a light sample: the power heuristic against the direction's
    sampling density ``bsdf_pdf``, or 1 for a ``delta`` light, which no sampled direction
    reaches (0 where ``light_pdf`` is 0), one number per lane."""
    inv_pdf = vecmath.divide_where(light_pdf > 0, 1.0, light_pdf)
    return jnp.where(delta, 1.0, power_heuristic(light_pdf, bsdf_pdf)) * inv_pdf


def _direct(visible, throughput, f, radiance, weight):
    """β · f · L_e · ``weight`` (`_light_weight`) of a light sample, where ``visible``."""
    return jnp.where(visible, throughput * f * radiance * weight, 0.0)


def _local_frame(tris, s, d):
    """The shading frame ``(s, t, n)`` at surface ``s``, ``wi = -d`` in it, the material id."""
    frame = (*vecmath.orthonormal_basis(s.ns), s.ns)
    return frame, vecmath.to_local(-d, *frame), tris.material[s.prim]


class _Vertex(NamedTuple):
    """Where a bounce's rays landed, and what its parts read there."""
    hit: object               # `geometry.closest_hit`'s hits
    s: object                 # `geometry.surface` at them
    beta: jnp.ndarray         # [3, N] throughput at the hit: the segment's transmittance included
    active: jnp.ndarray       # [N] bool: the path goes on from this surface (if it survives)
    frame: tuple              # shading frame (s, t, n)
    wi: jnp.ndarray           # [3, N] local incident direction
    g: object                 # the vertices' `bsdf.gather`-ed (and textured) materials
    leaf: object              # the sampler's region (`sampler.DirectionSampler.locate`)


def _arrive(scene, settings: PathSettings, sampler, state: _State):
    """The bounce's rays traced to their hits (dead lanes, the tail of a compacted batch, get
    tmax = 0: no traversal), with the shading there: ``(vertex, rays traced so far)``."""
    d = state.direction
    hit = closest_hit(scene, state.origin, d, jnp.where(state.alive, jnp.inf, 0.0))
    rays = state.tally.rays + jnp.sum(state.alive, dtype=jnp.int32)
    s = backend.once(surface, scene, hit, state.origin, d)
    beta = state.throughput
    if scene.media is not None:
        beta = beta * backend.once(media_ops.transmittance, scene.media, state.medium, hit.t)
    depth_ok = True if settings.max_depth < 0 else state.depth + 1 < settings.max_depth
    active = state.alive & s.valid & depth_ok
    frame, wi, mid = backend.once(_local_frame, scene.tris, s, d)
    g = bsdf.gather(scene.materials, mid)
    if scene.textures is not None:
        uv = texture.uv_at(scene.tris.uv, s.prim, hit.b1, hit.b2)
        g = texture.apply(scene.textures, g, uv, bsdf.textured_tint)
    return _Vertex(hit, s, beta, active, frame, wi, g, sampler.locate(s.p)), rays


def _emission_found(scene, settings: PathSettings, state: _State, v: _Vertex, nee_on, shared):
    """What the sampled direction found, β · w_MIS · L_e (a hit area light, or the
    environment on a miss), and where it was MIS-weighted against NEE."""
    n = state.alive.shape[0]
    d = state.direction
    show = True
    if settings.hide_emitters:
        show = state.depth > 0     # camera rays have skipped the area lights in front
        if state.background is not None:
            show = jnp.where(v.s.valid, show, ~state.background)
    emitted = backend.once(_emission, scene.lights, scene.tris, v.s, d)
    mis_weighted = jnp.zeros((n,), bool)
    w_emit = 1.0
    if settings.nee:
        light_pdf = jnp.where(v.s.valid, lights.hit_emitter_pdf(scene.lights, v.s, d, v.hit.t, scene.analytic),
                              lights.env_emitter_pdf(scene.lights, d))
        mis_weighted = ~state.prev_delta & nee_on
        # the per-lane weights in kernels of their own (backend.once): fused into the
        # colour sums below, XLA would compute them once per channel
        w_emit = backend.once(_emission_weight, mis_weighted, state.prev_pdf, light_pdf)
    return shared(_found, state.alive & show, v.beta, w_emit, emitted), mis_weighted


def _next_event(scene, sampler, state: _State, v: _Vertex, nee_on, u, shared):
    """One light sample's contribution (its MIS weight against the sampler's density, its
    shadow ray) and the shadow rays traced, for uniforms ``u [3, N]``."""
    s, floor = v.s, offset_floor(scene.accel.scene_scale)
    em = backend.once(lights.sample_emitter, scene.lights, scene.tris, s.p, u[0], u[1:3], scene.analytic)
    wo = backend.once(vecmath.to_local, em.direction, *v.frame)
    f, p_dir = bsdf.eval_pdf_at(v.g, v.wi, wo)
    p_dir = sampler.pdf(v.g, v.leaf, v.frame, p_dir, em.direction)
    usable = v.active & nee_on & (em.pdf > 0) & (vecmath.max3(f) > 0)
    shadow_origin, shadow_direction, tmax = shadow_ray(s.p, s.ng, em.direction, em.point, em.distance, floor)
    visible = usable & ~occluded(scene, shadow_origin, shadow_direction, jnp.where(usable, tmax, 0.0))
    rays = jnp.sum(usable, dtype=jnp.int32)
    beta_light = v.beta
    if scene.media is not None:    # the shadow segment runs in the medium on the light's side
        towards = media_ops.after_surface(scene.media, s.prim, s.ng, em.direction, state.medium)
        beta_light = v.beta * backend.once(media_ops.transmittance, scene.media, towards, em.distance)
    direct = shared(_direct, visible, beta_light, f, em.radiance,
                    backend.once(_light_weight, em.pdf, p_dir, em.delta))
    return direct, rays


def _count_selection(tally: Tally, sampler, v: _Vertex, vs):
    """The tally with the sampler's BSDF-selection probability at the vertices that drew a
    non-delta direction (nothing for a sampler that is not a mixture)."""
    selected = sampler.selection(v.leaf)
    if selected is None:
        return tally
    counted = v.active & (vs.pdf > 0) & ~vs.delta
    return tally._replace(vertices=tally.vertices + jnp.sum(counted, dtype=jnp.int32),
                          alpha_sum=tally.alpha_sum + jnp.sum(jnp.where(counted, selected, 0.0)))


def _roulette(settings: PathSettings, sampler, depth, throughput, u):
    """Russian roulette from ``rr_depth`` on, with the sampler's survival probability:
    ``(survives [N], throughput / survival)``."""
    survival = sampler.survival(throughput)
    roulette = depth >= settings.rr_depth
    survives = jnp.where(roulette, u < survival, True)
    return survives, jnp.where(roulette, throughput / jnp.where(survival > 0, survival, 1.0), throughput)


def _bounce(scene, settings: PathSettings, sampler, key, state: _State):
    """One bounce of the lanes of ``state``: emission found, next-event estimation, the
    continuation direction and Russian roulette. Returns the new state (its records
    untouched) and, when vertex records are kept, the bounce's `vertices.BounceRecord`."""
    n = state.alive.shape[0]
    index = jnp.arange(n, dtype=jnp.uint32) if state.index is None else state.index
    path = index.astype(jnp.int32)
    ids = index if state.ids is None else (state.ids if state.index is None else state.ids[path])
    u = backend.once(partial(_uniforms, dims=10), jax.random.bits(key, dtype=jnp.uint32),
                     state.depth, ids)
    keep = settings.record_vertices > 0
    nee_on = settings.nee & sampler.nee_on
    v, rays = _arrive(scene, settings, sampler, state)
    # with vertex records, what a bounce finds feeds both the radiance and the records'
    # credit: computed once (else XLA recomputes it inside the credit's scatter operand)
    shared = backend.once if keep else (lambda fn, *a: fn(*a))
    found, mis_weighted = _emission_found(scene, settings, state, v, nee_on, shared)
    radiance = state.radiance + found
    direct = jnp.zeros_like(found)
    if settings.nee:
        direct, shadow_rays = _next_event(scene, sampler, state, v, nee_on, u[0:3], shared)
        radiance, rays = radiance + direct, rays + shadow_rays

    vs = backend.once(sampler.sample, v.g, v.leaf, v.frame, v.wi, u[3:9])
    throughput = v.beta * vs.weight
    tally = _count_selection(state.tally._replace(rays=rays), sampler, v, vs)
    bounce = None
    if keep:
        bounce = vertices.BounceRecord(
            index=state.depth, keep=v.active & (vs.pdf > 0), path=path, position=v.s.p,
            direction=vs.direction, throughput=throughput, f_cos=vs.f_cos, pdf=vs.pdf,
            p_bsdf=vs.p_bsdf, p_guide=vs.p_guide, leaf=vs.leaf, delta=vs.delta,
            before=jnp.stack([state.depth - mis_weighted.astype(jnp.int32),
                              jnp.broadcast_to(state.depth, (n,))]),
            contribution=jnp.stack([found, direct]))
    depth = state.depth + 1
    survives, throughput = _roulette(settings, sampler, depth, throughput, u[9])
    alive = v.active & survives & (vecmath.max3(throughput) > 0)
    s = v.s
    medium = None if scene.media is None else media_ops.after_surface(scene.media, s.prim, s.ng, vs.direction,
                                                                       state.medium)
    return _State(depth=depth, origin=spawn(s.p, s.ng, vs.direction, offset_floor(scene.accel.scene_scale)),
                  direction=vs.direction,
                  throughput=jnp.where(alive, throughput, 0.0), radiance=radiance, alive=alive,
                  prev_pdf=vs.pdf, prev_delta=vs.delta, tally=tally, records=state.records,
                  index=state.index, medium=medium, ids=state.ids,
                  background=None if state.background is None else state.background & vs.null), bounce


def _plain_bounce(scene, settings, sampler, key, state: _State) -> _State:
    """One bounce of the whole batch (lanes never move), its vertex records written."""
    state, bounce = _bounce(scene, settings, sampler, key, state)
    if bounce is None:
        return state
    return state._replace(records=vertices.add_bounce(state.records, bounce, 0))


def _compact(state: _State) -> _State:
    """The same paths, live ones first (a stable partition of the lanes by ``alive``)."""
    perm = vecmath.live_first(state.alive)
    return state._replace(**{f: backend.take(getattr(state, f), perm) for f in _lane_fields(state)})


_LANE_FIELDS = ("origin", "direction", "throughput", "radiance", "alive", "prev_pdf",
                "prev_delta", "index", "medium", "background")


def _lane_fields(state: _State):
    """The per-lane fields that ``state`` has (``medium`` only in scenes with media,
    ``background`` only with hidden emitters and masks)."""
    return tuple(f for f in _LANE_FIELDS if getattr(state, f) is not None)


def _compacted_bounce(scene, settings, sampler, key, state: _State) -> _State:
    """One bounce of the live paths only: they are packed first, so it runs on the
    ``⌈live / C⌉`` leading chunks of C = `backend.TRACE_CHUNK` lanes and skips the dead tail.

    A loop over the chunks reads each from the (read-only) batch and writes the new chunk
    into fresh buffers, in place since they alias nothing (stacking the chunks as a ``scan``
    output instead costs a transpose of the whole batch per field); the tally and the vertex
    records are carried too, through the ``cond`` that skips dead chunks: a live chunk writes
    its `vertices.BounceRecord` inside it, a dead one records nothing and costs nothing (a
    learning call's first iterations trace 1–4 passes in a batch sized for 8)."""
    n, size = state.alive.shape[0], backend.TRACE_CHUNK
    count = n // size
    live = jnp.sum(state.alive, dtype=jnp.int32)
    fields = _lane_fields(state)

    def chunk(c, carry):
        tally, rec, new = carry
        lanes = {f: jax.lax.dynamic_slice_in_dim(getattr(state, f), c * size, size, axis=-1) for f in fields}
        sub = state._replace(tally=tally, records=None, **lanes)

        def traced(sub, rec):
            out, bounce = _bounce(scene, settings, sampler, key, sub)
            if bounce is not None:
                rec = vertices.add_bounce(rec, bounce, c * size)
            return out.tally, rec, {f: getattr(out, f) for f in fields}

        tally, rec, out = jax.lax.cond(c * size < live, traced,
                                       lambda sub, rec: (sub.tally, rec, lanes), sub, rec)
        new = {f: jax.lax.dynamic_update_slice_in_dim(new[f], out[f], c * size, axis=-1) for f in new}
        return tally, rec, new

    new = {f: jnp.zeros_like(getattr(state, f)) for f in fields}
    tally, rec, new = jax.lax.fori_loop(0, count, chunk, (state.tally, state.records, new))
    return _compact(state._replace(depth=state.depth + 1, tally=tally, records=rec, **new))


# camera rays pass through at most this many area-light surfaces with hide_emitters
MAX_SKIPPED_EMITTERS = 64


def _past_emitters(scene, origin, direction):
    """Camera-ray origins moved past the area lights they hit first (``hide_emitters``: as
    in Mitsuba 3, directly visible area lights are skipped, so the camera sees what lies
    behind them). Each pass intersects the rays that still start in front of a light and
    restarts them just behind it, until none does."""
    floor = offset_floor(scene.accel.scene_scale)

    def step(carry):
        count, o, pending = carry
        hit = closest_hit(scene, o, direction, jnp.where(pending, jnp.inf, 0.0))
        s = surface(scene, hit, o, direction)
        pending = pending & s.valid & lights.is_emitter(scene.lights, scene.tris, s.prim)
        return count + 1, jnp.where(pending, spawn(s.p, s.ng, direction, floor), o), pending

    pending = jnp.ones(origin.shape[1:], bool)
    carry = (jnp.asarray(0, jnp.int32), origin, pending)
    carry = jax.lax.while_loop(lambda c: jnp.any(c[2]) & (c[0] < MAX_SKIPPED_EMITTERS), step, carry)
    return carry[1]


def trace(scene, settings: PathSettings, key, origin, direction, guide=None, live=None, ids=None):
    """Radiance ``[3, N]`` arriving along the rays ``(origin, direction)``, the batch's
    `Tally`, and (with ``settings.record_vertices > 0``) the vertex records. ``guide``: the
    direction sampler (`jaxppg.render.sampler`; default: the BSDF's).

    For N > `backend.TRACE_CHUNK` the paths are compacted after every bounce and only the chunks holding
    live paths are traced (`_compacted_bounce`); the records then have one lane per padded
    lane, row i in the lane order of bounce i (see `jaxppg.render.vertices`). With ``live``
    (may be traced) only the first ``live`` rays are traced; the others return 0. ``ids [N]``
    (uint32): each ray's path id, which names its random numbers (default: 0 … N − 1).
    """
    n = origin.shape[1]
    if settings.hide_emitters:
        origin = _past_emitters(scene, origin, direction)
    limit = UNBOUNDED_DEPTH if settings.max_depth < 0 else settings.max_depth
    keep = settings.record_vertices > 0
    sampler = BsdfSampler() if guide is None else guide
    size = backend.TRACE_CHUNK
    chunked = n > size
    lanes = -(-n // size) * size if chunked else n
    pad = lanes - n                     # padding lanes start dead
    state = _State(depth=jnp.asarray(0, jnp.int32), origin=jnp.pad(origin, ((0, 0), (0, pad))),
                   direction=jnp.pad(direction, ((0, 0), (0, pad))),
                   throughput=jnp.ones((3, lanes)), radiance=jnp.zeros((3, lanes)),
                   alive=jnp.arange(lanes) < (n if live is None else jnp.minimum(live, n)),
                   prev_pdf=jnp.zeros((lanes,)),
                   prev_delta=jnp.ones((lanes,), bool), tally=_empty_tally(),
                   records=vertices.empty(settings.record_vertices, lanes) if keep else None,
                   index=jnp.arange(lanes, dtype=jnp.uint32) if chunked else None,
                   medium=None if scene.media is None else media_ops.camera_media(scene.media,
                                                                                  lanes),
                   ids=None if ids is None else jnp.pad(ids, (0, pad)),
                   background=(jnp.ones((lanes,), bool)
                               if settings.hide_emitters and scene.materials.opacity is not None else None))
    if chunked:
        step = lambda st: _compacted_bounce(scene, settings, sampler, key, st)
    else:
        step = lambda st: _plain_bounce(scene, settings, sampler, key, st)
    state = jax.lax.while_loop(lambda st: jnp.any(st.alive) & (st.depth < limit), step, state)
    radiance = state.radiance
    if chunked:   # back to path order
        radiance = jnp.zeros_like(radiance).at[:, state.index.astype(jnp.int32)].set(
            radiance, unique_indices=True)[:, :n]
    return radiance, state.tally, state.records
