"""Ray traversal throughput of the accelerator alternatives (the benchmark behind the choices
in ``jaxppg/accel``): brute force vs packet BVH, unroll / packet size / leaf size / slots, on

  cornell  a room (10 triangles, open front) with two boxes inside: 34 triangles
  5k       the room, a box and an icosphere: ~5,100 triangles
  80k      the room and a finer icosphere: ~82,000 triangles (``--full``)

for camera rays (a pinhole, scanline order: coherent) and diffuse bounce rays (from the
camera rays' hit points, uniform over the hemisphere: incoherent), closest hit and any hit
(tmax = inf). Prints Mrays/s (best of a few runs after one warm-up; the machine may be
shared, so compare rows of one run) and the compile seconds of both queries, then the
brute-force / BVH crossover against triangle count that sets ``BRUTE_MAX_TRIS``.

Variant labels: ``unroll U`` triangles per brute-force loop iteration; ``pP`` rays per
packet, ``leafL`` most triangles per leaf, ``slots/D`` one packet slot per D packets
(``lock-step``: all packets at once, no refills), ``refillR`` steps between slot refills,
``8 ordered layouts`` front-to-back node orders per direction octant (see
``jaxppg/accel/build.py`` and ``traverse.py``).

    .venv/bin/python benchmarks/traversal.py          # a minute or two
    .venv/bin/python benchmarks/traversal.py --full   # more variants and the 80k scene
"""
import argparse
import time

import jax
import numpy as np
import trimesh

from jaxppg.accel import build_bvh, intersect, occluded


def _box(lo, hi):
    m = trimesh.creation.box(bounds=[lo, hi])
    return m.vertices[m.faces]


def scene(name):
    room = _box([-1, -1, -1], [1, 1, 1])
    room = room[np.abs(room[:, :, 2] - 1).max(1) > 0]          # drop the front wall (z = 1)
    tall = _box([-0.6, -1, -0.5], [-0.1, 0.2, 0.0])
    short = _box([0.1, -1, 0.0], [0.6, -0.4, 0.5])
    parts = [room, tall, short]
    if name != "cornell":
        ball = trimesh.creation.icosphere(subdivisions=4 if name == "5k" else 6, radius=0.35)
        ball.apply_translation([0.35, -0.05, 0.25])
        parts = [room, tall, ball.vertices[ball.faces]]
    v = np.concatenate(parts).astype(np.float32)
    return [v[:, k] for k in range(3)]


def camera_rays(n, width=256):
    """Pinhole at z = 3.5 looking down -z, 40 degree field of view, scanline order."""
    h = n // width
    y, x = np.meshgrid((np.arange(h) + 0.5) / h * 2 - 1, (np.arange(width) + 0.5) / width * 2 - 1,
                       indexing="ij")
    s = np.tan(np.radians(20))
    d = np.stack([x.ravel() * s, y.ravel() * s * h / width, -np.ones(n)])
    o = np.zeros((3, n))
    o[2] = 3.5
    return o.astype(np.float32), (d / np.linalg.norm(d, axis=0)).astype(np.float32)


def bounce_rays(tris, n, seed=0):
    """Uniform hemisphere directions from the camera rays' closest hits (misses re-aimed)."""
    o, d = camera_rays(n)
    accel, order = build_bvh(*tris)
    hit = jax.jit(intersect)(accel, o, d, np.full(n, np.inf, np.float32))
    t = np.where(np.isfinite(hit.t), hit.t, 1.0)
    p0, p1, p2 = (x[order][np.maximum(np.asarray(hit.prim), 0)] for x in tris)
    nrm = np.cross(p1 - p0, p2 - p0)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm *= -np.sign(np.einsum("ij,ji->i", nrm, d))[:, None]      # facing the camera
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w *= np.sign(np.einsum("ij,ij->i", w, nrm))[:, None]
    x = o.T + t[:, None] * d.T + 1e-4 * nrm
    return x.T.astype(np.float32), w.T.astype(np.float32)


