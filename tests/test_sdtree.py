"""SD-tree queries: the direction map, pdf normalisation, sample-vs-pdf consistency, lookup.

Random D-trees are built here on the host (numpy) and written into the sampling pool, so
the JAX descents are checked against an independent host enumeration of the leaf cells.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as sps

from jaxppg.guiding import alpha, directions, inspect, refine, sdtree
from jaxppg.guiding.sdtree import DTreePool, SDTreeConfig


def square_pdf(pool, root, uv):
    """Density on the unit square of the (built) D-trees at ``root [N]`` at ``uv [2, N]``."""
    return sdtree._square_density(pool, sdtree.leaf_quadrant(pool, root, uv), sdtree._root_norm(pool, root))


def square_sample(pool, root, u):
    """A point drawn from the (built) D-trees at ``root`` with the lane seeds of ``u [2, N]``:
    ``(uv [2, N], p_square [N])``."""
    seed = sdtree.lane_seed(u)
    slot = sdtree.descend(pool, root, jnp.zeros(u.shape, jnp.uint32), seed=seed,
                          drawing=jnp.ones(root.shape, bool), thresholds=sdtree._quadrant_splits(pool))
    return sdtree._place(pool, slot, seed), sdtree._square_density(pool, slot, sdtree._root_norm(pool, root))


# ---------------------------------------------------------------- host-side random D-trees
def random_dtree(rng, max_depth=20, p_split=0.3, chain=True):
    """Random quadtree as host lists: ``child [n, 4]``, leaf energies in ``sums [n, 4]``.

    Each quadrant splits with probability ``p_split``; with ``chain`` one random path is
    forced down to depth ``max_depth`` (cells of side 2^-20). A quarter of the leaf quadrants
    are empty; the others get log-uniform energies over six decades.
    """
    child, sums, depth = [[-1] * 4], [[0.0] * 4], [1]
    chain_path = rng.integers(0, 4, size=max_depth) if chain else None
    stack = [(0, 1, True)]
    while stack:
        n, d, on_chain = stack.pop()
        for i in range(4):
            forced = on_chain and chain_path[d - 1] == i
            if d < max_depth and (forced or (d < 8 and rng.random() < p_split)):
                child[n][i] = len(child)
                child.append([-1] * 4); sums.append([0.0] * 4); depth.append(d + 1)
                stack.append((child[n][i], d + 1, forced))
            else:
                sums[n][i] = 0.0 if rng.random() < 0.25 else 10.0 ** rng.uniform(-3, 3)
    child, sums = np.array(child, np.int32), np.array(sums, np.float64)
    for n in np.argsort(depth)[::-1]:          # interior sums from the children, deepest first
        for i in range(4):
            if child[n, i] >= 0:
                sums[n, i] = sums[child[n, i]].sum()
    return child, sums, np.array(depth, np.int32)


def leaf_cells(child, sums, node=0, u0=0.0, v0=0.0, size=1.0, dens=1.0):
    """Host enumeration of leaf cells: list of ``(u0, v0, side, density on the square)``."""
    out = []
    tot = sums[node].sum()
    for i in range(4):
        h = size / 2
        cu, cv = u0 + (i & 1) * h, v0 + (i >> 1) * h
        d = dens * 4 * sums[node, i] / tot if tot > 0 else 0.0
        if child[node, i] >= 0 and sums[node, i] > 0:
            out += leaf_cells(child, sums, child[node, i], cu, cv, h, d)
        else:
            out.append((cu, cv, h, d))
    return out


def install(tree, dtrees):
    """Write host D-trees into ``tree``'s sampling pool, one per spatial leaf (weight 1)."""
    d_cap = tree.sampling.child.shape[0]
    child = np.full((d_cap, 4), -1, np.int32)
    sums = np.zeros((d_cap, 4), np.float32)
    up = np.full(d_cap, -1, np.int32)
    depth = np.zeros(d_cap, np.int32)
    corner = np.zeros((2, d_cap), np.float32)
    leaves = np.nonzero(np.asarray(sdtree.is_leaf(tree)))[0]
    roots = np.zeros(tree.s_child.shape[0], np.int32)
    off = 0
    for leaf, (c, s, d) in zip(leaves, dtrees):
        n = len(c)
        child[off:off + n] = np.where(c >= 0, c + off, -1)
        sums[off:off + n] = s
        depth[off:off + n] = d
        for a in range(n):
            for i in range(4):
                if c[a, i] >= 0:       # children come after their parents
                    up[off + c[a, i]] = 4 * (off + a) + i
                    corner[:, off + c[a, i]] = corner[:, off + a] + np.array([i & 1, i >> 1]) * 0.5 ** d[a]
        roots[leaf] = off
        off += n
    pool = DTreePool(jnp.asarray(child), jnp.asarray(sums), jnp.asarray(up), jnp.asarray(depth),
                     jnp.asarray(corner), jnp.int32(off))
    weight = np.zeros(tree.s_child.shape[0], np.float32)
    weight[leaves] = 1.0
    return tree._replace(sampling=pool, samp_root=jnp.asarray(roots),
                         samp_weight=jnp.asarray(weight))


