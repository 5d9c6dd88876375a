"""The results report: docs/results.md and its figures in docs/figures/, measured in one run.

    .venv/bin/python benchmarks/report.py [--tiny] [--out DIR] [--cache DIR]

What it measures, per scene of the sweep (each with its NEE setting, as benchmarks/guiding.py):
- relMSE against render time (log–log) for PT (jaxppg's `path`), `paper`, each improvement
  alone on top of `paper` (benchmarks/guiding.py's METHODS) and `improved`, at every spp
  budget (the highest only for some methods and scenes: `DEFAULT`); then, at the render time T that `improved` took for a budget, PT and `improved`
  given T as a time budget, and Mitsuba 3's path tracer (`scalar_rgb`, NEE on) for about T;
- equal-time images (PT, `paper`, `improved`, all with the time budget T of one spp budget)
  with a false-colour map of the relative error |x − ref| / (ref + 0.01) under each;
- `improved` with `sampleCombination` discard and automatic against its inversevar, and the
  inverse-variance weights of its iterations;
and, on the scenes named in the configuration, nearest / stochastic / box splatting at equal
spp, and the learned BSDF selection probability α at the first non-delta vertex of each
camera path. The claims table is decided from those numbers.

relMSE is benchmarks/guiding.py's `rel_mse` against its `reference` (Mitsuba 3, converged,
cached), the reference's own variance removed. Seeds are fixed; every time is a render time
measured in this run, compilation timed apart. About 30 minutes on the project's 2-core CPU
machine, most of it compiling and rendering the guided methods. `--tiny` is the tests'
configuration (16×16, one scene, PT and `improved`, nearly all of its time compiling); it writes only below --out and --cache (and JAX's compilation cache, which
$JAXPPG_CACHE_DIR moves or, empty, switches off, as for the command line).
Also written: results.json, every measured number, in the --cache folder.
"""
import argparse
import datetime
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxppg  # noqa: E402
from jaxppg import accel, io, vecmath  # noqa: E402
from jaxppg.cli import use_compile_cache  # noqa: E402
from jaxppg.guiding import parameters, sdtree  # noqa: E402
from jaxppg.guiding.integrator import render_ppg, selection_probabilities  # noqa: E402
from jaxppg.render import bsdf  # noqa: E402
from jaxppg.render.camera import generate_rays  # noqa: E402
from jaxppg.render.driver import render_path  # noqa: E402
from jaxppg.render.geometry import spawn, surface_at  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from guiding import METHODS, ROOT, reference, rel_mse  # noqa: E402

GUIDED = (*METHODS, "improved")
ALL_METHODS = ("pt", *GUIDED)
MITSUBA_VARIANT = "scalar_rgb"
MITSUBA_SEED = 1 << 20          # the reference's chunks use seeds 0, 1, ...
FILTERS = (("nearest", "nearest"), ("stochastic", "stochastic"), ("box", "box"), ("stochastic", "box"))
COMBINATIONS = ("inversevar", "discard", "automatic")
ALPHA_SAMPLES = 4               # jittered camera rays per pixel of the α map
ALPHA_MAX_DELTA = 8             # delta vertices followed before giving a pixel up
COLOURS = {"pt": "black", "paper": "tab:red", "paper+inversevar": "tab:orange",
           "paper+filters": "tab:purple", "paper+learned-alpha": "tab:brown",
           "improved": "tab:blue", "mitsuba": "tab:green"}


@dataclass(frozen=True)
class Config:
    res: int
    ref_spp: int
    sweep: tuple                 # (spp budget, guided methods at it[, only these scenes]); PT at all
    scenes: tuple                # (scene, NEE) of the sweep
    hard: tuple                  # scenes where guiding should pay
    easy: str                    # the easy, directly lit scene
    metal: str                   # the near-specular scene
    filter_scene: str
    filter_spp: int
    alpha_scenes: tuple          # α maps from `improved` at the highest budget
    combination_spp: tuple       # budgets at which `improved` also runs with discard / automatic
    crop_spp: int                # equal-time images at the time `improved` took for this budget
    readme_scene: str            # whose equal-time figure is also figures/equal-time.png
    equal_time_methods: tuple = ("pt", "paper", "improved")
    filters: tuple = FILTERS     # (spatial, directional) of the filter comparison, nearest first
    crops: dict = field(default_factory=dict)   # scene -> (top, bottom, left, right), fractions
    ref_spp_of: dict = field(default_factory=dict)   # scene -> reference spp other than ref_spp
    seed: int = 0


HARD = ("cornell-box-small-light", "cornell-box-glass")
DEFAULT = Config(
    res=64, ref_spp=8192, ref_spp_of={"cornell-box-glass": 16384},
    # from 128 spp on, a method's budgets share its compiled programs at 64² (batch sizes)
    sweep=((128, GUIDED), (256, GUIDED), (1024, GUIDED), (4096, ("improved",), HARD[:1])),
    scenes=(("cornell-box-small-light", "never"), ("cornell-box-glass", "always"),
            ("cornell-box", "always"), ("cornell-box-metal", "never")),
    hard=HARD, easy="cornell-box", metal="cornell-box-metal",
    filter_scene="cornell-box-small-light", filter_spp=1024,
    alpha_scenes=("cornell-box-metal", "cornell-box"),
    combination_spp=(256, 1024), crop_spp=1024, readme_scene="cornell-box-small-light")
