"""Refinement and build on hand-built trees (docs/algorithm.md §3), overflow, and learning a known
distribution (KL divergence falls as samples grow)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxppg.guiding import alpha, directions, inspect, sdtree, splat
from jaxppg.guiding.refine import build, rebuild_dtrees, refine, split_leaves, split_threshold
from test_sdtree import TEST_CONFIG, install, leaf_cells


def fresh():
    return sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG, alpha.new_leaf_state(TEST_CONFIG.spatial_capacity))


def leaf_ids(tree):
    return np.nonzero(np.asarray(sdtree.is_leaf(tree)))[0]


def depth_histogram(pool):
    d = np.asarray(pool.depth)[:int(pool.count)]
    return np.bincount(d, minlength=21)[1:]


def check_pool_valid(pool):
    """Children in range, each non-root node has exactly one parent, ``up``, depths and
    corners agree (a child's square is its quadrant of the parent's)."""
    n = int(pool.count)
    child, up, depth, corner = (np.asarray(a) for a in (pool.child, pool.up, pool.depth, pool.corner))
    assert np.all(child[n:] == -1) and np.all(child[:n] < n)
    c = child[:n].ravel()
    pos = np.nonzero(c >= 0)[0]
    assert np.unique(c[pos]).size == pos.size
    np.testing.assert_array_equal(up[c[pos]], pos)
    np.testing.assert_array_equal(depth[c[pos]], depth[pos // 4] + 1)
    offset = np.stack([pos & 1, (pos >> 1) & 1]) * np.ldexp(1.0, -depth[pos // 4])
    np.testing.assert_array_equal(corner[:, c[pos]], corner[:, pos // 4] + offset)
    np.testing.assert_array_equal(corner[:, :n][:, up[:n] < 0], 0.0)
    assert depth[:n].max() <= 20


def host_tree(pool, root):
    """The D-tree of ``root`` as (child, sums) re-rooted at index 0 (nodes after the root)."""
    child = np.asarray(pool.child)
    return np.where(child >= 0, child - root, -1)[root:], np.asarray(pool.sums, np.float64)[root:]


# ---------------------------------------------------------------- thresholds and the empty tree
def test_split_threshold_formula():
    assert split_threshold(0, 4, 12000) == 12000.0
    assert split_threshold(3, 1, 4000) == float(int(np.sqrt(8 / 4) * 4000))      # 5656
    assert split_threshold(5, 4, 4000) == float(int(np.sqrt(32.0) * 4000))       # 22627


def test_empty_tree_refines_to_the_uniform_depth_4_tree():
    tree, st = refine(fresh(), 0, 4)
    # 4^-d > 0.01 for d = 1, 2, 3: nodes at depths 1..4
    np.testing.assert_array_equal(depth_histogram(tree.building)[:5], [1, 4, 16, 64, 0])
    assert int(st.dir_nodes) == 85 and int(st.leaves) == 1 and int(st.splits) == 0
    assert not bool(st.dir_overflow) and not bool(st.spatial_overflow)
    assert float(jnp.sum(tree.building.sums)) == 0.0 and float(jnp.sum(tree.build_weight)) == 0.0
    check_pool_valid(tree.building)


# ---------------------------------------------------------------- spatial splits
def test_spatial_splits_repeat_halve_weights_and_copy_state():
    tree = fresh()
    adam = tree.payload.adam[0]
    adam = adam._replace(nu=adam.nu.at[0].set(0.25), count=adam.count.at[0].set(5))
    payload = tree.payload._replace(theta=tree.payload.theta.at[0].set(0.7),
                                    adam=(adam,) + tuple(tree.payload.adam[1:]))
    tree = sdtree.with_payload(tree, payload)
    tree = tree._replace(build_weight=tree.build_weight.at[0].set(1000.0),
                         samp_weight=tree.samp_weight.at[0].set(3.0))
    out, splits, over = split_leaves(tree, jnp.float32(100.0))    # 1000 -> 500 -> 250 -> 125 -> 62.5
    leaves = leaf_ids(out)
    assert int(splits) == 15 and leaves.size == 16 and not bool(over)
    np.testing.assert_allclose(np.asarray(out.build_weight)[leaves], 62.5)
    np.testing.assert_allclose(np.asarray(out.samp_weight)[leaves], 3.0)
    np.testing.assert_array_equal(np.asarray(out.s_depth)[leaves], 4)
    ext = (np.asarray(out.s_hi) - np.asarray(out.s_lo))[:, leaves]
    np.testing.assert_allclose(ext, np.array([[0.25], [0.5], [0.5]]) * np.ones((1, 16)))  # x, y, z, x
    np.testing.assert_allclose(np.asarray(out.payload.theta)[leaves], 0.7)
    np.testing.assert_allclose(np.asarray(out.payload.adam[0].nu)[leaves], 0.25)
    np.testing.assert_array_equal(np.asarray(out.payload.adam[0].count)[leaves], 5)
    np.testing.assert_array_equal(np.asarray(out.samp_root)[leaves], 0)
    # the boxes tile the cube
    assert np.prod(ext, axis=0).sum() == pytest.approx(1.0)


def test_split_is_strict_and_per_leaf():
    tree = fresh()._replace(build_weight=fresh().build_weight.at[0].set(200.0))
    out, splits, _ = split_leaves(tree, jnp.float32(100.0))       # 200 -> 100, not > 100
    assert int(splits) == 1 and leaf_ids(out).size == 2
    leaves = leaf_ids(out)
    bw = out.build_weight.at[leaves[0]].set(250.0).at[leaves[1]].set(50.0)
    out, splits, _ = split_leaves(out._replace(build_weight=bw), jnp.float32(100.0))
    assert int(splits) == 3 and leaf_ids(out).size == 5           # 250 -> 125 -> 62.5 (4) + 1
    np.testing.assert_allclose(np.sort(np.asarray(out.build_weight)[leaf_ids(out)]),
                               [50.0, 62.5, 62.5, 62.5, 62.5])


def test_spatial_overflow_stops_cleanly():
    tree = fresh()._replace(build_weight=fresh().build_weight.at[0].set(1e6))
    out, st = refine(tree, 0, 4, s_tree_threshold=100)
    assert bool(st.spatial_overflow) and int(st.spatial_nodes) == 63 and int(st.leaves) == 32
    child = np.asarray(out.s_child)
    assert np.all(child < 63) and np.all(child[child >= 0] % 2 == 1)
    leaves = leaf_ids(out)
    ext = (np.asarray(out.s_hi) - np.asarray(out.s_lo))[:, leaves]
    assert np.prod(ext, axis=0).sum() == pytest.approx(1.0)
    x = jnp.asarray(np.random.default_rng(0).random((3, 1000)), jnp.float32)
    found = np.asarray(sdtree.leaf_index(out, x)[0])
    assert np.all(np.isin(found, leaves))
    assert int(st.dir_nodes) == 32 * 85 and not bool(st.dir_overflow)
    check_pool_valid(out.building)


def test_directional_overflow_cuts_the_deepest_level_and_stays_valid():
    tree = fresh()._replace(build_weight=fresh().build_weight.at[0].set(1e6))
    tree, _ = refine(tree, 0, 4, s_tree_threshold=100)            # 32 leaves
    out, st = refine(tree, 0, 4, s_tree_threshold=1e9, d_tree_threshold=1e-4)
    # empty trees want depths 1..7 (4^-6 > 1e-4): per level 32, 128, 512, 2048, 8192, ...
    # capacity 8192: 2720 nodes at depths 1..4, the remaining 5472 at depth 5, none deeper
    np.testing.assert_array_equal(depth_histogram(out.building)[:6], [32, 128, 512, 2048, 5472, 0])
    assert bool(st.dir_overflow) and int(st.dir_nodes) == 8192
    assert int(st.dir_dropped) == (8192 - 5472) + 4 * 5472
    check_pool_valid(out.building)
    # record, build: every leaf's pdf still integrates to one
    n = 20000
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.random((3, n)), jnp.float32)
    w = directions.from_square(jnp.asarray(rng.random((2, n)), jnp.float32))
    out, rej = splat.record(out, x, w, jnp.ones(n), jnp.ones(n), jax.random.PRNGKey(0))
    built = build(out)
    for leaf in leaf_ids(built)[[0, 31]]:
        c, s = host_tree(built.sampling, int(built.samp_root[leaf]))
        cells = np.array(leaf_cells(c, s))
        assert np.sum(cells[:, 3] * cells[:, 2] ** 2) == pytest.approx(1.0, rel=1e-5)


# ---------------------------------------------------------------- D-tree rebuild rule
def _set_sampling(tree, child, sums):
    depth = np.ones(len(child), np.int32)
    for n in range(len(child)):
        for i in range(4):
            if child[n][i] >= 0:
                depth[child[n][i]] = depth[n] + 1
    return install(tree, [(np.array(child, np.int32), np.array(sums, np.float64), depth)])


def test_energy_fraction_rule_by_hand():
    """Root sums [.5, .3, .15, .05], quadrant 0 a sampling node with sums [.3, .1, .1, 0].

    Counted by hand (ρ = 0.01, fraction of the total 1):
    A (q0, real): A0 (.3 -> virtual .075 x4 -> .01875 x16 -> stop) = 21, A1 = A2 (.1 -> .025 x4) = 5
    each, A3 (0) none: 32. B (.3 virtual): 21. C (.15): 5. D (.05 -> .0125 x4): 5. Root: 1.
    """
    tree = _set_sampling(fresh(), [[1, -1, -1, -1], [-1] * 4], [[0.5, 0.3, 0.15, 0.05], [0.3, 0.1, 0.1, 0.0]])
    out, _ = rebuild_dtrees(tree, jnp.float32(0.01))
    np.testing.assert_array_equal(depth_histogram(out.building)[:6], [1, 4, 15, 28, 16, 0])
    assert int(out.building.count) == 64
    child = np.asarray(out.building.child)
    assert child[child[0, 0], 3] == -1                            # A3 had no energy
    check_pool_valid(out.building)


def test_depth_is_capped_at_20():
    # a chain of 18 sampling nodes holding all energy in quadrant 0: the depth-18 leaf quadrant
    # (fraction 1) becomes a node at depth 19 with quadrants of 1/4, whose children (depth 20,
    # fractions 1/16 > ρ) may not subdivide: 18 + 1 + 4 nodes
    child = [[k + 1, -1, -1, -1] for k in range(17)] + [[-1] * 4]
    sums = [[1.0, 0, 0, 0]] * 18
    out, _ = rebuild_dtrees(_set_sampling(fresh(), child, sums), jnp.float32(0.01))
    hist = depth_histogram(out.building)
    np.testing.assert_array_equal(hist, [1] * 19 + [4])
    check_pool_valid(out.building)


# ---------------------------------------------------------------- build
def test_build_sums_up_and_gives_the_closed_form_pdf():
    tree, _ = refine(fresh(), 0, 4)                               # uniform cells of side 1/16
    uv = np.array([[0.30, 0.30, 0.80], [0.60, 0.60, 0.10]], np.float32)
    w = directions.from_square(jnp.asarray(uv))
    tree, _ = splat.record(tree, jnp.full((3, 3), 0.5), w, jnp.array([1.0, 2.0, 1.0]),
                           jnp.array([1.0, 1.0, 2.0]), jax.random.PRNGKey(0))
    built = build(tree)
    sums = np.asarray(built.sampling.sums)
    child = np.asarray(built.sampling.child)
    inner = child[:85] >= 0
    np.testing.assert_allclose(sums[:85][inner], sums[child[:85][inner]].sum(axis=1))
    assert sums[0].sum() == pytest.approx(5.0) and float(built.samp_weight[0]) == 4.0
    p = np.asarray(sdtree.pdf(built, jnp.zeros(3, jnp.int32), w)) * 4 * np.pi
    np.testing.assert_allclose(p, [0.6 * 256, 0.6 * 256, 0.4 * 256], rtol=1e-5)
    # the next refine keeps only the two energy paths (depths 2-4) and refines each cell
    # virtually: .6 -> .15 x4 -> .0375 x16 -> stop; .4 -> .1 x4 -> .025 x16 -> stop
    out, st = refine(built, 1, 4)
    np.testing.assert_array_equal(depth_histogram(out.building)[:8], [1, 2, 2, 2, 2, 8, 32, 0])
    assert int(st.dir_nodes) == 49 and float(jnp.sum(out.building.sums)) == 0.0


# ---------------------------------------------------------------- learning a known distribution
_LOBES = [((0.0, 0.0, 1.0), 40.0, 0.5), ((0.8, 0.6, 0.0), 150.0, 0.3), ((-0.6, 0.0, -0.8), 10.0, 0.15)]
_FLOOR = 0.05


def true_density(w):
    """Mixture of von Mises-Fisher lobes plus a uniform floor, per steradian."""
    p = np.full(w.shape[1], _FLOOR / (4 * np.pi))
    for mu, kappa, weight in _LOBES:
        cos = np.asarray(mu) @ w
        p += weight * kappa / (2 * np.pi * (1 - np.exp(-2 * kappa))) * np.exp(kappa * (cos - 1))
    return p


def test_learned_tree_converges_to_a_known_distribution():
    tree = sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG)
    g = 256
    c = (np.arange(g) + 0.5) / g
    grid = directions.from_square(jnp.asarray(np.stack(np.meshgrid(c, c)).reshape(2, -1), jnp.float32))
    p_true = true_density(np.asarray(grid, np.float64))
    assert np.sum(p_true) * 4 * np.pi / g ** 2 == pytest.approx(1.0, rel=5e-3)
    batch, key, kls = 8192, jax.random.PRNGKey(0), []
    x = jnp.full((3, batch), 0.5)
    leaf = jnp.zeros(batch, jnp.int32)
    for k in range(5):
        tree, _ = refine(tree, k, 4, s_tree_threshold=1e9)
        for _ in range(2 ** k):
            key, k1, k2, k3 = jax.random.split(key, 4)
            w_g, _ = sdtree.sample(tree, leaf, jax.random.uniform(k1, (2, batch)))
            w_u = directions.from_square(jax.random.uniform(k2, (2, batch)))
            w = jnp.where(jax.random.uniform(k3, (batch,)) < 0.5, w_g, w_u)
            q = 0.5 * sdtree.pdf(tree, leaf, w) + 0.5 / (4 * np.pi)
            value = jnp.asarray(true_density(np.asarray(w, np.float64)), jnp.float32) / q
            tree, _ = splat.record(tree, x, w, value, jnp.ones(batch), key)
        tree = build(tree)
        p_tree = np.asarray(sdtree.pdf(tree, jnp.zeros(g * g, jnp.int32), grid), np.float64)
        assert np.all(p_tree > 0)
        kls.append(np.sum(p_true * np.log(p_true / p_tree)) * 4 * np.pi / g ** 2)
    assert all(b < a for a, b in zip(kls, kls[1:])), kls
    assert kls[-1] < 0.25 * kls[0], kls
    st = inspect.stats(tree)
    assert st["dir_depth_max"] > 6


def test_split_copies_any_payload_pytree():
    tree = fresh()
    s = tree.s_child.shape[0]
    payload = {"mu": jnp.zeros((s, 2)).at[0].set(jnp.array([1.0, -2.0])),
               "count": (jnp.zeros((s,), jnp.int32).at[0].set(7),)}
    tree = sdtree.with_payload(tree, payload)._replace(build_weight=tree.build_weight.at[0].set(300.0))
    out, _, _ = split_leaves(tree, jnp.float32(100.0))           # 300 -> 150 -> 75: 4 leaves
    leaves = leaf_ids(out)
    np.testing.assert_allclose(np.asarray(out.payload["mu"])[leaves], [[1.0, -2.0]] * 4)
    np.testing.assert_array_equal(np.asarray(out.payload["count"][0])[leaves], 7)
    with pytest.raises(Exception, match="leading dimension"):
        sdtree.with_payload(tree, {"bad": jnp.zeros(3)})