def measure(fn, accel, o, d, tmax, repeats=3):
    f = jax.jit(fn)
    t0 = time.perf_counter()
    jax.block_until_ready(f(accel, o, d, tmax))
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(accel, o, d, tmax))
        best = min(best, time.perf_counter() - t0)
    return o.shape[1] / best / 1e6, compile_s


def variants(full):
    """(label, build_bvh options) alternatives to compare; the first two are the defaults."""
    v = [("brute unroll 8", dict(method="brute")),
         ("bvh p8 leaf4 slots/16 refill12", dict(method="bvh"))]
    if full:
        v += [("brute unroll 1", dict(method="brute", unroll=1)),
              ("bvh p16 leaf4 slots/16 refill12", dict(method="bvh", packet=16)),
              ("bvh p4 leaf4 slots/16 refill12", dict(method="bvh", packet=4)),
              ("bvh p1 leaf4 slots/16 refill12", dict(method="bvh", packet=1)),
              ("bvh p8 leaf1 slots/16 refill12", dict(method="bvh", leaf_size=1)),
              ("bvh p8 leaf8 slots/16 refill12", dict(method="bvh", leaf_size=8)),
              ("bvh p8 leaf4 slots/16 refill12 8 ordered layouts", dict(method="bvh", layouts=8)),
              ("bvh p8 leaf4 slots/4 refill12", dict(method="bvh", slot_div=4)),
              ("bvh p8 leaf4 slots/64 refill12", dict(method="bvh", slot_div=64)),
              ("bvh p8 leaf4 slots/16 refill4", dict(method="bvh", refill=4)),
              ("bvh p8 leaf4 lock-step", dict(method="bvh", slot_div=1))]
    return v


def crossover(n=16384):
    """Bounce-ray closest-hit Mrays/s of brute force and BVH against triangle count."""
    print("\ncrossover (bounce rays, closest hit):")
    for rings in (4, 8, 12, 16, 20, 24, 32, 52):
        ball = trimesh.creation.uv_sphere(radius=0.35, count=[rings, rings])
        v = np.concatenate([np.stack(scene("cornell"), 1), ball.vertices[ball.faces]]).astype(np.float32)
        tris = [v[:, k] for k in range(3)]
        o, d = bounce_rays(tris, n)
        tmax = np.full(n, np.inf, np.float32)
        row = [f"T={len(v):5d}"]
        for method in ("brute", "bvh"):
            accel, _ = build_bvh(*tris, method=method)
            row.append(f"{method} {measure(intersect, accel, o, d, tmax)[0]:7.3f}")
        print("  " + "   ".join(row), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="all variants and the 80k scene")
    ap.add_argument("--rays", type=int, default=1 << 16)
    args = ap.parse_args()
    print(f"device: {jax.devices()[0].device_kind}, {args.rays} rays per batch")
    print(f"{'scene':8s} {'T':>6s} {'variant':48s} {'rays':7s} {'closest':>9s} {'any-hit':>9s} "
          f"{'compile s':>9s}")
    for name in ["cornell", "5k"] + (["80k"] if args.full else []):
        tris = scene(name)
        ntri = len(tris[0])
        rays = {"camera": camera_rays(args.rays), "bounce": bounce_rays(tris, args.rays)}
        for label, options in variants(args.full):
            if options["method"] == "brute" and ntri > 10000:
                continue
            accel, _ = build_bvh(*tris, **options)
            for kind, (o, d) in rays.items():
                # Brute force on thousands of triangles is slow: a smaller batch suffices.
                n = o.shape[1] if accel.method == "bvh" or ntri < 1000 else 4096
                o, d = o[:, :n], d[:, :n]
                tmax = np.full(n, np.inf, np.float32)
                closest, c1 = measure(intersect, accel, o, d, tmax)
                anyhit, c2 = measure(occluded, accel, o, d, tmax)
                print(f"{name:8s} {ntri:6d} {label:48s} {kind:7s} {closest:9.3f} {anyhit:9.3f} "
                      f"{c1 + c2:9.1f}", flush=True)
    crossover()


if __name__ == "__main__":
    main()