# Every stage once, with as few distinct compiled programs as it takes: at 2 spp a guided
# render is a single (final) iteration, so only the time-budget run compiles a learning pass,
# and PT at 1024 spp is the program of its time-budget run (1024 spp per launch at 16²).
TINY = Config(
    res=16, ref_spp=64,
    sweep=((2, ("improved",)), (1024, ())), equal_time_methods=("pt", "improved"),
    scenes=(("cornell-box", "always"),),
    hard=("cornell-box",), easy="cornell-box", metal="cornell-box",
    filter_scene="cornell-box", filter_spp=2, alpha_scenes=("cornell-box",),
    combination_spp=(2,), crop_spp=2, readme_scene="cornell-box", filters=(FILTERS[0], FILTERS[-1]))


def method_parameters(method, **over):
    """`GuidingParameters` of a guided method of the sweep, with reference-named overrides."""
    if method == "improved":
        return parameters.resolve("improved", over)
    return parameters.resolve("paper", METHODS[method], over)


def pt_nee(nee):
    return "always" if nee == "always" else "never"


def relative_error(image, ref):
    """|x − ref| / (ref + 0.01) per pixel, the mean over the channels."""
    return np.mean(np.abs(image - ref) / (ref + 0.01), axis=-1)


# ------------------------------------------------------------------------------------------
# α at the first non-delta vertex of camera paths


@partial(jax.jit, static_argnums=(1, 2, 3))
def _first_vertex_alpha(arrays, width, height, samples, tree, alphas, key):
    """Mean α over ``samples`` jittered camera paths per pixel, α being that of the SD-tree
    leaf holding the path's first vertex with a non-delta BSDF (delta vertices are followed
    along a sampled lobe); NaN for a pixel none of whose paths reaches one."""
    n = width * height * samples
    pixel = jnp.arange(n, dtype=jnp.int32) % (width * height)
    k_jitter, k_walk = jax.random.split(key)
    origin, direction = generate_rays(arrays.camera, width, height, pixel, vecmath.uniform(k_jitter, (2, n)))
    grid = sdtree.leaf_grid(tree)

    def step(i, carry):
        origin, direction, alive, found = carry
        hit = accel.intersect(arrays.accel, origin, direction, jnp.where(alive, jnp.inf, 0.0))
        s = surface_at(arrays.tris, hit)
        g = bsdf.gather(arrays.materials, arrays.tris.material[s.prim])
        smooth = bsdf.is_smooth(g)
        leaf = sdtree.leaf_index(tree, s.p, grid)[0]
        found = jnp.where(alive & s.valid & smooth, alphas[leaf], found)
        frame = (*vecmath.orthonormal_basis(s.ns), s.ns)
        u = vecmath.uniform(jax.random.fold_in(k_walk, i), (3, n))
        bs = bsdf.sample_at(g, vecmath.to_local(-direction, *frame), u[0], u[1:3])
        d = vecmath.to_world(bs.wo, *frame)
        alive = alive & s.valid & ~smooth & (bs.pdf > 0)
        return spawn(s.p, s.ng, d), d, alive, found

    carry = (origin, direction, jnp.ones(n, bool), jnp.full(n, jnp.nan, jnp.float32))
    found = jax.lax.fori_loop(0, ALPHA_MAX_DELTA, step, carry)[3].reshape(samples, height, width)
    counted = jnp.isfinite(found)
    total = jnp.sum(jnp.where(counted, found, 0.0), axis=0)
    count = jnp.sum(counted, axis=0)
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)


def alpha_map(scene, result, params, seed=0):
    """``[H, W]`` α per pixel from a guided `RenderResult`'s SD-tree (`_first_vertex_alpha`)."""
    alphas = selection_probabilities(result.tree, params)
    return np.asarray(_first_vertex_alpha(scene.arrays, scene.width, scene.height, ALPHA_SAMPLES,
                                          result.tree, alphas, jax.random.key(seed)))


# ------------------------------------------------------------------------------------------
# measurements


def mitsuba_timed(scene_path, res, seconds, seed):
    """Mitsuba 3's `path` (`MITSUBA_VARIANT`) for about ``seconds``: the spp comes from the
    time of warm-up renders (2 spp, then about a quarter of the time, at most a second).
    Returns ``(image, render seconds, spp)``."""
    import mitsuba as mi
    mi.set_variant(MITSUBA_VARIANT)
    scene = mi.load_file(str(scene_path), res=str(res))
    spp = 2
    for _ in range(2):
        t0 = time.perf_counter()
        mi.render(scene, spp=spp, seed=seed)
        per_spp = (time.perf_counter() - t0) / spp
        spp = max(2, int(round(min(seconds / 4, 1.0) / per_spp)))
    spp = max(1, int(round(seconds / per_spp)))
    t0 = time.perf_counter()
    image = np.asarray(mi.render(scene, spp=spp, seed=seed + 1), np.float32)
    return image, time.perf_counter() - t0, spp


