"""Ray queries by Intel Embree 4 (the ``embreex`` binding) on the CPU, called from jitted code.

The scene's triangles are handed to Embree once (:func:`build_embree`, a robust-mode scene:
watertight edges). A traced query reaches it through ``jax.pure_callback``: the callback
receives the ray batch as host arrays, runs Embree's closest-hit or occlusion query on the
rays that can hit (``tmax > 0``: the dead tail of a compacted wavefront costs nothing),
split into one chunk per CPU core on a thread pool (``embreex`` releases the GIL while it
traces), and returns the primitive index or the occlusion flag. The hit distance and the
barycentrics of the closest hit are then computed in JAX from the winning triangle, with the
same arithmetic as the JAX BVH (:func:`.traverse._winner`), so both accelerators give
bit-identical hits wherever they agree on the triangle.

Embree's ray segment is ``[0, tmax]``; origins are already pushed off their surfaces by the
path tracer (`render.geometry.spawn`), as for Mitsuba 3's own Embree queries.

A compiled program serves every scene of its shapes: the Embree scene is found by a traced
integer (``Accel.geometry``) in a registry of live scenes, and the static part of the
:class:`~.traverse.Accel` (its ``host`` handle) compares equal across scenes.
"""
import concurrent.futures
import functools
import itertools
import os
import weakref

import jax
import jax.numpy as jnp
import numpy as np

CHUNK_MIN = 4096   # rays below which a query is not split across threads

_LIVE = weakref.WeakValueDictionary()   # geometry id -> Geometry
_IDS = itertools.count()
_POOL = None
_DEVICE = None


def available():
    """Whether the ``embreex`` package imports (Embree's shared library loads)."""
    try:
        import embreex.mesh_construction  # noqa: F401
        import embreex.rtcore_scene  # noqa: F401
    except ImportError:
        return False
    return True


class Geometry:
    """The host side of an Embree accelerator: the committed Embree scene and its registry id.

    Equal to every other ``Geometry`` (and hashed alike), so that it can be the static part
    of a pytree without splitting JAX's compilation cache by scene."""

    def __init__(self, triangles):
        from embreex import mesh_construction, rtcore, rtcore_scene
        global _DEVICE
        if _DEVICE is None:
            _DEVICE = rtcore.EmbreeDevice()
        self.scene = rtcore_scene.EmbreeScene(_DEVICE)
        mesh_construction.TriangleMesh(self.scene, np.ascontiguousarray(triangles, np.float32))
        # the first query commits the scene; commit now, before threads share it
        one = np.zeros((1, 3), np.float32)
        self.scene.run(one, one + 1.0, dists=np.zeros(1, np.float32), query="OCCLUDED")
        self.id = next(_IDS) % 2 ** 31
        _LIVE[self.id] = self

    def __eq__(self, other):
        return isinstance(other, Geometry)

    def __hash__(self):
        return hash(Geometry)


def _pool():
    global _POOL
    if _POOL is None:
        _POOL = concurrent.futures.ThreadPoolExecutor(os.cpu_count() or 1)
    return _POOL


def _run(geometry_id, o, d, tmax, query):
    """Embree's ``query`` on the rays with ``tmax > 0`` of ``o, d [3, N]``; ``int32 [N]``:
    the primitive hit (closest hit) or 0 where occluded, -1 otherwise."""
    geometry = _LIVE.get(int(geometry_id))
    if geometry is None:
        raise RuntimeError(f"Embree geometry {int(geometry_id)} was released; "
                           "keep the scene alive while rendering it")
    o, d, tmax = (np.asarray(x) for x in (o, d, tmax))    # the callback gets jax Arrays
    out = np.full(tmax.shape, -1, np.int32)
    # NaN tmax fails `> 0`; non-finite or zero rays hit nothing (as in the JAX BVH)
    can_hit = (tmax > 0) & np.isfinite(o).all(0) & np.isfinite(d).all(0) & (d != 0).any(0)
    live = np.flatnonzero(can_hit)
    if not len(live):
        return out
    origins = np.ascontiguousarray(o[:, live].T, np.float32)
    directions = np.ascontiguousarray(d[:, live].T, np.float32)
    dists = np.ascontiguousarray(tmax[live], np.float32)
    parts = max(1, min(os.cpu_count() or 1, len(live) // CHUNK_MIN))
    bounds = np.linspace(0, len(live), parts + 1).astype(np.int64)

    def chunk(a, b):
        return geometry.scene.run(origins[a:b], directions[a:b], dists=dists[a:b].copy(),
                                  query=query)

    results = list(_pool().map(chunk, bounds[:-1], bounds[1:]))
    out[live] = np.concatenate(results).astype(np.int32)
    return out


def _callback(query, geometry, o, d, tmax):
    shape = jax.ShapeDtypeStruct(tmax.shape, jnp.int32)
    return jax.pure_callback(functools.partial(_run, query=query), shape, geometry, o, d, tmax,
                             vmap_method="sequential")


def closest_prim(geometry, o, d, tmax):
    """``int32 [N]``: the triangle of the closest hit with ``0 <= t <= tmax`` (-1: none) of
    rays ``o, d [3, N]`` in the Embree scene of registry id ``geometry`` (traced int32)."""
    return _callback("INTERSECT", geometry, o, d, tmax)


def any_hit(geometry, o, d, tmax):
    """``bool [N]``: some triangle is hit with ``0 <= t <= tmax`` (never where tmax <= 0)."""
    return _callback("OCCLUDED", geometry, o, d, tmax) >= 0