def host_cell(child, uv):
    """Host descent: flat leaf-quadrant id ``4 * node + quadrant`` of points ``uv [2, N]``."""
    node = np.zeros(uv.shape[1], np.int64)
    u, v = uv.astype(np.float64)
    out = np.zeros(uv.shape[1], np.int64)
    active = np.ones(uv.shape[1], bool)
    while np.any(active):
        q = (u >= 0.5) + 2 * (v >= 0.5)
        u, v = np.where(u >= 0.5, 2 * u - 1, 2 * u), np.where(v >= 0.5, 2 * v - 1, 2 * v)
        out = np.where(active, 4 * node + q, out)
        ch = child[node, q]
        active = active & (ch >= 0)
        node = np.where(active, ch, node)
    return out


TEST_CONFIG = SDTreeConfig(63, 2 ** 13)     # one shape for all tests: compiled once per process


def one_leaf_tree():
    """A one-leaf tree with the guided integrator's payload (θ = 0 and Adam's state)."""
    return sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG, alpha.new_leaf_state(TEST_CONFIG.spatial_capacity))


def sphere(n, seed):
    w = np.random.default_rng(seed).normal(size=(3, n))
    return (w / np.linalg.norm(w, axis=0)).astype(np.float32)


# ---------------------------------------------------------------- the direction map
def test_map_round_trip_and_range():
    w = sphere(20000, 0)
    uv = np.asarray(directions.to_square(jnp.asarray(w)))
    assert uv.min() >= 0.0 and uv.max() < 1.0
    back = np.asarray(directions.from_square(jnp.asarray(uv)))
    assert np.max(np.abs(back - w)) < 1e-5       # float32; worst near the poles
    uv0 = np.random.default_rng(1).random((2, 20000)).astype(np.float32)
    uv1 = np.asarray(directions.to_square(directions.from_square(jnp.asarray(uv0))))
    dv = np.abs(uv1[1] - uv0[1])
    assert np.max(np.abs(uv1[0] - uv0[0])) < 1e-6 and np.max(np.minimum(dv, 1 - dv)) < 1e-6
    # closed form: +z -> u = 1-, -z -> u = 0, +y -> (1/2, 1/4), -x -> v = 1/2
    pts = jnp.array([[0, 0, 0, -1.0], [0, 0, 1, 0], [1, -1, 0, 0]], jnp.float32)
    got = np.asarray(directions.to_square(pts))
    np.testing.assert_allclose(got[0], [1.0, 0.0, 0.5, 0.5], atol=1e-6)
    np.testing.assert_allclose(got[1, 2:], [0.25, 0.5], atol=1e-6)


