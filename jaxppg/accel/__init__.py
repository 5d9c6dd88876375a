"""Ray queries over the scene's triangles: closest hit and occlusion of ``[3, N]`` ray batches.

Two accelerators behind one interface (:mod:`.choice`): Intel Embree on the CPU
(:mod:`.embree`, called from jitted code) and a BVH built on the host (:mod:`.build`) and
traversed in JAX (:mod:`.traverse`), which runs on any backend.

``build_accel(p0, p1, p2, kind) -> (Accel, order)``, ``intersect(accel, o, d, tmax) -> Hit``,
``occluded(accel, o, d, tmax) -> bool [N]``; see ``docs/internals.md``.
"""
from .build import build_bvh
from .choice import ACCELERATORS, build_accel, resolve
from .traverse import Accel, Hit, intersect, occluded

__all__ = ["ACCELERATORS", "Accel", "Hit", "build_accel", "build_bvh", "intersect", "occluded",
           "resolve"]