class Measurements:
    """Every render of the report, each once: images kept for the figures, numbers in ``runs``."""

    def __init__(self, config, cache_dir):
        self.config, self.cache_dir = config, cache_dir
        self.scenes, self.refs, self.runs, self.images, self.results = {}, {}, [], {}, {}
        self.nee = dict(config.scenes)
        self.mitsuba_count = 0
        self.reference_seconds = {}     # scene -> seconds its reference took here (absent: cached)

    def scene(self, name):
        if name not in self.scenes:
            path = ROOT / "scenes" / f"{name}.xml"
            spp = reference_spp(self.config, name)
            cached = (Path(self.cache_dir) / f"reference-{name}-{self.config.res}-{spp}.exr").exists()
            t0 = time.perf_counter()
            self.refs[name] = reference(path, self.config.res, spp, MITSUBA_VARIANT, self.cache_dir)
            if not cached:
                self.reference_seconds[name] = time.perf_counter() - t0
            ref, variance = self.refs[name]
            print(f"{name}: reference {spp} spp ({time.perf_counter() - t0:.1f} s, "
                  f"its own relMSE {np.mean(variance / (ref ** 2 + 0.01)):.3g})", flush=True)
            self.scenes[name] = jaxppg.load_scene(path, res=str(self.config.res))
        return self.scenes[name]

    def error(self, name, image):
        ref, variance = self.refs[name]
        return rel_mse(image, ref, variance)

    def _record(self, key, image, **numbers):
        name = key[0]
        run = {"scene": name, "method": key[1], "budget": key[2], "value": key[3],
               "relmse": self.error(name, image),
               "mean_relative_error": float(np.mean(relative_error(image, self.refs[name][0]))), **numbers}
        self.runs.append(run)
        self.images[key] = image
        print(f"  {name:<24} {key[1]:<32} {key[2]} {key[3]:<9.4g} relMSE {run['relmse']:<10.4g} "
              f"{run['seconds']:7.2f} s  (compile {run.get('compile_seconds', 0):.1f} s)", flush=True)
        return run

    def find(self, name, method, budget, value):
        return next((r for r in self.runs if (r["scene"], r["method"], r["budget"], r["value"])
                     == (name, method, budget, value)), None)

    def pt(self, name, spp=None, seconds=None):
        key = (name, "pt", "spp" if seconds is None else "time", spp if seconds is None else seconds)
        if self.find(*key) is None:
            image, _, stats, *_ = render_path(self.scene(name), spp=spp, seconds=seconds,
                                              nee=pt_nee(self.nee[name]), seed=self.config.seed)
            self._record(key, image, seconds=stats["render_seconds"],
                         compile_seconds=stats["compile_seconds"], spp=stats["spp"])
        return self.find(*key)

    def guided(self, name, method, spp=None, seconds=None, **over):
        """``method`` of the sweep with reference-named overrides ``over`` (which name it)."""
        label = method + "".join(f" {k}={v}" for k, v in sorted(over.items()))
        key = (name, label, "spp" if seconds is None else "time", spp if seconds is None else seconds)
        if self.find(*key) is None:
            params = method_parameters(method, **over)
            result = render_ppg(self.scene(name), params, spp=spp, seconds=seconds, nee=self.nee[name],
                                seed=self.config.seed)
            iterations = [{k: it[k] for k in ("spp", "seconds", "variance", "weight", "mean_bsdf_fraction")}
                          for it in result.stats["iterations"]]
            self._record(key, result.image, seconds=result.stats["render_seconds"],
                         compile_seconds=result.stats["compile_seconds"], spp=result.stats["spp"],
                         iterations=iterations)
            if name in self.config.alpha_scenes and label == "improved" and spp == top_spp(self.config, name):
                self.results[key] = (result, params)      # its SD-tree, for the α map
        return self.find(*key)

    def mitsuba(self, name, seconds):
        key = (name, "mitsuba", "time", seconds)
        if self.find(*key) is None:
            image, took, spp = mitsuba_timed(ROOT / "scenes" / f"{name}.xml", self.config.res, seconds,
                                             MITSUBA_SEED + 2 * self.mitsuba_count)
            self.mitsuba_count += 1
            self._record(key, image, seconds=took, spp=spp)
        return self.find(*key)


def measure(m: Measurements):
    """All renders of the report, in a fixed order."""
    c = m.config
    t0 = time.perf_counter()
    for name, nee in c.scenes:
        print(f"\n{name} (NEE {nee}), {time.perf_counter() - t0:.0f} s after the start", flush=True)
        m.scene(name)
        for spp, methods in budgets(c, name):
            m.pt(name, spp=spp)
            for method in methods:
                m.guided(name, method, spp=spp)
            if "improved" in methods:
                t = m.guided(name, "improved", spp=spp)["seconds"]
                m.pt(name, seconds=t)
                m.guided(name, "improved", seconds=t)
                m.mitsuba(name, t)
                if spp == c.crop_spp and "paper" in c.equal_time_methods:
                    m.guided(name, "paper", seconds=t)
            if spp in c.combination_spp:
                for mode in COMBINATIONS[1:]:
                    m.guided(name, "improved", spp=spp, sampleCombination=mode)
    print(f"\nfilters on {c.filter_scene}", flush=True)
    for spatial, directional in c.filters:
        filter_run(m, spatial, directional)


