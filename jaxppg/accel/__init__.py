"""BVH: built once on the host (:mod:`.build`), traversed in JAX (:mod:`.traverse`).

``build_bvh(p0, p1, p2) -> (Accel, order)``, ``intersect(accel, o, d, tmax) -> Hit``,
``occluded(accel, o, d, tmax) -> bool [N]``; see ``docs/internals.md``.
"""
from .build import build_bvh
from .traverse import Accel, Hit, intersect, occluded

__all__ = ["Accel", "Hit", "build_bvh", "intersect", "occluded"]
