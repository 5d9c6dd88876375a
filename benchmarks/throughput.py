"""Path-tracing throughput: jaxppg against Mitsuba 3 on the same scene, side by side.

    python benchmarks/throughput.py [--scene scenes/cornell-box.xml | --scene large]
                                    [--res 256] [--spp 64] [--repeats 3] [--nee always]
                                    [--accel embree,bvh] [--integrators path,ppg]

Both render the same XML at the same resolution and spp; the time is until the pixels are
in a numpy array. jaxppg runs once per accelerator of ``--accel``; scene loading (parsing
and the accelerator's build) is timed apart from rendering. ``--scene large`` generates the
scene of `large_scene.py` (~1.3M triangles, ``--subdivisions`` sets its size) in a
temporary folder. Mitsuba 3 runs its `llvm_ad_rgb` variant where LLVM ≥ 16 is found
(DRJIT_LIBLLVM_PATH, or Debian's libllvm19 / 18 / 17 / 16), else `scalar_rgb`, and the
table says which. Medians of `--repeats` runs (after one warm-up each) and their ratio.
Mitsuba does not report rays, so its rays/s use jaxppg's measured rays per path (the same
integrator semantics give the same expected count).
"""
import argparse
import glob
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def find_llvm():
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    for version in (19, 18, 17, 16):
        hits = sorted(glob.glob(f"/usr/lib/*/libLLVM-{version}.so*") + glob.glob(f"/usr/lib/llvm-{version}/lib/libLLVM*.so*"))
        if hits:
            return hits[0]
    return None


def time_mitsuba(scene_path, res, spp, repeats):
    llvm = find_llvm()
    if llvm:
        os.environ["DRJIT_LIBLLVM_PATH"] = llvm
    import mitsuba as mi
    variant = "scalar_rgb"
    if llvm:
        try:
            mi.set_variant("llvm_ad_rgb")
            variant = "llvm_ad_rgb"
        except (ImportError, RuntimeError):
            pass
    mi.set_variant(variant)
    t0 = time.perf_counter()
    scene = mi.load_file(str(scene_path), res=str(res))
    load = time.perf_counter() - t0
    np.asarray(mi.render(scene, spp=spp, seed=999))
    times = []
    for seed in range(repeats):
        t0 = time.perf_counter()
        np.asarray(mi.render(scene, spp=spp, seed=seed))
        times.append(time.perf_counter() - t0)
    return variant, load, times


def time_jaxppg(scene_path, res, spp, repeats, nee, accel, integrator):
    """``(load seconds, first run's stats, the timed runs' stats)`` of ``integrator``
    (``path``, or ``ppg`` with the `improved` parameters)."""
    import jaxppg
    from jaxppg.guiding import parameters
    from jaxppg.guiding.integrator import render_ppg
    from jaxppg.render.driver import render_path
    t0 = time.perf_counter()
    scene = jaxppg.load_scene(scene_path, accel=accel, res=str(res))
    load = time.perf_counter() - t0
    if integrator == "path":
        render = lambda seed: render_path(scene, spp=spp, nee=nee, seed=seed).stats
    else:
        params = parameters.resolve("improved")
        render = lambda seed: render_ppg(scene, params, spp=spp, nee=nee, seed=seed).stats
    first = render(999)
    return load, first, [render(s) for s in range(repeats)]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell-box.xml"))
    ap.add_argument("--subdivisions", type=int, default=8, help="size of --scene large")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--nee", default="always", choices=("always", "never"))
    ap.add_argument("--accel", default="embree,bvh", help="jaxppg accelerators, comma-separated")
    ap.add_argument("--integrators", default="path", help="jaxppg integrators, comma-separated: path, ppg")
    args = ap.parse_args()
    if "path" not in args.integrators.split(","):
        ap.error("--integrators: path is needed (the rays per path and the guided cost come from it)")
    with tempfile.TemporaryDirectory() as folder:
        scene = args.scene
        if scene == "large":
            from large_scene import write_large_scene
            scene = write_large_scene(folder, args.subdivisions)[0]
        report(scene, args)


def report(scene, args):
    import jax
    paths = args.res * args.res * args.spp
    rows, seconds_of = [], {}
    for accel in args.accel.split(","):
        for integrator in args.integrators.split(","):
            load, first, runs = time_jaxppg(scene, args.res, args.spp, args.repeats, args.nee, accel, integrator)
            seconds = statistics.median(r["render_seconds"] for r in runs)
            seconds_of[first["accel"], integrator] = seconds
            name = f"jaxppg {first['accel']}" + ("" if integrator == "path" else f" {integrator}")
            rows.append((name, load, seconds, first))
            if integrator == "path":
                rays_per_path = statistics.median(r["rays"] for r in runs) / paths
    variant, load, mt = time_mitsuba(scene, args.res, args.spp, args.repeats)
    mt = statistics.median(mt)
    print(f"scene {Path(scene).name}, {args.res}x{args.res}, {args.spp} spp, nee {args.nee}, "
          f"{first['triangles']} triangles, {os.cpu_count()} cores, jax {jax.__version__} on {first['device']}")
    print(f"{'renderer':<24}{'load s':>8}{'render s':>10}{'Mpaths/s':>10}{'Mrays/s':>10}"
          f"{'vs Mitsuba':>12}{'compile s':>11}")
    for name, load_s, seconds, stats in rows + [(f"mitsuba {variant}", load, mt, None)]:
        compile_s = f"{stats['compile_seconds']:>11.2f}" if stats else ""
        print(f"{name:<24}{load_s:>8.2f}{seconds:>10.3f}{paths / seconds / 1e6:>10.3f}"
              f"{paths * rays_per_path / seconds / 1e6:>10.3f}{mt / seconds:>12.3f}{compile_s}")
    print(f"rays per path {rays_per_path:.2f} (jaxppg's count of path, used for Mitsuba's rays/s too)")
    for (accel, integrator), seconds in seconds_of.items():
        if integrator != "path" and (accel, "path") in seconds_of:
            print(f"{integrator} cost per sample relative to path with {accel}: "
                  f"{seconds / seconds_of[accel, 'path']:.2f}")


if __name__ == "__main__":
    main()