def filter_run(m, spatial, directional):
    """`improved` with the given filters on the filter scene (its own settings: no overrides)."""
    c = m.config
    if (spatial, directional) == ("stochastic", "box"):
        return m.guided(c.filter_scene, "improved", spp=c.filter_spp)
    return m.guided(c.filter_scene, "improved", spp=c.filter_spp, spatialFilter=spatial,
                    directionalFilter=directional)


def equal_time(m, name):
    """The equal-time runs of a scene at the crop budget: {method: run} (`equal_time_methods`)."""
    t = m.guided(name, "improved", spp=m.config.crop_spp)["seconds"]
    return {method: m.pt(name, seconds=t) if method == "pt" else m.guided(name, method, seconds=t)
            for method in m.config.equal_time_methods}


def combination_runs(m, name, spp):
    """{mode: run} of `improved` with each sample combination at ``spp``."""
    return {mode: m.guided(name, "improved", spp=spp, **({} if mode == "inversevar" else
                                                        {"sampleCombination": mode}))
            for mode in COMBINATIONS}


def budgets(config, name, *methods):
    """The sweep's (spp, guided methods) of scene ``name``, those with all of ``methods``."""
    return [(entry[0], entry[1]) for entry in config.sweep
            if (len(entry) < 3 or name in entry[2]) and set(methods) <= set(entry[1])]


def top_spp(config, name):
    """The highest spp budget at which `improved` renders scene ``name``."""
    return max(spp for spp, _ in budgets(config, name, "improved"))


def reference_spp(config, name):
    return config.ref_spp_of.get(name, config.ref_spp)


def sweep_text(config):
    """The spp budgets in words, with the methods and scenes of those that are not for all."""
    parts = []
    for entry in config.sweep:
        notes = []
        if len(entry[1]) != len(GUIDED):
            notes.append(", ".join(("PT", *entry[1])) + ("" if entry[1] else " only"))
        if len(entry) > 2:
            notes.append("on " + ", ".join(entry[2]))
        parts.append(f"{entry[0]}" + (f" ({'; '.join(notes)})" if notes else ""))
    return ", ".join(parts)


# ------------------------------------------------------------------------------------------
# claims


def verdict(checks):
    """``checks``: [(label, holds)] → 'holds' / 'does not hold' / 'partly: ...'."""
    failing = [label for label, ok in checks if not ok]
    if not checks:
        return "not measured in this configuration"
    if not failing:
        return "**holds**"
    if len(failing) == len(checks):
        return "**does not hold**"
    return f"**partly**: not at {', '.join(failing)} ({len(checks) - len(failing)} of {len(checks)} hold)"


def g(x):
    return f"{x:.3g}"


def efficiency_ratio(run, base):
    """relMSE·seconds of ``run`` over ``base``'s: below 1, ``run`` is the more efficient (for
    errors ∝ 1/time, the ratio of their relMSE at equal time)."""
    return run["relmse"] * run["seconds"] / (base["relmse"] * base["seconds"])


