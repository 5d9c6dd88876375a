"""Speed against error: PT, PPG `paper`, each improvement alone, and `improved`.

    python benchmarks/guiding.py [--res 128] [--spp 256 1024 4096] [--ref-spp 16384] [--methods ...]
                                 [--scenes cornell-box-small-light:never cornell-box-glass:always cornell-box:always]

relMSE = mean over pixels and channels of (x − ref)² / (ref² + 0.01) against a converged
reference (Mitsuba 3 at --ref-spp, cached as out/reference-SCENE-RES-SPP.exr), less the
reference's own share: x and ref being independent, E[(x − ref)²] = bias² + Var x + Var ref,
and Var ref is estimated per pixel from the spread of the reference's 1024-spp chunks (cached
beside it as ...-variance.exr). The header of each table gives that share (the reference's
own relMSE): the raw figure would add it to every method's and so pull ratios towards 1.
For each spp budget every method (--methods, default all) renders at equal spp; PT also
renders for the time the last method (`improved` by default) took (equal time), and so does
that method, given those seconds as its budget (`--time`: iterations double while the next
would leave at least twice its time, then the final one renders until the time is spent;
with the spp budget the final iteration holds half the samples, with the time budget half
the time or more, and its samples cost less than a learning iteration's). Prints one
table per scene, with guided cost per sample relative to PT. Times are render seconds;
compilation is timed apart (last column) for every method alike. "relMSE·s vs PT" is the inverse
efficiency (MSE ∝ 1/time for unbiased estimators): below 1 beats PT at equal time.
"""
import argparse
from pathlib import Path

import numpy as np

import jaxppg
from jaxppg import io
from jaxppg.guiding import parameters
from jaxppg.guiding.integrator import render_ppg
from jaxppg.render.driver import render_path

ROOT = Path(__file__).resolve().parent.parent
# each improvement alone, on top of `paper`
METHODS = {
    "paper": {},
    "paper+inversevar": {"sampleCombination": "inversevar"},
    "paper+filters": {"spatialFilter": "stochastic", "directionalFilter": "box"},
    "paper+learned-alpha": {"bsdfSamplingFractionLoss": "kl"},
}


def rel_mse(image, ref, ref_variance):
    """mean((x − ref)² − Var ref) / (ref² + 0.01): the error of ``image`` alone."""
    return float(np.mean(((image - ref) ** 2 - ref_variance) / (ref ** 2 + 0.01)))


def reference(scene_path, res, spp, variant, cache_dir=ROOT / "out"):
    """Mitsuba 3's image of the scene at ``spp`` (its `path` integrator always uses NEE, which
    converges to the same image) and the variance of that mean per pixel, s² / n over its n
    chunks of (at most) 1024 spp, n ≥ 2; both cached in ``cache_dir``."""
    cache = Path(cache_dir) / f"reference-{scene_path.stem}-{res}-{spp}"
    mean_path, variance_path = Path(f"{cache}.exr"), Path(f"{cache}-variance.exr")
    if mean_path.exists() and variance_path.exists():
        return io.read_exr(mean_path), io.read_exr(variance_path)
    import mitsuba as mi
    mi.set_variant(variant)
    scene = mi.load_file(str(scene_path), res=str(res))
    chunks = max(2, spp // 1024)
    images = [np.asarray(mi.render(scene, spp=spp // chunks, seed=i), np.float64) for i in range(chunks)]
    mean = np.mean(images, axis=0)
    variance = np.var(images, axis=0, ddof=1) / chunks
    mean_path.parent.mkdir(parents=True, exist_ok=True)
    io.write_exr(mean_path, mean)
    io.write_exr(variance_path, variance)
    return mean.astype(np.float32), variance.astype(np.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--spp", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--ref-spp", type=int, default=16384)
    ap.add_argument("--ref-variant", default="scalar_rgb",
                    help="Mitsuba variant of the reference (llvm_ad_rgb is faster where it runs)")
    ap.add_argument("--methods", nargs="+", default=[*METHODS, "improved"],
                    choices=[*METHODS, "improved"], help="guided methods to run (PT always runs)")
    ap.add_argument("--scenes", nargs="+",
                    default=["cornell-box-small-light:never", "cornell-box-glass:always", "cornell-box:always"])
    args = ap.parse_args()
    for item in args.scenes:
        name, nee = item.split(":")
        path = ROOT / "scenes" / f"{name}.xml"
        scene = jaxppg.load_scene(path, res=str(args.res))
        ref, ref_variance = reference(path, args.res, args.ref_spp, args.ref_variant)
        own = float(np.mean(ref_variance / (ref ** 2 + 0.01)))
        print(f"\n{name} ({args.res}x{args.res}, nee {nee}, reference {args.ref_spp} spp, "
              f"its own relMSE {own:.3g}, subtracted from every figure below)")
        print(f"{'spp':>6} {'method':<22}{'relMSE':>12}{'seconds':>10}{'vs PT':>8}{'relMSE·s vs PT':>17}"
              f"{'compile s':>11}")
        for spp in args.spp:
            pt_image, _, pt_stats, *_ = render_path(scene, spp=spp, nee="always" if nee == "always" else "never")
            pt = rel_mse(pt_image, ref, ref_variance)
            pt_cost = pt * pt_stats["render_seconds"]
            print(f"{spp:>6} {'pt':<22}{pt:>12.4g}{pt_stats['render_seconds']:>10.2f}{1.0:>8.2f}{1.0:>17.2f}"
                  f"{pt_stats['compile_seconds']:>11.1f}")
            runs = [(label, parameters.resolve("paper", over)) for label, over in METHODS.items()]
            runs.append(("improved", parameters.resolve("improved")))
            runs = [(label, params) for label, params in runs if label in args.methods]
            for label, params in runs:
                result = render_ppg(scene, params, spp=spp, nee=nee)
                err = rel_mse(result.image, ref, ref_variance)
                cost = err * result.stats["render_seconds"]
                print(f"{spp:>6} {label:<22}{err:>12.4g}{result.stats['render_seconds']:>10.2f}{err / pt:>8.2f}"
                      f"{cost / pt_cost:>17.2f}{result.stats['compile_seconds']:>11.1f}")
            seconds = result.stats["render_seconds"]
            pt_image, _, pt_stats, *_ = render_path(scene, seconds=seconds, nee="always" if nee == "always" else "never")
            pt_t = rel_mse(pt_image, ref, ref_variance)
            print(f"{spp:>6} {'pt, equal time':<22}{pt_t:>12.4g}{pt_stats['render_seconds']:>10.2f}"
                  f"   {label}/pt at equal time {err / pt_t:.2f}; cost per sample "
                  f"{seconds / spp / (pt_stats['render_seconds'] / pt_stats['spp']):.2f}x PT")
            timed = render_ppg(scene, params, seconds=seconds, nee=nee)
            err_t = rel_mse(timed.image, ref, ref_variance)
            print(f"{spp:>6} {label + ', time budget':<22}{err_t:>12.4g}{timed.stats['render_seconds']:>10.2f}"
                  f"   {label}/pt at equal time, both with a time budget {err_t / pt_t:.2f}; "
                  f"{timed.stats['spp']} spp, the final iteration {timed.stats['iterations'][-1]['spp']}")


if __name__ == "__main__":
    main()