def test_map_jacobian_is_four_pi():
    uv = np.random.default_rng(2).uniform(0.05, 0.95, (2, 64)).astype(np.float32)

    def one(p):
        return directions.from_square(p[:, None])[:, 0]

    jac = jax.vmap(jax.jacfwd(one), in_axes=1)(jnp.asarray(uv))      # [N, 3, 2]
    area = np.linalg.norm(np.cross(np.asarray(jac[:, :, 0]), np.asarray(jac[:, :, 1])), axis=1)
    np.testing.assert_allclose(area, 4 * np.pi, rtol=1e-4)


# ---------------------------------------------------------------- pdf normalisation
@pytest.mark.parametrize("seed", [0, 1])
def test_pdf_integrates_to_one_over_leaf_cells(seed):
    """Sum over all leaf cells (depth-20 ones included) of pdf(cell centre) · 4π · area = 1."""
    rng = np.random.default_rng(seed)
    c, s, d = random_dtree(rng)
    tree = install(one_leaf_tree(), [(c, s, d)])
    cells = np.array(leaf_cells(c, s))
    assert cells[:, 2].min() == 2.0 ** -20
    centre = np.stack([cells[:, 0] + cells[:, 2] / 2, cells[:, 1] + cells[:, 2] / 2])
    w = directions.from_square(jnp.asarray(centre, jnp.float32))
    p = np.asarray(sdtree.pdf(tree, jnp.zeros(cells.shape[0], jnp.int32), w), np.float64)
    np.testing.assert_allclose(p * 4 * np.pi, cells[:, 3], rtol=2e-4, atol=1e-30)
    assert abs(np.sum(p * 4 * np.pi * cells[:, 2] ** 2) - 1.0) < 1e-4


def test_pdf_integrates_to_one_on_a_uniform_grid():
    """Midpoint quadrature on a 512² grid (exact for cells of side >= 1/512)."""
    rng = np.random.default_rng(7)
    c, s, d = random_dtree(rng, max_depth=9, p_split=0.45, chain=True)
    tree = install(one_leaf_tree(), [(c, s, d)])
    g = (np.arange(512) + 0.5) / 512
    u, v = np.meshgrid(g, g)
    w = directions.from_square(jnp.asarray(np.stack([u.ravel(), v.ravel()]), jnp.float32))
    p = np.asarray(sdtree.pdf(tree, jnp.zeros(w.shape[1], jnp.int32), w), np.float64)
    assert abs(np.sum(p) * 4 * np.pi / 512 ** 2 - 1.0) < 1e-4


def test_empty_tree_is_uniform():
    tree = one_leaf_tree()
    w = jnp.asarray(sphere(1000, 3))
    np.testing.assert_allclose(sdtree.pdf(tree, jnp.zeros(1000, jnp.int32), w), 1 / (4 * np.pi),
                               rtol=1e-6)
    u = jax.random.uniform(jax.random.PRNGKey(0), (2, 1000))
    ws, ps = sdtree.sample(tree, jnp.zeros(1000, jnp.int32), u)
    np.testing.assert_allclose(ps, 1 / (4 * np.pi), rtol=1e-6)
    np.testing.assert_allclose(directions.to_square(ws), u, atol=1e-5)


# ---------------------------------------------------------------- sampling follows the pdf
def _chi2_pvalue(counts, expected, min_expected=5.0):
    small = expected < min_expected
    obs = np.append(counts[~small], counts[small].sum())
    exp = np.append(expected[~small], expected[small].sum())
    keep = exp > 0
    assert np.all(obs[~keep] == 0)
    return sps.chisquare(obs[keep], exp[keep] * obs.sum() / exp[keep].sum()).pvalue


def _cell_expectation(c, s, n):
    """Expected sample count per flat leaf-quadrant id for ``n`` samples."""
    expected = np.zeros(4 * len(c))
    for (u0, v0, h, dens) in leaf_cells(c, s):
        expected[host_cell(c, np.array([[u0 + h / 2], [v0 + h / 2]]))[0]] = dens * h * h * n
    return expected


