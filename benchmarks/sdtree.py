"""SD-tree throughput: records/s with each filter pair, samples+pdfs/s, leaf lookups/s,
refinement and build time, bytes per leaf, on a tree of realistic size (≈ 10³ leaves with a
few hundred D-tree nodes each, learned from cone-shaped radiance), and for comparison BVH
ray casts/s on the bundled Cornell box (random rays from inside the box).

    .venv/bin/python benchmarks/sdtree.py           # 2^16 queries, five filter pairs
    .venv/bin/python benchmarks/sdtree.py --full    # 10^6 queries, all nine filter pairs

Times are the best of a few runs after a warm-up call; compile seconds separately.
"""
import argparse
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxppg.guiding import inspect, sdtree, splat
from jaxppg.guiding.refine import build, refine, split_leaves
from jaxppg.guiding.sdtree import SDTreeConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]


def timed(fn, *args, repeats=3):
    """(compile+first-run seconds, best run seconds)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best


_AXES = np.random.default_rng(5).normal(size=(3, 12))
_AXES = jnp.asarray(_AXES / np.linalg.norm(_AXES, axis=0), jnp.float32)


def cone_directions(key, x):
    """Directions in one of 12 cones (half-width ~0.05 rad) whose axes drift with the
    position, unit ``[3, N]``, and values in [0.5, 2]."""
    n = x.shape[1]
    k1, k2, k3 = jax.random.split(key, 3)
    axis = _AXES[:, jax.random.randint(k1, (n,), 0, 12)] + 0.3 * (x - 0.5)
    w = axis / jnp.linalg.norm(axis, axis=0) + 0.05 * jax.random.normal(k2, (3, n))
    return w / jnp.linalg.norm(w, axis=0), jax.random.uniform(k3, (n,), minval=0.5, maxval=2.0)


def realistic_tree(leaves_log2=10, iterations=5, batch=2 ** 16, d_cap=2 ** 19, rho=0.003):
    """2^leaves_log2 leaves whose D-trees are refined (ρ = ``rho``; a few hundred nodes per
    leaf at the default) from a few iterations of cone-shaped records."""
    tree = sdtree.new(np.zeros(3), np.ones(3), SDTreeConfig(2 ** (leaves_log2 + 1) + 1, d_cap))
    w0 = 2.0 ** leaves_log2 * 0.999
    tree, _, _ = split_leaves(tree._replace(build_weight=tree.build_weight.at[0].set(w0)), 1.0)
    key = jax.random.PRNGKey(0)
    for k in range(iterations):
        tree, _ = refine(tree, k, 4, s_tree_threshold=1e12, d_tree_threshold=rho)
        for _ in range(2):
            key, kx, kw = jax.random.split(key, 3)
            x = jax.random.uniform(kx, (3, batch))
            w, v = cone_directions(kw, x)
            tree, _ = splat.record(tree, x, w, v, jnp.ones(batch), key)
        tree = build(tree)
    return tree


def bvh_rays_per_second(n):
    try:
        from jaxppg.accel import build_bvh, intersect
        from jaxppg.scene import load_description
        desc = load_description(str(ROOT / "scenes" / "cornell-box.xml"))
    except Exception as e:          # the renderer side may not be there yet
        return f"n/a ({type(e).__name__}: {e})"
    accel, _ = build_bvh(desc.p0, desc.p1, desc.p2)
    lo = np.min([desc.p0.min(0), desc.p1.min(0), desc.p2.min(0)], axis=0)
    hi = np.max([desc.p0.max(0), desc.p1.max(0), desc.p2.max(0)], axis=0)
    rng = np.random.default_rng(0)
    o = jnp.asarray((lo + (hi - lo) * rng.uniform(0.1, 0.9, (n, 3))).T, jnp.float32)
    d = rng.normal(size=(3, n))
    d = jnp.asarray(d / np.linalg.norm(d, axis=0), jnp.float32)
    f = jax.jit(intersect)
    first, best = timed(f, accel, o, d, jnp.full(n, jnp.inf, jnp.float32))
    return f"{n / best / 1e6:.3f} Mrays/s (compile {first - best:.1f} s, {desc.p0.shape[0]} triangles)"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="10^6 queries and all filter pairs")
    args = ap.parse_args()
    n = 10 ** 6 if args.full else 2 ** 16
    print(f"device {jax.devices()[0].device_kind}, {n} queries")

    t0 = time.perf_counter()
    tree = jax.block_until_ready(realistic_tree())
    print(f"tree built in {time.perf_counter() - t0:.1f} s (includes compiles)")
    st = inspect.stats(tree)
    print("tree:", {k: (round(v, 1) if isinstance(v, float) else v) for k, v in st.items()})

    key = jax.random.PRNGKey(1)
    kx, kw, ku = jax.random.split(key, 3)
    x = jax.random.uniform(kx, (3, n))
    w, v = cone_directions(kw, x)
    u = jax.random.uniform(ku, (2, n))
    ones = jnp.ones(n)

    first, best = timed(jax.jit(lambda t, x: sdtree.leaf_index(t, x)[0]), tree, x)
    print(f"leaf_index       {n / best / 1e6:7.3f} M/s   (compile {first - best:.1f} s)")
    first, best = timed(jax.jit(lambda t, x: sdtree.leaf_index(t, x, sdtree.leaf_grid(t))[0]), tree, x)
    print(f"  from the grid  {n / best / 1e6:7.3f} M/s   (grid built in the same call)")
    leaf = sdtree.leaf_index(tree, x)[0]

    # the sampling tables change only in refine and build: the renderer makes them once per
    # iteration, so they are made once here too (and timed on their own)
    first, best = timed(sdtree.sampling_tables, tree)
    print(f"sampling tables  {best * 1e3:7.1f} ms    (once per iteration)")
    tables = sdtree.sampling_tables(tree)

    def sample_pdf(t, tables, leaf, u, w):
        ws, ps = sdtree.sample(t, leaf, u, tables)
        return ws, ps, sdtree.pdf(t, leaf, w, tables)

    first, best = timed(jax.jit(sample_pdf), tree, tables, leaf, u, w)
    print(f"sample + pdf     {n / best / 1e6:7.3f} M/s   (compile {first - best:.1f} s)")

    pairs = ([(s, d) for s in splat.FILTERS for d in splat.FILTERS] if args.full else
             [("nearest", "nearest"), ("nearest", "box"), ("stochastic", "stochastic"),
              ("stochastic", "box"), ("box", "nearest")])
    fresh, _ = refine(tree, 4, 4, s_tree_threshold=1e12)
    for sf, df in pairs:
        first, best = timed(lambda t: splat.record(t, x, w, v, ones, key, sf, df), fresh, repeats=2)
        print(f"record {sf:>10}/{df:<10} {n / best / 1e6:7.3f} M/s   (compile {first - best:.1f} s)")

    loaded, _ = splat.record(fresh, x, w, v, ones, key)
    first, best = timed(lambda t: refine(t, 5, 4, s_tree_threshold=4000)[0], build(loaded), repeats=2)
    print(f"refine           {best * 1e3:7.1f} ms    (compile {first - best:.1f} s)")
    first, best = timed(build, loaded, repeats=2)
    print(f"build            {best * 1e3:7.1f} ms    (compile {first - best:.1f} s)")
    print(f"bytes: capacity {st['bytes_capacity'] / 2 ** 20:.1f} MiB, used {st['bytes_used'] / 2 ** 20:.1f} MiB, "
          f"{st['bytes_per_leaf']:.0f} per leaf")
    print("BVH closest hit (Cornell box):", bvh_rays_per_second(n))


if __name__ == "__main__":
    main()
