"""Host-side BVH build time (`jaxppg.accel.build`) against triangle count, on

  5k, 80k  the scenes of ``benchmarks/traversal.py`` (a room, a box, an icosphere)
  370k     an icosphere (327,680 triangles) over a displaced grid (41,472)
  2M       a finer icosphere (1,310,720) over a finer grid (720,000)

Prints the median of a few runs (the machine may be shared) of ``build_tree`` alone and of
``build_bvh`` end to end (degenerate test, tree, affine rows, node rows, device transfer),
the tree's SAH cost (interior nodes' area / root area times ``C_TRAV``, leaves' times their
triangle count), and for the two small scenes the traversal Mrays/s of
``benchmarks/traversal.py`` (camera and bounce rays, closest hit). ``--against FILE`` builds
with another version of ``build.py`` too, side by side (e.g. the committed one:
``git show HEAD:jaxppg/accel/build.py > /tmp/build_head.py``).

    .venv/bin/python benchmarks/bvh_build.py                      # a few minutes
    .venv/bin/python benchmarks/bvh_build.py --sizes 5k 80k --against /tmp/build_head.py
"""
import argparse
import importlib.util
import time

import numpy as np
import trimesh

import traversal
from jaxppg.accel import build, intersect

SIZES = ["5k", "80k", "370k", "2M"]


def _grid(n):
    """A displaced ``n x n`` grid below the unit sphere: ``2 n^2`` triangles."""
    u = np.linspace(-1.5, 1.5, n + 1)
    x, y = np.meshgrid(u, u, indexing="ij")
    z = -1.2 + 0.1 * np.sin(7 * x) * np.cos(5 * y) + 0.03 * np.sin(23 * x + 11 * y)
    v = np.stack([x, z, y], -1).reshape(-1, 3)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)).ravel()
    faces = np.concatenate([np.stack([i, i + n + 1, i + 1], 1),
                            np.stack([i + 1, i + n + 1, i + n + 2], 1)])
    return v[faces]


def scene(name):
    """``[p0, p1, p2]`` float32 ``[T, 3]`` of a benchmark scene."""
    if name in ("5k", "80k"):
        return traversal.scene(name)
    sub, n = {"370k": (7, 144), "2M": (8, 600)}[name]
    ball = trimesh.creation.icosphere(subdivisions=sub)
    v = np.concatenate([ball.vertices[ball.faces], _grid(n)]).astype(np.float32)
    return [v[:, k] for k in range(3)]


def sah_cost(tree):
    lo, hi = tree.lo[0].astype(np.float64), tree.hi[0].astype(np.float64)
    e = np.maximum(hi - lo, 0.0)
    a = e[:, 0] * e[:, 1] + e[:, 1] * e[:, 2] + e[:, 2] * e[:, 0]
    return float(np.sum(a / a[0] * np.where(tree.count[0] == 0, build.C_TRAV, tree.count[0])))


def median_seconds(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def load(path):
    """Another ``build.py`` as a module of ``jaxppg.accel`` (its relative imports resolve)."""
    spec = importlib.util.spec_from_file_location("jaxppg.accel._against", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def trace(module, tris, rays):
    """Closest-hit Mrays/s of camera and bounce rays through ``module``'s BVH."""
    accel, _ = module.build_bvh(*tris, method="bvh")
    out = []
    for o, d in rays:
        tmax = np.full(o.shape[1], np.inf, np.float32)
        out.append(max(traversal.measure(intersect, accel, o, d, tmax)[0] for _ in range(2)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=SIZES, choices=SIZES)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--against", help="another build.py to compare with")
    ap.add_argument("--rays", type=int, default=1 << 16)
    args = ap.parse_args()
    builders = [("this", build)] + ([("against", load(args.against))] if args.against else [])
    print(f"{'scene':6s} {'T':>8s} {'builder':8s} {'build_tree s':>12s} {'build_bvh s':>11s} "
          f"{'SAH':>7s} {'camera':>7s} {'bounce':>7s}  (Mrays/s, closest hit)")
    for name in args.sizes:
        tris = scene(name)
        rays = None
        if name in ("5k", "80k"):
            rays = [traversal.camera_rays(args.rays), traversal.bounce_rays(tris, args.rays)]
        for label, module in builders:
            tree = module.build_tree(*tris, 4, 1)
            t_tree = median_seconds(lambda: module.build_tree(*tris, 4, 1), args.repeats)
            t_bvh = median_seconds(lambda: module.build_bvh(*tris), args.repeats)
            speed = "".join(f" {r:7.3f}" for r in trace(module, tris, rays)) if rays else ""
            print(f"{name:6s} {len(tris[0]):8d} {label:8s} {t_tree:12.2f} {t_bvh:11.2f} "
                  f"{sah_cost(tree):7.3f}{speed}", flush=True)


if __name__ == "__main__":
    main()