@pytest.mark.parametrize("seed", [3, pytest.param(4, marks=pytest.mark.slow)])
def test_square_sampler_follows_pdf_chi_square_over_leaf_cells(seed):
    """Over every leaf cell, depth-20 cells included, before the map to directions."""
    c, s, d = random_dtree(np.random.default_rng(seed))
    tree = install(one_leaf_tree(), [(c, s, d)])
    n = 200_000
    u = jax.random.uniform(jax.random.PRNGKey(seed), (2, n))
    uv, _ = square_sample(tree.sampling, jnp.zeros(n, jnp.int32), u)
    counts = np.bincount(host_cell(c, np.asarray(uv)), minlength=4 * len(c)).astype(np.float64)
    assert _chi2_pvalue(counts, _cell_expectation(c, s, n)) > 1e-3


def test_square_sampler_chi_square_detects_a_wrong_sampler():
    """The test above has power: sampling a tree with two root quadrants swapped fails."""
    c, s, d = random_dtree(np.random.default_rng(3))
    s2 = s.copy()
    s2[0] = s2[0][[1, 0, 3, 2]]
    tree = install(one_leaf_tree(), [(c, s2, d)])
    n = 200_000
    uv, _ = square_sample(tree.sampling, jnp.zeros(n, jnp.int32),
                                 jax.random.uniform(jax.random.PRNGKey(3), (2, n)))
    counts = np.bincount(host_cell(c, np.asarray(uv)), minlength=4 * len(c)).astype(np.float64)
    assert _chi2_pvalue(counts, _cell_expectation(c, s, n)) < 1e-6


def test_sampled_directions_follow_pdf_chi_square_on_a_grid():
    """``sample`` end to end: directions binned on a 64² (u, v) grid against the integrated pdf.

    (Bins are far coarser than the float32 round-trip error of the map, ~1e-7.)"""
    c, s, d = random_dtree(np.random.default_rng(8))
    tree = install(one_leaf_tree(), [(c, s, d)])
    n, g = 200_000, 64
    w, _ = sdtree.sample(tree, jnp.zeros(n, jnp.int32), jax.random.uniform(jax.random.PRNGKey(8), (2, n)))
    uv = np.asarray(directions.to_square(w))
    ij = np.minimum((uv * g).astype(np.int64), g - 1)
    counts = np.bincount(ij[0] * g + ij[1], minlength=g * g).astype(np.float64)
    edges = np.arange(g + 1) / g
    expected = np.zeros((g, g))
    for (u0, v0, h, dens) in leaf_cells(c, s):
        ou = np.clip(np.minimum(edges[1:], u0 + h) - np.maximum(edges[:-1], u0), 0, None)
        ov = np.clip(np.minimum(edges[1:], v0 + h) - np.maximum(edges[:-1], v0), 0, None)
        expected += dens * np.outer(ou, ov) * n
    assert _chi2_pvalue(counts, expected.ravel()) > 1e-3


@pytest.mark.parametrize("seed", [5, pytest.param(6, marks=pytest.mark.slow)])
def test_pdf_of_sample_equals_returned_pdf(seed):
    rng = np.random.default_rng(seed)
    c, s, d = random_dtree(rng)
    tree = install(one_leaf_tree(), [(c, s, d)])
    n = 100_000
    leaf = jnp.zeros(n, jnp.int32)
    w, p = sdtree.sample(tree, leaf, jax.random.uniform(jax.random.PRNGKey(seed), (2, n)))
    assert np.all(np.asarray(p) > 0) and np.all(np.isfinite(np.asarray(w)))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(w), axis=0), 1.0, atol=1e-5)
    q = np.asarray(sdtree.pdf(tree, leaf, w))
    p = np.asarray(p)
    # in the square the two agree everywhere
    u = jax.random.uniform(jax.random.PRNGKey(seed), (2, n))
    uv, p_sq = square_sample(tree.sampling, leaf, u)
    np.testing.assert_allclose(square_pdf(tree.sampling, leaf, uv), p_sq, rtol=1e-5)
    np.testing.assert_allclose(p, np.asarray(p_sq) / (4 * np.pi), rtol=1e-6)
    # through the float32 map (u, v) -> ω -> (u, v) a direction within ~1e-7 of a cell border
    # may land in the neighbouring cell (and the map's last bit may differ between compiled
    # kernels): that is the only allowed disagreement
    uv, back = np.asarray(uv), np.asarray(directions.to_square(w))
    cell = host_cell(c, uv)
    moved = host_cell(c, back) != cell
    for axis in (0, 1):
        for side in (0.0, 1.0):
            nudged = back.copy()
            nudged[axis] = np.nextafter(np.nextafter(back[axis], side), side)
            moved |= host_cell(c, nudged) != cell
    agree = np.abs(q - p) <= 1e-5 * p
    assert np.all(agree | moved)
    assert np.max(np.abs(back - uv)[:, moved], initial=0.0) < 3e-7


