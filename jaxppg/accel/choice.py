"""Which accelerator a scene gets: ``auto``, ``embree`` or ``bvh``.

``auto`` is Embree (:mod:`.embree`) on JAX's CPU backend when ``embreex`` is installed and
the scene has more than ``build.BRUTE_MAX_TRIS`` triangles, and the JAX BVH (:mod:`.build`,
:mod:`.traverse`; brute force up to that size) otherwise. On an accelerator a host callback
would copy every bounce's rays to the host and back, and the BVH is what runs there; on the
CPU a small scene is traced faster by the fused brute-force loop than through the callback
(the Cornell box: 0.41 against 0.32 Mpaths/s, ``docs/performance.md``), and its programs,
without callbacks, are kept in the persistent compilation cache. Both return an
:class:`~.traverse.Accel` and the triangle ``order`` its hits refer to.
"""
import jax
import jax.numpy as jnp
import numpy as np

from . import embree, triangle
from .build import BRUTE_MAX_TRIS, affine_table, build_bvh, usable_triangles
from .traverse import Accel

ACCELERATORS = ("auto", "embree", "bvh")


def resolve(kind, triangles=None):
    """The accelerator that ``kind`` (one of `ACCELERATORS`) means here for a scene of
    ``triangles`` (None: a large one): ``embree`` or ``bvh``.

    Raises ``ValueError`` for an unknown kind, or ``embree`` without ``embreex``."""
    if kind not in ACCELERATORS:
        raise ValueError(f"accel={kind!r}: choose one of {', '.join(ACCELERATORS)}")
    if kind == "auto":
        large = triangles is None or triangles > BRUTE_MAX_TRIS
        return "embree" if large and jax.default_backend() == "cpu" and embree.available() else "bvh"
    if kind == "embree" and not embree.available():
        raise ValueError("accel='embree': the embreex package is not installed "
                         "(pip install embreex)")
    return kind


def build_accel(p0, p1, p2, kind="auto"):
    """``(accel, order)`` for triangles ``p0, p1, p2 [T, 3]`` with the accelerator `resolve`
    picks for ``kind``: hits report ``prim = k`` for input triangle ``order[k]``;
    degenerate triangles (`build.degenerate`) come last in ``order`` and never hit."""
    if resolve(kind, len(p0)) == "bvh":
        return build_bvh(p0, p1, p2)
    return build_embree(p0, p1, p2)


def build_embree(p0, p1, p2):
    """The Embree ``(accel, order)``: triangles in input order, degenerate ones left out."""
    p0, p1, p2, good, bad = usable_triangles(p0, p1, p2)
    order = np.concatenate([good, bad]).astype(np.int64)
    corners = np.stack([p0[good], p1[good], p2[good]], axis=1)       # [T, 3, 3]
    host = embree.Geometry(corners) if len(good) else None
    tris = affine_table(p0, p1, p2, good)
    scale = float(np.abs(corners).max()) if len(good) else 0.0
    accel = Accel(jnp.asarray(tris), jnp.zeros((0, triangle.ROWS), jnp.float32),
                  jnp.asarray(scale, jnp.float32), "embree", 1, 1, 1, 1, 1,
                  geometry=jnp.asarray(-1 if host is None else host.id, jnp.int32), host=host)
    return accel, order
