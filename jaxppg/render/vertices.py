"""The vertex records of a path tracer's batch: what each path's first K vertices knew when
they sampled their continuation direction ω, and the radiance found after each of them
(docs/algorithm.md §4). A direction sampler that learns (`jaxppg.guiding`) trains on them.

``[K, N]`` arrays (N lanes): position, ω, the throughput *after* the vertex
(β·f·cos/p_final), f·cos, p_final, the BSDF's density p_bsdf and the sampler's p_guide, the
sampler's region of the vertex (``leaf``: `sampler.DirectionSampler.locate`), whether the
lobe was a delta, and which path it belongs to (vectors channel first, ``[3, K, N]``, so
that flattening them to ``[3, K·N]`` moves no data). Row i is in the lane order of bounce i
(a compacted wavefront moves paths between lanes), ``path[i]`` says whose vertex each lane
holds. Every radiance contribution c found later along a path is credited to the vertices
before it, in path order: ``credit[e, :, path] += c`` means "for that path's vertices with
index < e", and the radiance arriving after vertex i is the exclusive reverse cumulative
sum Σ_{e > i} credit[e]. NEE at vertex j credits vertices < j; an emitter hit by ω_{j−1}
credits vertices < j, or, when it was MIS-weighted against NEE, vertices < j − 1 (vertex
j − 1's own emitter hit is left out, as the PPG reference does: NEE covers it).
"""
from typing import NamedTuple

import jax
import jax.numpy as jnp


class VertexRecords(NamedTuple):
    position: jnp.ndarray    # [3, K, N]
    direction: jnp.ndarray   # [3, K, N]
    throughput: jnp.ndarray  # [3, K, N] after the vertex's sampling weight
    f_cos: jnp.ndarray       # [3, K, N]
    pdf: jnp.ndarray         # [K, N] p_final
    p_bsdf: jnp.ndarray      # [K, N]
    p_guide: jnp.ndarray     # [K, N]
    leaf: jnp.ndarray        # [K, N] int32
    delta: jnp.ndarray       # [K, N] bool
    valid: jnp.ndarray       # [K, N] bool: the vertex exists
    path: jnp.ndarray        # [K, N] int32 path of the lane's vertex
    credit: jnp.ndarray      # [K + 1, 3, N] per path: contributions for its vertices before e


def empty(max_vertices: int, n: int) -> VertexRecords:
    k = max_vertices
    z3 = jnp.zeros((3, k, n), jnp.float32)
    z = jnp.zeros((k, n), jnp.float32)
    return VertexRecords(position=z3, direction=z3, throughput=z3, f_cos=z3, pdf=z, p_bsdf=z,
                         p_guide=z, leaf=jnp.zeros((k, n), jnp.int32), delta=jnp.zeros((k, n), bool),
                         valid=jnp.zeros((k, n), bool), path=jnp.zeros((k, n), jnp.int32),
                         credit=jnp.zeros((k + 1, 3, n), jnp.float32))


class BounceRecord(NamedTuple):
    """What one bounce of n lanes adds to the records: vertex ``index`` of the paths of the
    lanes where ``keep`` (as `VertexRecords` holds it), and two contributions credited to
    each lane's path, for its vertices before ``before``."""
    index: jnp.ndarray         # [] int32: the vertex (the bounce's depth)
    keep: jnp.ndarray          # [n] bool: the lane sampled a direction
    path: jnp.ndarray          # [n] int32
    position: jnp.ndarray      # [3, n]
    direction: jnp.ndarray     # [3, n]
    throughput: jnp.ndarray    # [3, n]
    f_cos: jnp.ndarray         # [3, n]
    pdf: jnp.ndarray           # [n]
    p_bsdf: jnp.ndarray        # [n]
    p_guide: jnp.ndarray       # [n]
    leaf: jnp.ndarray          # [n] int32
    delta: jnp.ndarray         # [n] bool
    before: jnp.ndarray        # [2, n] int32
    contribution: jnp.ndarray  # [2, 3, n]


_ROW_FIELDS = ("position", "direction", "throughput", "f_cos", "pdf", "p_bsdf", "p_guide", "leaf",
               "delta", "path")


def add_bounce(rec: VertexRecords, bounce: BounceRecord, offset) -> VertexRecords:
    """Write the bounce's vertex into lanes ``offset, offset + 1, …`` of its row (nothing
    when the index is ≥ K) and credit its contributions. Each row's lanes are written once
    (by its bounce), over zeros: the lanes that keep no vertex are written as zeros."""
    k = rec.pdf.shape[0]

    def write(rec):
        def put(arr, value):         # one [(3,) 1, n] block: no copy of the whole row
            value = jnp.broadcast_to(jnp.asarray(value, arr.dtype), arr.shape[:-2] + bounce.keep.shape)
            new = jnp.where(bounce.keep, value, jnp.zeros((), arr.dtype))
            start = (0,) * (arr.ndim - 2) + (bounce.index, offset)
            return jax.lax.dynamic_update_slice(arr, new[..., None, :], start)

        return rec._replace(valid=put(rec.valid, True),
                            **{f: put(getattr(rec, f), getattr(bounce, f)) for f in _ROW_FIELDS})

    rec = jax.lax.cond(bounce.index < k, write, lambda rec: rec, rec)
    for j in range(2):
        rec = credit(rec, bounce.before[j], bounce.contribution[j], bounce.path)
    return rec


def credit(rec: VertexRecords, before, contribution, path) -> VertexRecords:
    """Credit ``contribution [3, n]`` of paths ``path [n]`` to their vertices with index <
    ``before`` (≥ 0; a traced scalar or one index per lane ``[n]``). One scatter-add into the
    flattened credit array (flat indices: XLA builds no index tuples)."""
    slots, _, lanes = rec.credit.shape
    slot = jnp.clip(jnp.broadcast_to(before, path.shape), 0, slots - 1)
    flat = (slot[None, :] * 3 + jnp.arange(3, dtype=jnp.int32)[:, None]) * lanes + path[None, :]
    summed = rec.credit.reshape(-1).at[flat].add(contribution, mode="drop")
    return rec._replace(credit=summed.reshape(rec.credit.shape))