def test_sample_or_pdf_mixes_sampling_and_evaluating_lanes():
    rng = np.random.default_rng(12)
    c, s, d = random_dtree(rng)
    tree = install(one_leaf_tree(), [(c, s, d)])
    n = 20_000
    leaf = jnp.zeros(n, jnp.int32)
    u = jax.random.uniform(jax.random.PRNGKey(3), (2, n))
    given = directions.from_square(jax.random.uniform(jax.random.PRNGKey(4), (2, n)))
    sampling = jnp.asarray(rng.random(n) < 0.5)
    w, p = sdtree.sample_or_pdf(tree, leaf, u, given, sampling)
    w_s, p_s = sdtree.sample(tree, leaf, u)
    pick = np.asarray(sampling)
    np.testing.assert_array_equal(np.asarray(w)[:, ~pick], np.asarray(given)[:, ~pick])
    np.testing.assert_allclose(np.asarray(p)[~pick], np.asarray(sdtree.pdf(tree, leaf, given))[~pick], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(w)[:, pick], np.asarray(w_s)[:, pick], atol=1e-6)
    np.testing.assert_allclose(np.asarray(p)[pick], np.asarray(p_s)[pick], rtol=1e-6)
    # the sampling tables made once (as the renderer does per iteration) change nothing
    tables = sdtree.sampling_tables(tree)
    for got, want in zip(sdtree.sample(tree, leaf, u, tables), (w_s, p_s)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


# ---------------------------------------------------------------- several leaves, lookup
def test_leaf_lookup_boxes_and_per_leaf_trees():
    tree = sdtree.new(np.array([-1.0, 0.0, 2.0]), np.array([1.0, 1.0, 3.0]), TEST_CONFIG)
    tree = tree._replace(build_weight=tree.build_weight.at[0].set(100.0))
    tree, st = refine.refine(tree, 0, 4, s_tree_threshold=30)   # 100 -> 50 -> 25: 4 leaves
    assert int(st.leaves) == 4
    x = np.random.default_rng(0).uniform([-1, -1, 1.5], [1, 1.5, 3.5], (500, 3)).T.astype(np.float32)
    leaf, lo, hi = (np.asarray(a) for a in sdtree.leaf_index(tree, jnp.asarray(x)))
    # the cube is [-1, 1] x [0, 2] x [2, 4]; splits: x at 0, then y at 1 in both halves
    xc = np.clip(x, [[-1], [0], [2]], [[1], [2], [4]])
    assert np.all((lo <= xc + 1e-6) & (xc <= hi + 1e-6))
    np.testing.assert_allclose(hi - lo, np.array([[1.0], [1.0], [2.0]]) * np.ones((1, 500)))
    expected_lo = np.stack([np.where(xc[0] >= 0, 0.0, -1.0), np.where(xc[1] >= 1, 1.0, 0.0),
                            np.full(500, 2.0)])
    np.testing.assert_allclose(lo, expected_lo)
    rng = np.random.default_rng(11)
    trees = [random_dtree(rng, max_depth=12) for _ in range(4)]
    tree = install(tree, trees)
    leaves = np.nonzero(np.asarray(sdtree.is_leaf(tree)))[0]
    for leaf_id, (c, s, d) in zip(leaves, trees):
        cells = np.array(leaf_cells(c, s))
        centre = np.stack([cells[:, 0] + cells[:, 2] / 2, cells[:, 1] + cells[:, 2] / 2])
        w = directions.from_square(jnp.asarray(centre, jnp.float32))
        p = np.asarray(sdtree.pdf(tree, jnp.full(cells.shape[0], leaf_id, jnp.int32), w))
        np.testing.assert_allclose(p * 4 * np.pi, cells[:, 3], rtol=2e-4, atol=1e-30)


# ---------------------------------------------------------------- inspection
def test_lookup_grid_finds_the_same_leaves_as_a_descent_from_the_root():
    """An adaptive S-tree (leaves from depth 3 to well below the grid's depth 12, refined
    where random leaves got many samples): lookups started from `leaf_grid` give the leaves of
    a descent from the root, for random points and for points on dyadic cell borders."""
    config = SDTreeConfig(spatial_capacity=1023, dir_capacity=2048)
    tree = sdtree.new(np.zeros(3), np.ones(3), config)
    rng = np.random.default_rng(5)
    tree = tree._replace(build_weight=tree.build_weight.at[0].set(64.0))
    for _ in range(12):
        tree, _ = refine.refine(tree, 0, 4, s_tree_threshold=9)
        leaves = np.nonzero(np.asarray(sdtree.is_leaf(tree)))[0]
        hot = rng.choice(leaves, size=min(3, leaves.size), replace=False)
        tree = tree._replace(build_weight=jnp.zeros_like(tree.build_weight).at[hot].set(40.0))
    depth = np.asarray(tree.s_depth)[np.asarray(sdtree.is_leaf(tree))]
    assert depth.min() < sdtree.GRID_DEPTH < depth.max(), (depth.min(), depth.max())
    x = np.concatenate([rng.random((3, 20_000)),
                        rng.integers(0, 64, (3, 4000)) / 64.0,                  # cell corners
                        np.nextafter(rng.integers(1, 64, (3, 2000)) / 64.0, 0)], axis=1)
    x = jnp.asarray(x, jnp.float32)
    grid = sdtree.leaf_grid(tree)
    np.testing.assert_array_equal(np.asarray(sdtree.leaf_index(tree, x, grid)[0]),
                                  np.asarray(sdtree.leaf_index(tree, x)[0]))


def test_save_load_round_trip_image_and_stats(tmp_path):
    c, s, d = random_dtree(np.random.default_rng(9), max_depth=10)
    tree = install(one_leaf_tree(), [(c, s, d)])
    tree = sdtree.with_payload(tree, tree.payload._replace(theta=tree.payload.theta.at[0].set(1.5)))
    inspect.save(tree, tmp_path / "t.npz")
    back = inspect.load(tmp_path / "t.npz")
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(back.payload.theta[0]) == 1.5
    img = inspect.leaf_image(back, 0, resolution=64)             # per steradian, 64² pixels
    cells = np.array(leaf_cells(c, s))
    coarse = cells[cells[:, 2] >= 1 / 64]                        # pixels inside one cell: exact
    px = np.floor((coarse[:, :2] + coarse[:, 2:3] / 2) * 64).astype(int)
    np.testing.assert_allclose(img[px[:, 1], px[:, 0]] * 4 * np.pi, coarse[:, 3], rtol=1e-4)
    st = inspect.stats(back)
    assert st["leaves"] == 1 and st["sampling_dir_nodes"] == len(c)
    assert st["nodes_per_leaf_max"] == len(c) and st["dir_depth_max"] == d.max()
    assert st["bytes_capacity"] == sum(np.asarray(a).nbytes for a in jax.tree.leaves(tree))
    assert 0 < st["bytes_used"] < st["bytes_capacity"]
