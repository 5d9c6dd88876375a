"""Path-tracing throughput: jaxppg against Mitsuba 3 on the same scene, side by side.

    python benchmarks/throughput.py [--scene scenes/cornell-box.xml] [--res 256] [--spp 64]
                                    [--repeats 3] [--nee always]

Both render the same XML at the same resolution and spp; the time is until the pixels are
in a numpy array. Mitsuba 3 runs its `llvm_ad_rgb` variant where LLVM ≥ 16 is found
(DRJIT_LIBLLVM_PATH, or Debian's libllvm19 / 18 / 17 / 16), else `scalar_rgb`, and the
table says which. Medians of `--repeats` runs (after one warm-up each) and their ratio.
Mitsuba does not report rays, so its rays/s use jaxppg's measured rays per path (the same
integrator semantics give the same expected count).
"""
import argparse
import glob
import os
import statistics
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
    scene = mi.load_file(str(scene_path), res=str(res))
    np.asarray(mi.render(scene, spp=spp, seed=999))
    times = []
    for seed in range(repeats):
        t0 = time.perf_counter()
        np.asarray(mi.render(scene, spp=spp, seed=seed))
        times.append(time.perf_counter() - t0)
    return variant, times


def time_jaxppg(scene_path, res, spp, repeats, nee):
    import jaxppg
    from jaxppg.render.driver import render_path
    scene = jaxppg.load_scene(scene_path, res=str(res))
    _, first, _ = render_path(scene, spp=spp, nee=nee, seed=999)
    runs = [render_path(scene, spp=spp, nee=nee, seed=s)[1] for s in range(repeats)]
    return first, runs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "cornell-box.xml"))
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--nee", default="always", choices=("always", "never"))
    args = ap.parse_args()
    paths = args.res * args.res * args.spp

    first, runs = time_jaxppg(args.scene, args.res, args.spp, args.repeats, args.nee)
    jt = statistics.median(r["render_seconds"] for r in runs)
    rays_per_path = statistics.median(r["rays"] for r in runs) / paths
    variant, mt = time_mitsuba(args.scene, args.res, args.spp, args.repeats)
    mt = statistics.median(mt)
    import jax
    print(f"scene {Path(args.scene).name}, {args.res}x{args.res}, {args.spp} spp, nee {args.nee}, "
          f"{first['triangles']} triangles, {os.cpu_count()} cores, jax {jax.__version__} on {first['device']}")
    print(f"{'renderer':<24}{'seconds':>10}{'Mpaths/s':>12}{'Mrays/s':>12}")
    print(f"{'jaxppg':<24}{jt:>10.3f}{paths / jt / 1e6:>12.3f}{paths * rays_per_path / jt / 1e6:>12.3f}")
    print(f"{'mitsuba ' + variant:<24}{mt:>10.3f}{paths / mt / 1e6:>12.3f}{paths * rays_per_path / mt / 1e6:>12.3f}")
    print(f"ratio jaxppg / mitsuba paths/s: {mt / jt:.3f}   rays per path {rays_per_path:.2f}")
    print(f"jaxppg compile seconds {first['compile_seconds']:.2f}; first image incl. compile "
          f"{first['compile_seconds'] + first['render_seconds']:.2f} s")


if __name__ == "__main__":
    main()