def claims(m, alpha_means):
    """Rows (claim, what is compared, the numbers, verdict), decided from the runs
    (``alpha_means``: mean α of each α map, quoted)."""
    c = m.config
    rows = []

    checks, numbers = [], []
    for name in c.hard:
        for spp, _ in budgets(c, name, "improved"):
            t = m.guided(name, "improved", spp=spp)["seconds"]
            ratio = efficiency_ratio(m.guided(name, "improved", seconds=t), m.pt(name, seconds=t))
            checks.append((f"{name} {spp}", ratio < 1))
            numbers.append(f"{name}, time of {spp} spp ({t:.1f} s): {g(ratio)}")
    rows.append(("Guiding helps hard scenes",
                 "`improved` / PT at equal time (both given the time budget), relMSE·seconds "
                 "(the relMSE ratio, corrected for the few percent by which the renders' seconds "
                 "differ), below 1",
                 "; ".join(numbers), verdict(checks)))

    checks, numbers = [], []
    for spp, _ in budgets(c, c.easy, "paper"):
        paper, pt = m.guided(c.easy, "paper", spp=spp), m.pt(c.easy, spp=spp)
        efficiency = efficiency_ratio(paper, pt)
        checks.append((f"{spp} spp", efficiency > 1))
        numbers.append(f"{spp} spp: relMSE {g(paper['relmse'] / pt['relmse'])}, relMSE·s {g(efficiency)}")
    rows.append((f"The original (`paper`) hurts easy scenes ({c.easy})",
                 "`paper` / PT: relMSE at equal spp, and relMSE·seconds (inverse efficiency: "
                 "the equal-time ratio where error ∝ 1/time) above 1",
                 "; ".join(numbers), verdict(checks)))

    checks, numbers = [], []
    nearest = filter_run(m, "nearest", "nearest")["relmse"]
    for spatial, directional in c.filters[1:]:
        ratio = filter_run(m, spatial, directional)["relmse"] / nearest
        checks.append((f"{spatial}/{directional}", ratio < 1))
        numbers.append(f"{spatial}/{directional} vs nearest/nearest: {g(ratio)}")
    for spp, _ in budgets(c, c.filter_scene, "paper", "paper+filters"):
        ratio = (m.guided(c.filter_scene, "paper+filters", spp=spp)["relmse"]
                 / m.guided(c.filter_scene, "paper", spp=spp)["relmse"])
        checks.append((f"paper+filters {spp} spp", ratio < 1))
        numbers.append(f"paper+filters / paper, {spp} spp: {g(ratio)}")
    rows.append((f"Filtered splatting removes artefacts ({c.filter_scene})",
                 f"relMSE ratio at equal spp, below 1: `improved` with each filter against "
                 f"nearest/nearest ({c.filter_spp} spp), and `paper+filters` against `paper`",
                 "; ".join(numbers), verdict(checks)))

    checks, numbers = [], []
    for spp, _ in budgets(c, c.metal, "paper", "paper+learned-alpha"):
        learned = m.guided(c.metal, "paper+learned-alpha", spp=spp)["relmse"]
        paper, pt = m.guided(c.metal, "paper", spp=spp)["relmse"], m.pt(c.metal, spp=spp)["relmse"]
        checks.append((f"{spp} spp", learned < paper))
        numbers.append(f"{spp} spp: learned α / paper {g(learned / paper)} (paper / PT {g(paper / pt)}, "
                       f"learned α / PT {g(learned / pt)})")
    top = top_spp(c, c.metal)
    final_alpha = m.guided(c.metal, "improved", spp=top)["iterations"][-1]["mean_bsdf_fraction"]
    if final_alpha is not None:
        numbers.append(f"`improved`'s mean α at {top} spp: {final_alpha:.2f} at the final iteration's vertices")
    numbers += [f"{name}'s α map mean {alpha:.2f}" for name, alpha in alpha_means.items()]
    rows.append((f"Learned α fixes near-specular scenes ({c.metal})",
                 "`paper+learned-alpha` / `paper` relMSE at equal spp, below 1",
                 "; ".join(numbers), verdict(checks)))

    checks, numbers = [], []
    for name, _ in c.scenes:
        for spp in c.combination_spp:
            runs = combination_runs(m, name, spp)
            worst = max(runs["inversevar"]["relmse"] / runs[mode]["relmse"] for mode in COMBINATIONS[1:])
            checks.append((f"{name} {spp} spp", worst <= 1))
            numbers.append(f"{name} {spp} spp: " + ", ".join(
                f"{g(runs['inversevar']['relmse'] / runs[mode]['relmse'])} vs {mode}" for mode in COMBINATIONS[1:]))
        for spp, _ in budgets(c, name, "paper", "paper+inversevar"):
            ratio = (m.guided(name, "paper+inversevar", spp=spp)["relmse"]
                     / m.guided(name, "paper", spp=spp)["relmse"])
            checks.append((f"{name} paper+inversevar {spp} spp", ratio <= 1))
            numbers.append(f"{name} paper+inversevar / paper (automatic) {spp} spp: {g(ratio)}")
    rows.append(("Inverse-variance combination is never worse than discard / automatic",
                 "relMSE of inversevar / the other at equal spp, at most 1: `improved` with each "
                 "combination, and `paper+inversevar` against `paper` (automatic)",
                 "; ".join(numbers), verdict(checks)))
    return rows


# ------------------------------------------------------------------------------------------
# figures


def positive(x):
    return max(x, 1e-12)


