"""Differential testing against Mitsuba 3 on random scenes (`random_scenes`).

For one seed, `check_seed` renders the random scene with jaxppg (``path`` with NEE on and off,
and optionally ``ppg``) and with Mitsuba 3, compares them with `estimates.agreement` (block
means and the image mean, tolerances from both renders' variances), and compares per-ray
quantities that Mitsuba's Python API exposes on the same scene (`check_rays`): closest hits
(validity, distance, position, both normals), the emission found there and, where both
renderers choose emitters alike (one area light, no environment), NEE's solid-angle density.

Run more seeds than the test suite does, printing each disagreement with its seed::

    .venv/bin/python tests/differential.py --seeds 1000:1100 [--guided 0.3]
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jaxppg  # noqa: E402
from estimates import MEAN_Z, agreement, render_with_variance  # noqa: E402
from mitsuba_reference import mitsuba_render  # noqa: E402
from random_scenes import random_scene  # noqa: E402

PATH_SPP = 1024
MITSUBA_SPP = 2048
GUIDED_SPP = 512
RAYS = 1024
RETESTS = 2     # renders after a disagreement, each with 4× the samples (`_disagreement`)


def _mitsuba():
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    return mi


def _random_rays(scene, rng, count):
    """Rays from points spread over the scene's bounding box, in uniform directions."""
    lo, hi = scene.bbox_min, scene.bbox_max
    origin = lo + (hi - lo) * rng.uniform(-0.1, 1.1, (count, 3))
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    return origin.astype(np.float32), direction.astype(np.float32)


def check_rays(path, rays=RAYS, seed=0):
    """Per-ray comparison with Mitsuba 3 of the scene at ``path``; a list of messages.

    Hit or miss, and where both hit t and the point (to 1e-4 of the scene size), must agree
    but for at most 0.5 % of the rays: those through a shared edge or between two surfaces
    that meet, where float32 rounding decides (an object placed or shaped wrongly is hit by
    more of the 1024 rays than that). Where both hit the same point: the geometric normal's
    line to 1e-3 (its sign only picks the side rays leave from, which jaxppg reads from the
    direction; Mitsuba's rectangle takes it from the transformed +z, its meshes from the
    winding) — a ray that enters a box next to an edge may hit the neighbouring face's plane
    within jaxppg's edge tolerance (`accel.triangle`), the same point but another face, so
    such rays count against the same 0.5 % — then the shading normal to 1e-3 with its sign,
    the emitted radiance to 1e-4 relative. With one area light and no environment, NEE's density at the hit (jaxppg's
    ``hit_emitter_pdf``, Mitsuba's ``pdf_emitter_direction``) to 1e-3 relative.
    """
    from jaxppg.render import geometry, lights

    mi = _mitsuba()
    ms = mi.load_file(str(path))
    scene = jaxppg.load_scene(path)
    rng = np.random.default_rng(seed)
    o, d = _random_rays(scene, rng, rays)
    arrays, o_t, d_t = scene.arrays, jnp.asarray(o.T), jnp.asarray(d.T)
    hit = geometry.closest_hit(arrays, o_t, d_t, jnp.full((rays,), jnp.inf, jnp.float32))
    surface = geometry.surface(arrays, hit, o_t, d_t)
    emitted = np.asarray(lights.hit_emission(arrays.lights, arrays.tris, surface, d_t)).T
    pdf = np.asarray(lights.hit_emitter_pdf(arrays.lights, surface, d_t, hit.t, arrays.analytic))
    t, p = np.asarray(hit.t), np.asarray(surface.p).T
    ng, ns, valid = np.asarray(surface.ng).T, np.asarray(surface.ns).T, np.asarray(surface.valid)
    emitters = [e for e in ms.emitters()]
    same_choice = len(emitters) == 1 and not emitters[0].is_environment()
    size = float(np.max(np.abs(np.concatenate([scene.bbox_min, scene.bbox_max])))) + 1.0
    problems, mismatched, first_mismatch = [], 0, None
    for i in range(rays):
        ray = mi.Ray3f(mi.Point3f(*map(float, o[i])), mi.Vector3f(*map(float, d[i])))
        si = ms.ray_intersect(ray)
        if bool(si.is_valid()) != bool(valid[i]):
            mismatched += 1
            first_mismatch = first_mismatch or f"ray {i} o={o[i].tolist()} d={d[i].tolist()}: hit {valid[i]}, Mitsuba {bool(si.is_valid())}"
            continue
        if not valid[i]:
            continue
        where = f"ray {i} o={o[i].tolist()} d={d[i].tolist()}"
        if abs(float(si.t) - t[i]) > 1e-4 * size or np.abs(np.array(si.p) - p[i]).max() > 1e-4 * size:
            mismatched += 1
            first_mismatch = first_mismatch or (f"{where}: hit t={t[i]:.6g} p={p[i]}, "
                                                f"Mitsuba t={float(si.t):.6g} p={np.array(si.p)}")
            continue
        if abs(abs(float(np.dot(np.array(si.n), ng[i]))) - 1) > 1e-3:
            mismatched += 1
            first_mismatch = first_mismatch or f"{where}: geometric normal {ng[i]}, Mitsuba {np.array(si.n)}"
            continue
        if np.abs(np.array(si.sh_frame.n) - ns[i]).max() > 1e-3:
            problems.append(f"{where}: shading normal {ns[i]}, Mitsuba {np.array(si.sh_frame.n)}")
        emitter = si.emitter(ms)
        le = np.array(emitter.eval(si)) if emitter is not None else np.zeros(3)
        if np.abs(le - emitted[i]).max() > 1e-4 * max(1.0, np.abs(le).max()):
            problems.append(f"{where}: emitted {emitted[i]}, Mitsuba {le}")
        if same_choice and emitter is not None:
            reference = mi.Interaction3f()
            reference.p = ray.o
            ds = mi.DirectionSample3f(ms, si, reference)
            pdf_ref = float(ms.pdf_emitter_direction(reference, ds))
            if abs(pdf_ref - pdf[i]) > 1e-3 * max(pdf_ref, 1e-6):
                problems.append(f"{where}: NEE density {pdf[i]:.6g}, Mitsuba {pdf_ref:.6g}")
    if mismatched > 0.005 * rays:
        problems.append(f"{mismatched} of {rays} rays hit differently (first: {first_mismatch})")
    return problems


