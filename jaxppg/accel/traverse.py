"""Closest-hit and any-hit queries in JAX over an :class:`Accel`.

Two strategies, chosen when the accelerator is built (``Accel.method``, static):

* ``"brute"``: a ``fori_loop`` over all triangles with the triangle as a loop-carried
  constant (a scalar per iteration, broadcast over the rays) and ``Accel.unroll`` triangles per
  iteration, so each iteration is one fused element-wise pass over the ray batch. Faster
  than the tree below several hundred triangles (``build.BRUTE_MAX_TRIS``, measured in
  ``benchmarks/traversal.py``).
* ``"bvh"``: packet traversal of the threaded BVH of :mod:`jaxppg.accel.build`. Rays are
  grouped in packets of ``Accel.packet`` consecutive rays; a packet shares one row pointer
  (with ``layouts = 8``: in the layout ordered for its first ray's direction octant). At an
  interior node's row it goes on to the next row iff *any* of its rays hits the box (slab
  test, culled by each ray's current ``t``), else to the miss link; at a triangle's row it
  tests the triangle and goes to the row's link. One 16-float row is gathered per packet and
  step (XLA CPU gathers cost about 1 ns per element and do not fuse), the tests run on
  ``[S, P]`` blocks. A fixed set of ``S`` packet slots steps in lock-step (``refill`` steps
  at a time) and finished slots are then refilled from the queue of packets
  (:func:`_persistent`), so slow packets never hold the whole batch back.

* ``"embree"``: Intel Embree on the host through a callback (:mod:`.embree`), which returns
  the winning triangle (or the occlusion flag).

The JAX strategies carry only ``(t, prim)`` (`backend.hit_record`); barycentrics are
recomputed once for the winning triangle.
Any-hit sets a ray's ``t`` to -1 at its first hit, which fails every further box and
triangle test for it; a packet whose rays all hit is done. Hits require ``0 < t < tmax``;
a ray with ``d = 0`` hits nothing, and one with ``tmax <= 0`` starts with ``t = -1``, which
fails every box test: the dead lanes of a compacted batch cost one step per packet.
"""
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .. import backend
from . import embree, triangle

BOX_SLACK = 1.0 + 4.0 * 2.0 ** -23   # widens slab exits against rounding (Ize 2013)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Accel:
    """Device-side scene geometry; a pytree (arrays are leaves, the rest is static).

    tris:  float32 [T, 16] per-triangle affine rows (:func:`triangle.affine_rows`), in the
           order returned by ``build_bvh``.
    rows:  float32 [K M, 16] the BVH's node rows (:func:`build.node_rows`) for ``K = layouts``
           depth-first layouts of ``M`` rows (layout k = octant of the ray direction);
           empty for brute force.
    scene_scale: float32 [] max |coordinate| over all vertices (edge tolerance).
    method: "brute", "bvh" or "embree"; unroll: brute-force triangles per loop iteration;
    layouts: 8 (ordered) or 1; packet: rays per packet; slot_div: packets / slots
    (at least 64 slots); refill: steps between slot refills. All static.
    geometry: int32 [] the Embree scene's registry id (``"embree"`` only), and ``host`` its
    `embree.Geometry` (static; it keeps the Embree scene alive).
    """
    tris: jnp.ndarray
    rows: jnp.ndarray
    scene_scale: jnp.ndarray
    method: str = dataclasses.field(metadata=dict(static=True))
    unroll: int = dataclasses.field(metadata=dict(static=True))
    layouts: int = dataclasses.field(metadata=dict(static=True))
    packet: int = dataclasses.field(metadata=dict(static=True))
    slot_div: int = dataclasses.field(metadata=dict(static=True))
    refill: int = dataclasses.field(metadata=dict(static=True))
    geometry: jnp.ndarray = None
    host: object = dataclasses.field(default=None, metadata=dict(static=True))


class Hit(NamedTuple):
    """Closest hit per ray: ``t`` (inf on a miss), ``prim`` (-1 on a miss), barycentrics."""
    t: jnp.ndarray
    prim: jnp.ndarray
    b1: jnp.ndarray
    b2: jnp.ndarray