def figure_relmse_time(m, name, path):
    c = m.config
    fig, ax = plt.subplots(figsize=(8.4, 4.8))
    sweep_spp = [spp for spp, _ in budgets(c, name)]
    for method in ALL_METHODS:
        runs = [r for r in (m.find(name, method, "spp", spp) for spp in sweep_spp) if r]
        if runs:
            ax.plot([r["seconds"] for r in runs], [positive(r["relmse"]) for r in runs], "o-",
                    color=COLOURS[method], label=f"{method} (spp budgets)")
    for method, label in (("pt", "pt, time budget"), ("improved", "improved, time budget"),
                          ("paper", "paper, time budget"),
                          ("mitsuba", f"Mitsuba 3 path ({MITSUBA_VARIANT}, NEE on)")):
        runs = sorted((r for r in m.runs if r["scene"] == name and r["method"] == method
                       and r["budget"] == "time"), key=lambda r: r["value"])
        if runs:
            ax.plot([r["seconds"] for r in runs], [positive(r["relmse"]) for r in runs],
                    "s--" if method != "mitsuba" else "^:", mfc="none", color=COLOURS[method], label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("render seconds (compilation excluded)")
    ax.set_ylabel("relMSE")
    ax.set_title(f"{name}, {c.res}², NEE {m.nee[name]}: spp budgets {', '.join(map(str, sweep_spp))}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.text(0.01, 0.005, "Mitsuba's seconds are scalar_rgb's on this CPU, not comparable in absolute "
             "terms with jaxppg's (XLA).", fontsize=6)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def window(image, crop):
    if crop is None:
        return image
    h, w = image.shape[:2]
    top, bottom, left, right = crop
    return image[int(top * h):int(bottom * h), int(left * w):int(right * w)]


def figure_images_and_errors(m, name, entries, title, paths):
    """A row of images over a row of relative-error maps; ``entries``: [(caption, run key)]."""
    ref = m.refs[name][0]
    crop = m.config.crops.get(name)
    errors = [window(relative_error(m.images[key], ref), crop) for _, key in entries]
    vmax = max(float(np.percentile(np.concatenate([e.ravel() for e in errors]), 99)), 1e-3)
    n = len(entries)
    fig, axes = plt.subplots(2, n, figsize=(2.6 * n + 0.8, 5.6), squeeze=False)
    for i, ((caption, key), err) in enumerate(zip(entries, errors)):
        image = window(m.images[key], crop)
        reference_crop = window(m.refs[name][0], crop), window(m.refs[name][1], crop)
        axes[0, i].imshow(io.srgb_preview(image), interpolation="nearest")
        axes[0, i].set_title(f"{caption}\nrelMSE {rel_mse(image, *reference_crop):.3g}", fontsize=8)
        shown = axes[1, i].imshow(err, cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
        for ax in axes[:, i]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[1, 0].set_ylabel("|x − ref| / (ref + 0.01)", fontsize=8)
    fig.colorbar(shown, ax=axes[1, :].tolist(), shrink=0.9, label="relative error")
    fig.suptitle(title, fontsize=9)
    for path in paths:
        fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_alpha(m, maps, path):
    names = list(maps)
    fig, axes = plt.subplots(len(names), 2, figsize=(7.2, 3.3 * len(names)), squeeze=False)
    for row, name in zip(axes, names):
        top = top_spp(m.config, name)
        row[0].imshow(io.srgb_preview(m.images[(name, "improved", "spp", top)]), interpolation="nearest")
        row[0].set_title(f"{name}: improved, {top} spp", fontsize=8)
        shown = row[1].imshow(maps[name], cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
        row[1].set_title(f"learned α at the first non-delta vertex (mean {np.nanmean(maps[name]):.2f})",
                         fontsize=8)
        fig.colorbar(shown, ax=row[1], label="α (BSDF sampling probability)")
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figure_combination(m, path):
    c = m.config
    spp = max(c.combination_spp)
    names = [name for name, _ in c.scenes]
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.4), squeeze=False)
    for ax, name in zip(axes[0], names):
        runs = combination_runs(m, name, spp)
        iterations = runs["inversevar"]["iterations"]
        ax.bar(range(len(iterations)), [it["weight"] for it in iterations], color=COLOURS["improved"])
        ax.set_xticks(range(len(iterations)), [str(it["spp"]) for it in iterations], fontsize=7)
        ax.set_xlabel("iteration's spp")
        ax.set_ylabel("inverse-variance weight")
        ax.set_ylim(0, 1)
        ax.set_title(f"{name}, improved {spp} spp\nrelMSE " + ", ".join(
            f"{mode} {runs[mode]['relmse']:.3g}" for mode in COMBINATIONS), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_figures(m, folder):
    """Every figure; returns {name: file name} in the order of the report."""
    c = m.config
    folder.mkdir(parents=True, exist_ok=True)
    files = {}

    def out(key, file_name):
        files[key] = file_name
        return folder / file_name

    for name, _ in c.scenes:
        figure_relmse_time(m, name, out(f"relmse-time {name}", f"relmse-time-{name}.png"))
    for name, _ in c.scenes:
        runs = equal_time(m, name)
        t = runs["improved"]["value"]
        entries = [(f"{method}, {run['spp']} spp", (name, method, "time", t)) for method, run in runs.items()]
        paths = [out(f"equal-time {name}", f"equal-time-{name}.png")]
        if name == c.readme_scene:
            paths.append(out("equal-time", "equal-time.png"))
        figure_images_and_errors(m, name, entries, f"{name}, {c.res}², equal time {t:.2f} s "
                                 f"(the time of improved at {c.crop_spp} spp); error map under each", paths)
    entries = []
    for spatial, directional in c.filters:
        run = filter_run(m, spatial, directional)
        label = (run["method"], "spp", c.filter_spp)
        entries.append((f"{spatial} / {directional}", (c.filter_scene, *label)))
    figure_images_and_errors(m, c.filter_scene, entries,
                             f"{c.filter_scene}, improved at {c.filter_spp} spp with spatial / directional "
                             "filter as shown", [out("filters", "filters.png")])
    maps = {}
    for name in c.alpha_scenes:
        result, params = m.results[(name, "improved", "spp", top_spp(c, name))]
        maps[name] = alpha_map(m.scene(name), result, params, c.seed)
    figure_alpha(m, maps, out("alpha", "alpha.png"))
    figure_combination(m, out("combination", "combination.png"))
    return files, {name: float(np.nanmean(a)) for name, a in maps.items()}


# ------------------------------------------------------------------------------------------
# the document


def machine():
    model = "unknown CPU"
    try:
        model = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                     if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    devices = jax.devices()
    kinds = sorted({f"{d.platform}:{d.device_kind}" for d in devices})
    gpu = "no GPU" if all(d.platform == "cpu" for d in devices) else "accelerator"
    return f"{model}, {os.cpu_count()} cores, {gpu} (JAX devices: {len(devices)} × {', '.join(kinds)})"


def git_commit():
    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    return commit + (" (with uncommitted changes in the working tree)" if git("status", "--porcelain") else "")


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    return "\n".join(lines)


def document(m, files, alpha_means, claim_rows, command, seconds, started):
    c = m.config
    fig = lambda key, alt: f"![{alt}](figures/{files[key]})"
    lines = [
        "# Results: speed against error of PT, PPG `paper`, each improvement and `improved`", "",
        f"Generated by `{command}` — do not edit by hand; rerun it.", "",
        table(["", ""], [
            ("date (UTC)", started.strftime("%Y-%m-%d %H:%M")),
            ("git commit", git_commit()),
            ("machine", machine()),
            ("time the run took", f"{seconds / 60:.1f} min ({seconds:.0f} s), compilation included; "
                                  + (f"references rendered in it ({sum(m.reference_seconds.values()):.0f} s)"
                                     if m.reference_seconds else "references read from the cache")
                                  + (f" but for {', '.join(n for n in m.refs if n not in m.reference_seconds)}"
                                     if m.reference_seconds and len(m.reference_seconds) < len(m.refs) else "")),
            ("configuration", f"{c.res}×{c.res} px; spp budgets {sweep_text(c)}; seed {c.seed}; "
                              f"reference Mitsuba 3 `{MITSUBA_VARIANT}` at {c.ref_spp} spp"
                              + "".join(f", {n} {spp}" for n, spp in c.ref_spp_of.items())),
        ]), "",
        "relMSE = mean over pixels and channels of ((x − ref)² − Var ref) / (ref² + 0.01): "
        "`benchmarks/guiding.py`'s `rel_mse` against its cached `reference`, whose own variance "
        "(from the spread of its chunks) is taken out. Seconds are render seconds measured in this "
        "run, compilation timed apart (the compile column); seeds are fixed, so the equal-spp "
        "figures are deterministic, while the time-budget ones carry the machine's timing noise. "
        "Methods: `pt` is jaxppg's path tracer; `paper` and `improved` the presets; "
        "`paper+inversevar`, `paper+filters` (stochastic spatial, box directional) and "
        "`paper+learned-alpha` (KL loss) each change one setting of `paper`. "
        "\"Time budget\": given the seconds that `improved` took for an spp budget. "
        "Mitsuba 3 renders with NEE on in every scene (its `path` integrator has no switch), in "
        f"`{MITSUBA_VARIANT}` on this CPU: its seconds are plotted and listed, but are not "
        "comparable in absolute terms with jaxppg's. JAX's persistent compilation cache is on, "
        "as for the command line, so compile seconds depend on what earlier runs left there."
        + ("" if c.crops else " The equal-time images are full frames."), "",
        "## Claims", "",
        table(["claim", "compared", "measured", "verdict"], claim_rows), "",
    ]
    for name, nee in c.scenes:
        ref, variance = m.refs[name]
        lines += [f"## {name} (NEE {nee})", "",
                  f"Reference: {reference_spp(c, name)} spp; its own relMSE (subtracted): "
                  f"{np.mean(variance / (ref ** 2 + 0.01)):.3g}.", "",
                  fig(f"relmse-time {name}", f"relMSE against time, {name}"), ""]
        rows = []
        for method in ALL_METHODS:
            cells = []
            for spp, _ in budgets(c, name):
                r = m.find(name, method, "spp", spp)
                cells.append("–" if r is None else f"{g(r['relmse'])} ({r['seconds']:.2f} s)")
            compile_s = [r.get("compile_seconds", 0.0) for r in m.runs
                         if r["scene"] == name and r["method"] == method and r["budget"] == "spp"]
            if compile_s:
                rows.append((f"`{method}`", *cells, f"{max(compile_s):.1f}"))
        lines += ["Equal spp, relMSE (render seconds):", "",
                  table(["method", *[f"{spp} spp" for spp, _ in budgets(c, name)], "compile s (max)"], rows), ""]
        rows = []
        for spp, methods in budgets(c, name):
            if "improved" not in methods:
                continue
            t = m.guided(name, "improved", spp=spp)["seconds"]
            pt, imp, mts = m.pt(name, seconds=t), m.guided(name, "improved", seconds=t), m.mitsuba(name, t)
            paper = m.find(name, "paper", "time", t)
            rows.append((spp, f"{t:.2f}", f"{g(pt['relmse'])} ({pt['spp']} spp)",
                         "–" if paper is None else f"{g(paper['relmse'])} ({paper['spp']} spp)",
                         f"{g(imp['relmse'])} ({imp['spp']} spp)", g(imp["relmse"] / pt["relmse"]),
                         g(efficiency_ratio(imp, pt)),
                         f"{g(mts['relmse'])} ({mts['spp']} spp, {mts['seconds']:.2f} s)"))
        lines += ["Equal time: each given the seconds `improved` took for the spp budget "
                  "(relMSE and the spp it rendered; each stops at the first batch that ends past "
                  "the budget, so their seconds, in out/results.json, differ by a little):", "",
                  table(["spp budget", "seconds", "pt", "paper", "improved", "improved / pt",
                         "improved / pt, relMSE·s",
                         f"Mitsuba 3 ({MITSUBA_VARIANT})"], rows), "",
                  fig(f"equal-time {name}", f"equal-time images, {name}"), ""]
        if name == c.readme_scene:
            lines += [f"(This figure is also `figures/{files['equal-time']}`, the README's.)", ""]
    filter_rows = []
    for spatial, directional in c.filters:
        r = filter_run(m, spatial, directional)
        filter_rows.append((f"{spatial} / {directional}", g(r["relmse"]), g(r["mean_relative_error"]),
                            f"{r['seconds']:.2f}"))
    lines += [f"## Splatting filters ({c.filter_scene}, `improved`, {c.filter_spp} spp)", "",
              "Spatial / directional filter of the records; everything else is `improved`'s "
              "(stochastic / box is `improved` itself). Mean relative error is the mean of the "
              "maps, less dominated by single fireflies than relMSE.", "",
              table(["filters", "relMSE", "mean relative error", "seconds"], filter_rows), "",
              fig("filters", "splatting filters"), "",
              "## Learned α (`improved` at its highest budget)", "",
              "α = sigmoid(θ) of the SD-tree leaf holding the first vertex with a non-delta BSDF of "
              f"each camera path ({ALPHA_SAMPLES} jittered paths per pixel, delta vertices followed "
              "along a sampled lobe), computed from the render's tree with the library's leaf "
              "lookup: the render itself does not return α per pixel. 1 means BSDF sampling only.", "",
              table(["scene", "spp", "mean α over pixels", "mean α at the final iteration's guided vertices"],
                    [(name, top_spp(c, name), f"{alpha_means[name]:.3f}",
                      f"{m.guided(name, 'improved', spp=top_spp(c, name))['iterations'][-1]['mean_bsdf_fraction']:.3f}")
                     for name in c.alpha_scenes]), "",
              fig("alpha", "learned alpha"), "",
              "## Combining the iterations", "",
              "`improved` with `sampleCombination` inversevar (its own), discard and automatic, relMSE at "
              "equal spp; the weights are inversevar's, per iteration.", ""]
    rows = []
    for name, _ in c.scenes:
        for spp in c.combination_spp:
            runs = combination_runs(m, name, spp)
            weights = " / ".join(f"{it['weight']:.2f}" for it in runs["inversevar"]["iterations"])
            rows.append((name, spp, *[g(runs[mode]["relmse"]) for mode in COMBINATIONS], weights))
    lines += [table(["scene", "spp", *COMBINATIONS, "inversevar weights, iteration 0 …"], rows), "",
              fig("combination", "inverse-variance weights"), ""]
    if c is DEFAULT:
        lines += ["Not in the sweep: `material-spheres` (5,778 triangles, several times slower per "
                  "path than the boxes, and none of the claims is about it).", ""]
    return "\n".join(lines)


def check(config):
    """The budgets that the comparisons of every scene use must be ones `improved` renders it at."""
    for name, _ in config.scenes:
        have = {spp for spp, _ in budgets(config, name, "improved")}
        if not {*config.combination_spp, config.crop_spp} <= have:
            raise ValueError(f"{name}: combination_spp and crop_spp must be among {sorted(have)}")
    if config.filter_spp not in {spp for spp, _ in budgets(config, config.filter_scene, "improved")}:
        raise ValueError(f"filter_spp {config.filter_spp}: not a budget of {config.filter_scene}")


def run(config, out, cache, command):
    """Measure, draw and write ``out``/results.md and figures/, and ``cache``/results.json;
    returns the seconds."""
    check(config)
    started_clock = time.perf_counter()
    started = datetime.datetime.now(datetime.timezone.utc)
    use_compile_cache()
    m = Measurements(config, cache)
    measure(m)
    out.mkdir(parents=True, exist_ok=True)
    Path(cache).mkdir(parents=True, exist_ok=True)
    numbers = {"config": asdict(config), "runs": m.runs}
    io.write_json(Path(cache) / "results.json", numbers)          # kept should the figures fail
    files, alpha_means = make_figures(m, out / "figures")
    claim_rows = claims(m, alpha_means)
    seconds = time.perf_counter() - started_clock
    (out / "results.md").write_text(document(m, files, alpha_means, claim_rows, command, seconds, started))
    numbers.update(seconds=seconds, figures=files, alpha_means=alpha_means,
                   claims=[dict(zip(("claim", "compared", "measured", "verdict"), row)) for row in claim_rows])
    io.write_json(Path(cache) / "results.json", numbers)
    print(f"\nwrote {out / 'results.md'} and {len(files)} figures in {out / 'figures'}; "
          f"the run took {seconds:.1f} s ({seconds / 60:.1f} min)")
    return seconds


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="the tests' configuration (seconds)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs",
                    help="folder of results.md and figures/ (default docs/)")
    ap.add_argument("--cache", type=Path, default=ROOT / "out",
                    help="where references are cached and results.json is written (default out/)")
    args = ap.parse_args(argv)
    run(TINY if args.tiny else DEFAULT, args.out, args.cache,
        ".venv/bin/python benchmarks/report.py" + (" --tiny" if args.tiny else ""))


if __name__ == "__main__":
    main()