def check_render(path, integrator="path", nee="always", preset="improved", spp=None,
                 mitsuba_spp=MITSUBA_SPP, reference=None, seed=0, defaults=None):
    """`estimates.Agreement` of jaxppg's render of ``path`` (XML ``defaults`` overridden)
    with Mitsuba 3's (``reference``: its `mitsuba_render`, or rendered here)."""
    defaults = defaults or {}
    ref, var_ref = reference if reference is not None else mitsuba_render(path, mitsuba_spp, **defaults)
    scene = jaxppg.load_scene(path, **defaults)
    if integrator == "path":
        ours, var_ours, _ = render_with_variance(scene, spp or PATH_SPP, nee=nee, seed=seed)
    else:
        from jaxppg.guiding import parameters
        from jaxppg.guiding.integrator import render_ppg
        result = render_ppg(scene, parameters.resolve(preset), spp=spp or GUIDED_SPP, nee=nee, seed=seed)
        ours, var_ours = result.image, result.variance
    return agreement(ours, var_ours, ref, var_ref)


def guided_mode(seed):
    """The (preset, nee) pair a guided seed is rendered with, cycling through all six."""
    modes = [(p, n) for p in ("improved", "paper") for n in ("never", "always", "kickstart")]
    return modes[seed % len(modes)]


def _disagreement(path, reference, integrator, nee, preset="improved"):
    """None where jaxppg's render agrees with the Mitsuba ``reference``, else why not.

    A render that disagrees is rendered again with 4× the samples and another seed, and
    only a second disagreement counts: a heavy-tailed estimate (a small light found by BSDF
    sampling alone) often lacks its rare bright samples and then underestimates both its
    mean and its variance, where a real bias only grows more significant with more samples
    (its z-scores double with 4× the samples). So while the worst z-score falls to half or
    less (the estimate converging), one more render with 4× the samples again decides, up to
    `RETESTS` of them.
    """
    spp, seed = (PATH_SPP if integrator == "path" else GUIDED_SPP), 0
    result = check_render(path, integrator, nee=nee, preset=preset, reference=reference)
    tried = []
    while not result.ok:
        converging = not tried or _worst_z(result) <= 0.5 * _worst_z(tried[-1][2])
        tried.append((spp, seed, result))
        if not converging or len(tried) > RETESTS:
            return "; ".join(f"at {n} spp, seed {k}: {r}" for n, k, r in tried)
        spp, seed = 4 * spp, seed + 1
        result = check_render(path, integrator, nee=nee, preset=preset, reference=reference,
                              spp=spp, seed=seed)
    return None


def _worst_z(agreement):
    """The larger of an `Agreement`'s worst block and image-mean |z| relative to its bound."""
    return max(abs(agreement.block_z) / agreement.block_bound, abs(agreement.mean_z) / MEAN_Z)


def check_seed(seed, folder, guided=False, rays=True):
    """Every comparison of random scene ``seed``; returns a list of disagreement messages.

    Each scene compiles programs of its own: the compiled ones are dropped first
    (`jax.clear_caches`), or a process checking many seeds runs out of memory maps."""
    jax.clear_caches()
    path = random_scene(seed).write(folder)
    messages = []
    if rays:
        messages += [f"rays: {m}" for m in check_rays(path, seed=seed)]
    reference = mitsuba_render(path, MITSUBA_SPP)
    runs = [("path", "always", "improved"), ("path", "never", "improved")]
    if guided:
        preset, nee = guided_mode(seed)
        runs.append(("ppg", nee, preset))
    for integrator, nee, preset in runs:
        message = _disagreement(path, reference, integrator, nee, preset)
        if message:
            name = "path" if integrator == "path" else f"ppg {preset}"
            messages.append(f"{name} nee={nee}: {message}")
    return messages


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0:10", help="START:STOP (a range) or a comma list")
    parser.add_argument("--guided", type=float, default=0.25,
                        help="share of the seeds also rendered with ppg (every k-th seed)")
    parser.add_argument("--keep", help="folder to keep the scenes in (default: a temporary one)")
    args = parser.parse_args(argv)
    try:
        if ":" in args.seeds:
            start, stop = map(int, args.seeds.split(":"))
            seeds = range(start, stop)
        else:
            seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds {args.seeds!r}: give START:STOP or a comma list of integers")
    if not 0 <= args.guided <= 1:
        parser.error(f"--guided {args.guided}: must be a share in [0, 1]")
    every = max(1, round(1 / args.guided)) if args.guided > 0 else 0
    failed = 0
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.keep or tmp)
        for seed in seeds:
            start = time.time()
            messages = check_seed(seed, root / str(seed), guided=bool(every) and seed % every == 0)
            failed += bool(messages)
            status = "DISAGREES" if messages else "agrees"
            print(f"seed {seed}: {status} ({time.time() - start:.0f} s) {random_scene(seed).features}", flush=True)
            for m in messages:
                print(f"  seed {seed}: {m}", flush=True)
    print(f"{failed} of {len(seeds)} seeds disagree")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