def _brute(accel, o, d, rs, t, any_hit):
    """Loop over all triangles; returns the updated ``(t, prim)`` (any-hit: ``(t, None)``,
    ``t = -1`` where hit: a lone float carry fuses best).

    The table is padded with all-zero rows to a multiple of ``unroll`` (a zero row never
    hits: its plane test ``|z(o)| > 0`` fails), so every test runs inside the loop: tests
    left outside it compile to separate, much slower kernels (measured ~7x per triangle)."""
    unroll = accel.unroll
    steps = -(-accel.tris.shape[0] // unroll)
    tris = jnp.pad(accel.tris, ((0, steps * unroll - accel.tris.shape[0]), (0, 0)))

    def test(i, rec):
        m = [tris[i, k] for k in range(triangle.TEST_COLUMNS)]
        if any_hit:
            return jnp.where(triangle.intersect(m, o, d, rs, rec)[0], -1.0, rec)
        hit, th, _, _ = triangle.intersect(m, o, d, rs, backend.hit_t(rec))
        return _where(hit, backend.hit_record(th, jnp.full(th.shape, i)), rec)

    def body(j, rec):
        for u in range(unroll):
            rec = test(j * unroll + u, rec)
        return rec

    rec = t if any_hit else backend.hit_record(t, jnp.full(t.shape, -1, jnp.int32))
    rec = lax.fori_loop(0, steps, body, rec)
    return (rec, None) if any_hit else backend.hit_fields(rec)


def _where(mask, new, old):
    """``new`` where ``mask``, else ``old``, for values and `backend.hit_record`s alike."""
    return jax.tree.map(lambda a, b: jnp.where(mask, a, b), new, old)


def _inverse(d):
    """``1 / d`` with zero components replaced by ``±1e-30`` (finite slab distances)."""
    tiny = jnp.where(d < 0, -1e-30, 1e-30)
    return 1.0 / jnp.where(jnp.abs(d) < 1e-30, tiny, d)


def _step(accel, node, rays, rec, any_hit):
    """One traversal step of packets at row ``node [S]``: box test or triangle test.

    ``rec [S, P]`` holds each ray's `backend.hit_record` of ``(t, prim)``."""
    o, d, inv, rs = rays
    end = accel.rows.shape[0] // accel.layouts - 1      # the done row of each layout
    k = node
    if accel.layouts == 8:          # the layout ordered for the packet's first ray
        k = k + (end + 1) * ((d[0, :, 0] < 0).astype(jnp.int32) + 2 * (d[1, :, 0] < 0)
                              + 4 * (d[2, :, 0] < 0))
    row = accel.rows[k]
    col = [row[:, c][:, None] for c in range(triangle.TEST_COLUMNS)]
    link = lax.bitcast_convert_type(row[:, 14], jnp.int32)
    prim = lax.bitcast_convert_type(row[:, 15], jnp.int32)
    leaf = prim >= 0
    t = backend.hit_t(rec)
    t1 = [(col[a] - o[a]) * inv[a] for a in range(3)]
    t2 = [(col[3 + a] - o[a]) * inv[a] for a in range(3)]
    near = jnp.maximum(jnp.maximum(jnp.minimum(t1[0], t2[0]), jnp.minimum(t1[1], t2[1])),
                       jnp.maximum(jnp.minimum(t1[2], t2[2]), 0.0))
    far = jnp.minimum(jnp.minimum(jnp.maximum(t1[0], t2[0]), jnp.maximum(t1[1], t2[1])),
                      jnp.minimum(jnp.maximum(t1[2], t2[2]), t)) * BOX_SLACK
    enter = jnp.any(near <= far, axis=1) & ~leaf
    node = jnp.where(enter, node + 1, link)
    hit, th, _, _ = triangle.intersect(col, o, d, rs, t)
    # `node >= 0` always holds: reading the new node orders this update after the node's,
    # the other reader of the old t, so the record is updated in place (else XLA copies it
    # every step: ~5% of a step, 8% of an any-hit traversal).
    hit = hit & (leaf & (node >= 0))[:, None]
    th = jnp.full(th.shape, -1.0) if any_hit else th
    rec = _where(hit, backend.hit_record(th, jnp.broadcast_to(prim[:, None], th.shape)), rec)
    if any_hit:
        node = jnp.where(jnp.all(backend.hit_t(rec) < 0, axis=1), end, node)
    return node, rec


def _persistent(accel, rays, t0, any_hit):
    """Traverse ``Q`` packets (``rays``: o, d, 1/d ``[3, Q, P]`` and ray scale ``[Q, P]``;
    ``t0 [Q, P]``) with ``S`` packet *slots*; returns ``(t, prim)`` as ``[Q, P]``.

    All slots take ``accel.refill`` steps together; then the finished slots write their
    results back and take the next packets of the queue (a prefix sum over finished slots
    numbers them), so the batch stays full of busy packets until the queue runs dry, and one
    ``while_loop`` (one compilation) serves any ray count.
    """
    q, p = t0.shape
    end = accel.rows.shape[0] // accel.layouts - 1    # the done row
    s = min(q, max(64, q // accel.slot_div))
    start = backend.hit_record(t0, jnp.full(t0.shape, -1, jnp.int32))
    carry = (jnp.int32(s), jnp.arange(s, dtype=jnp.int32), jnp.zeros(s, jnp.int32),
             tuple(x[..., :s, :] for x in rays), jax.tree.map(lambda a: a[:s], start),
             jax.tree.map(lambda a: jnp.zeros((q + 1, p), a.dtype), start))

    def steps_then_refill(c):
        nxt, pid, node, slot, rec, out = c
        node, rec = lax.fori_loop(0, accel.refill,
                                  lambda _, nr: _step(accel, nr[0], slot, nr[1], any_hit),
                                  (node, rec))
        done = node >= end
        row = jnp.where(done, pid, q)                      # row q collects the rest
        out = jax.tree.map(lambda o, r: o.at[row].set(r), out, rec)
        new = nxt + jnp.cumsum(done.astype(jnp.int32)) - 1
        take = done & (new < q)
        src = jnp.minimum(new, q - 1)
        slot = tuple(jnp.where(take[:, None], x[..., src, :], y) for x, y in zip(rays, slot))
        rec = _where(take[:, None], jax.tree.map(lambda a: a[src], start), rec)
        pid = jnp.where(done, jnp.where(take, new, q), pid)
        node = jnp.where(take, 0, node)
        nxt = jnp.minimum(nxt + jnp.sum(done.astype(jnp.int32)), q)
        return nxt, pid, node, slot, rec, out

    out = lax.while_loop(lambda c: jnp.any(c[1] < q), steps_then_refill, carry)[5]
    return backend.hit_fields(jax.tree.map(lambda a: a[:q], out))


def _bvh(accel, o, d, rs, t, any_hit):
    """Packets of consecutive rays, traversed to completion; returns ``(t, prim)``."""
    n = t.shape[0]
    q = -(-n // accel.packet)
    pad = q * accel.packet - n
    # Padding rays get tmax = -1, so every box test fails for them.
    o, d, rs = (jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, pad)]) for x in (o, d, rs))
    t = jnp.pad(t, (0, pad), constant_values=-1.0)
    shape = (q, accel.packet)
    rays = (o.reshape(3, *shape), d.reshape(3, *shape), _inverse(d).reshape(3, *shape),
            rs.reshape(shape))
    t, prim = _persistent(accel, rays, t.reshape(shape), any_hit)
    return t.reshape(-1)[:n], prim.reshape(-1)[:n]


def intersect(accel: Accel, o, d, tmax) -> Hit:
    """Closest hit with ``0 < t < tmax`` of rays ``o, d [3, N]``; see :class:`Hit`."""
    t = jnp.asarray(tmax, jnp.float32)
    if accel.tris.shape[0] == 0:
        return Hit(jnp.full(t.shape, jnp.inf), jnp.full(t.shape, -1, jnp.int32),
                   jnp.zeros(t.shape), jnp.zeros(t.shape))
    t = jnp.where(t > 0, t, -1.0)         # no hit possible: fails every box test at once
    o = jnp.asarray(o, jnp.float32)
    d = jnp.asarray(d, jnp.float32)
    rs = triangle.ray_scale(o, accel.scene_scale)
    if accel.method == "embree":
        prim = embree.closest_prim(accel.geometry, o, d, t)
    else:
        prim = (_brute if accel.method == "brute" else _bvh)(accel, o, d, rs, t, False)[1]
    return backend.once(_winner, accel.tris, o, d, rs, prim)


def _winner(tris, o, d, rs, prim):
    """The :class:`Hit` on triangle ``prim``: t and barycentrics from one gather of the
    winning triangle and one more test (the traversal's arithmetic, so the same t), in the
    triangle's vertex order (`triangle.barycentrics`)."""
    found = prim >= 0
    rows = tris[jnp.maximum(prim, 0)].T
    _, t, ba, bb = triangle.intersect(rows, o, d, rs, jnp.inf)
    b1, b2 = triangle.barycentrics(rows[14], ba, bb)
    return Hit(jnp.where(found, t, jnp.inf), prim,
               jnp.where(found, b1, 0.0), jnp.where(found, b2, 0.0))


def occluded(accel: Accel, o, d, tmax):
    """``bool [N]``: some triangle is hit with ``0 < t < tmax``."""
    tmax = jnp.asarray(tmax, jnp.float32)
    if accel.tris.shape[0] == 0:
        return jnp.zeros(tmax.shape, bool)
    # t < 0 marks a hit; a ray with tmax <= 0 (no hit possible) starts as done.
    t = jnp.where(tmax > 0, tmax, -1.0)
    o = jnp.asarray(o, jnp.float32)
    d = jnp.asarray(d, jnp.float32)
    if accel.method == "embree":
        return embree.any_hit(accel.geometry, o, d, t) & (tmax > 0)
    rs = triangle.ray_scale(o, accel.scene_scale)
    run = _brute if accel.method == "brute" else _bvh
    return (run(accel, o, d, rs, t, True)[0] < 0) & (tmax > 0)
