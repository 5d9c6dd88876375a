"""Recording: nearest splats, rejected records, box-filter closed forms, stochastic == box in
expectation (both domains, border records included), conservation of weight and energy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as sps

from jaxppg import backend
from jaxppg.guiding import directions, sdtree, splat
from jaxppg.guiding.refine import build, push_down, refine
from test_sdtree import TEST_CONFIG, host_cell, install, leaf_cells, random_dtree


def uniform_tree():
    """One spatial leaf over [0,1]^3 whose building tree is the uniform depth-4 grid (1/16)."""
    tree = sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG)
    return refine(tree, 0, 4)[0]


def split_tree(extra=()):
    """[0,1]^3 split into 8 cubes of side 1/2 (nodes 7..14), then the leaves (node indices) in
    ``extra`` split twice more."""
    tree = sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG)
    tree = tree._replace(build_weight=tree.build_weight.at[0].set(7.9))
    tree = refine(tree, 0, 4, s_tree_threshold=1.0)[0]          # 7.9 -> ... -> 0.99: 8 leaves
    bw = jnp.zeros_like(tree.build_weight).at[jnp.asarray(extra, jnp.int32)].set(3.9)
    return refine(tree._replace(build_weight=bw), 0, 4, s_tree_threshold=1.0)[0]


def dirs_at(uv):
    return directions.from_square(jnp.asarray(np.asarray(uv, np.float32).reshape(2, -1)))


def quadrant_energy(tree, leaf, uv):
    """Host: energy of the building leaf quadrant of ``leaf`` containing each ``uv``."""
    child = np.asarray(tree.building.child)
    root = int(tree.build_root[leaf])
    sub = np.where(child >= 0, child - root, -1)[root:]        # re-root the node numbering
    cell = host_cell(sub, np.asarray(uv, np.float64).reshape(2, -1)) + 4 * root
    return np.asarray(tree.building.sums).reshape(-1)[cell]


def rec(tree, x, w, value, weight, sf="nearest", df="nearest", seed=0):
    n = np.asarray(value).shape[0]
    return splat.record(tree, jnp.asarray(np.asarray(x, np.float32).reshape(3, n)), w,
                        jnp.asarray(value, jnp.float32), jnp.asarray(weight, jnp.float32),
                        jax.random.PRNGKey(seed), sf, df)


# ---------------------------------------------------------------- nearest and rejection
def test_nearest_splat_lands_in_its_quadrant():
    tree = uniform_tree()
    uv = np.array([[0.30, 0.97], [0.61, 0.02]])                   # two records
    out, rej = rec(tree, np.full((3, 2), 0.5), dirs_at(uv), [2.0, 3.0], [0.5, 1.0])
    assert int(rej) == 0
    np.testing.assert_allclose(quadrant_energy(out, 0, uv), [1.0, 3.0], rtol=1e-6)
    assert float(jnp.sum(out.building.sums)) == pytest.approx(4.0, rel=1e-6)
    assert float(out.build_weight[0]) == pytest.approx(1.5, rel=1e-6)


def test_invalid_records_change_nothing_and_are_counted():
    tree = uniform_tree()
    inf, nan = np.inf, np.nan
    value = [nan, inf, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0]
    weight = [1.0, 1.0, 1.0, nan, -2.0, inf, 1.0, 0.0, 2.0]
    x = np.full((3, 9), 0.5)
    x[0, 6] = nan                                                 # non-finite position
    w = np.asarray(dirs_at(np.full((2, 9), 0.3)))
    out, rej = rec(tree, x, jnp.asarray(w), value, weight)
    assert int(rej) == 7                                          # lane 7 (weight 0) is unused
    assert float(jnp.sum(out.building.sums)) == 0.0               # lane 8: value 0, no energy
    assert float(out.build_weight[0]) == 2.0                      # ... but its weight counts
    big, _ = rec(tree, np.full((3, 1), 0.5), dirs_at([[0.3], [0.3]]), [3e38], [1e5])
    assert float(jnp.sum(big.building.sums)) == 0.0 and float(big.build_weight[0]) == 0.0


# ---------------------------------------------------------------- box filters: closed forms
def test_directional_box_closed_form_with_borders():
    tree = uniform_tree()
    s = 1 / 16
    # interior: footprint centred at (0.3, 0.6): corners (0.26875, 0.56875)
    # u-border: u = 0.01 -> footprint [0, 1/16] in u; v-border: v = 0.005 wraps below 0
    uv = np.array([[0.3, 0.01], [0.6, 0.005]])
    for k in range(2):
        out, _ = rec(tree, np.full((3, 1), 0.5), dirs_at(uv[:, k]), [1.0], [1.0], df="box")
        lo_u = min(max(uv[0, k] - s / 2, 0.0), 1 - s)
        lo_v = uv[1, k] - s / 2
        i0, j0 = int(np.floor(lo_u / s)), int(np.floor(lo_v / s))
        total = 0.0
        for di in range(2):
            for dj in range(2):
                cu, cv = (i0 + di) * s, (j0 + dj) * s
                fu = max(0.0, min(lo_u + s, cu + s) - max(lo_u, cu)) / s
                fv = max(0.0, min(lo_v + s, cv + s) - max(lo_v, cv)) / s
                centre = [[(cu + s / 2) % 1.0], [(cv + s / 2) % 1.0]]
                got = quadrant_energy(out, 0, centre)[0]
                assert got == pytest.approx(fu * fv, abs=1e-5)   # float32 map round trip
                total += got
        assert total == pytest.approx(1.0, abs=1e-6)


def test_spatial_box_closed_form_with_border_shift():
    tree = split_tree()
    # leaves are cubes of side 1/2; footprint at (0.4, 0.3, 0.9): x [0.15, 0.65], y [0.05, 0.55],
    # z [0.65, 1.15] moved inside to [0.5, 1.0]
    out, _ = rec(tree, [[0.4], [0.3], [0.9]], dirs_at([[0.5], [0.5]]), [1.0], [1.0], sf="box")
    fx, fy = {0.25: 0.7, 0.75: 0.3}, {0.25: 0.9, 0.75: 0.1}
    centres = np.array([[a, b, c] for a in (0.25, 0.75) for b in (0.25, 0.75) for c in (0.25, 0.75)]).T
    leaf = np.asarray(sdtree.leaf_index(out, jnp.asarray(centres, jnp.float32))[0])
    expect = [fx[a] * fy[b] * (c == 0.75) for a, b, c in centres.T]
    np.testing.assert_allclose(np.asarray(out.build_weight)[leaf], expect, atol=1e-6)
    built = build(out)
    np.testing.assert_allclose(np.asarray(jnp.sum(built.sampling.sums[built.samp_root[leaf]], axis=1)),
                               expect, atol=1e-6)


def _leaf_quadrant_boxes(child, root):
    """Host: ``{4 * node + q: (lower corner, side)}`` of the leaf quadrants below ``root``."""
    boxes, stack = {}, [(root, 0.0, 0.0, 1.0)]
    while stack:
        node, u, v, size = stack.pop()
        h = size / 2
        for q in range(4):
            lu, lv = u + (q & 1) * h, v + (q >> 1) * h
            if child[node, q] >= 0:
                stack.append((child[node, q], lu, lv, h))
            else:
                boxes[4 * node + q] = (lu, lv, h)
    return boxes


def test_directional_box_equals_brute_force_overlaps_on_a_mixed_tree():
    """Every leaf quadrant of a tree with cells of side 1/4 to 1/128 gets Σ energy · overlap
    area / footprint area, the overlaps computed on the host with v wrapping and u shifted
    inside — whatever path the walk took (neighbours coarser, equal or finer)."""
    tree = _mixed_dir_tree()
    rng = np.random.default_rng(5)
    n = 2000
    w = dirs_at(_border_heavy(rng, n, 2))
    energy = rng.uniform(0.5, 2.0, n)
    out, _ = rec(tree, np.full((3, n), 0.5), w, energy, np.ones(n), df="box")
    got = leaf_energy(out).reshape(-1)
    child = np.asarray(tree.building.child)
    boxes = _leaf_quadrant_boxes(child, int(tree.build_root[0]))
    uv = np.asarray(directions.to_square(w), np.float64)
    side = np.array([boxes[c][2] for c in host_cell(child, uv)])
    fu = np.clip(uv[0] - side / 2, 0.0, 1.0 - side)
    fv = uv[1] - side / 2
    overlap = lambda a0, a1, b0, b1: np.maximum(0.0, np.minimum(a1, b1) - np.maximum(a0, b0))
    expect = np.zeros_like(got)
    for cell, (lu, lv, h) in boxes.items():
        ov_v = sum(overlap(fv + k, fv + k + side, lv, lv + h) for k in (-1.0, 0.0, 1.0))
        expect[cell] = np.sum(energy * overlap(fu, fu + side, lu, lu + h) * ov_v / side ** 2)
    np.testing.assert_allclose(got, expect, rtol=1e-4, atol=1e-5 * energy.sum() / len(boxes))
    assert np.sum(expect) == pytest.approx(np.sum(energy), rel=1e-9)


@pytest.mark.parametrize("trees, sf, df", [("spatial", "box", "nearest"), ("directional", "nearest", "box")])
def test_records_split_over_many_chunks_splat_the_same(monkeypatch, trees, sf, df):
    """Chunking is bookkeeping: 2000 records (some without energy, some invalid) in chunks of
    128 records and 32 walk lanes splat what one chunk does (box filters, whose walks
    cross chunk and leaf borders)."""
    tree = split_tree(extra=(7, 12)) if trees == "spatial" else _mixed_dir_tree()
    rng = np.random.default_rng(9)
    n = 2000
    x = rng.uniform(0.0, 1.0, (3, n))
    w = dirs_at(_border_heavy(rng, n, 2))
    value = np.where(rng.random(n) < 0.2, 0.0, rng.uniform(0.5, 2.0, n))
    weight = np.where(rng.random(n) < 0.1, -1.0, 1.0)
    args = (jnp.asarray(x, jnp.float32), w, jnp.asarray(value, jnp.float32),
            jnp.asarray(weight, jnp.float32), jax.random.PRNGKey(0), sf, df)
    whole, rej = splat._record.__wrapped__(tree, *args)
    monkeypatch.setattr(backend, "SPLAT_CHUNK", 128)
    monkeypatch.setattr(splat, "WALK_LANES", 32)
    parts, rej_parts = splat._record.__wrapped__(tree, *args)
    assert int(rej) == int(rej_parts) == int(np.sum(weight < 0))
    np.testing.assert_allclose(parts.build_weight, whole.build_weight, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(parts.building.sums, whole.building.sums, rtol=1e-5, atol=1e-6)
    assert float(jnp.sum(whole.building.sums)) == pytest.approx(np.sum(value[weight > 0]), rel=1e-5)


@pytest.mark.parametrize("sf, df", [("nearest", "nearest"), ("stochastic", "box"), ("box", "nearest")])
def test_given_leaves_splat_as_looked_up_ones(sf, df):
    """``leaf=`` (what the guided trace knows) replaces the lookups and changes nothing else;
    and it is what is used: given another leaf, a nearest splat lands there."""
    tree = split_tree(extra=(7, 12))
    rng = np.random.default_rng(4)
    n = 500
    x = jnp.asarray(rng.uniform(0.0, 1.0, (3, n)), jnp.float32)
    w = dirs_at(rng.random((2, n)))
    value, weight = jnp.asarray(rng.uniform(0.5, 2.0, n), jnp.float32), jnp.ones(n)
    key = jax.random.PRNGKey(3)
    leaf = sdtree.leaf_index(tree, x)[0]
    looked_up, _ = splat.record(tree, x, w, value, weight, key, sf, df)
    given, _ = splat.record(tree, x, w, value, weight, key, sf, df, leaf=leaf)
    np.testing.assert_array_equal(given.build_weight, looked_up.build_weight)
    np.testing.assert_array_equal(given.building.sums, looked_up.building.sums)
    elsewhere, _ = splat.record(tree, x, w, value, weight, key, leaf=jnp.full(n, leaf[0]))
    assert float(elsewhere.build_weight[leaf[0]]) == pytest.approx(n)


def test_footprint_side_is_the_leaf_quadrants_exactly_down_to_depth_20():
    """The box footprint's side, 2^-depth of the leaf quadrant, is exact at every depth (the
    cell arithmetic of the box filter relies on dyadic sides; XLA's exp2 is off at 13, 15+)."""
    c, sums, d = random_dtree(np.random.default_rng(3), chain=True)
    tree = install(sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG), [(c, sums, d)])
    cells = np.array(leaf_cells(c, sums))
    centre = np.stack([cells[:, 0] + cells[:, 2] / 2, cells[:, 1] + cells[:, 2] / 2])
    _, _, depth = splat._dir_leaf(tree.sampling, jnp.zeros(cells.shape[0], jnp.int32),
                                  jnp.asarray(centre, jnp.float32))
    np.testing.assert_array_equal(np.asarray(splat._side(depth), np.float64), cells[:, 2])
    assert cells[:, 2].min() == 2.0 ** -20


# ---------------------------------------------------------------- stochastic == box in expectation
def _border_heavy(rng, n, dim):
    """Points in [0, 1)^dim, half of them within 0.03 of a face."""
    p = rng.random((dim, n))
    k = rng.integers(0, dim, n // 2)
    side = rng.integers(0, 2, n // 2)
    p[k, np.arange(n // 2)] = np.where(side == 1, 1 - 0.03 * rng.random(n // 2), 0.03 * rng.random(n // 2))
    return np.minimum(p, 0.9999)


def leaf_energy(tree):
    """Energy per leaf quadrant of the building trees (inner quadrants' sums pushed down)."""
    return np.asarray(push_down(tree.building).sums, np.float64)


def _mean_stochastic(tree, x, w, n, sf, df, m):
    acc_s, acc_w = 0.0, 0.0
    for seed in range(m):
        out, _ = rec(tree, x, w, np.ones(n), np.ones(n), sf, df, seed=seed)
        acc_s = acc_s + leaf_energy(out)
        acc_w = acc_w + np.asarray(out.build_weight, np.float64)
    return acc_s, acc_w


def _within_bound(total, m, box):
    """Σ over m stochastic runs vs m · box, per cell: each unit record is a Bernoulli splat, so
    the sum is dominated (convex order) by a Poisson variable of mean m · box; accept within
    its 1e-7 and 1 - 1e-7 quantiles (plus float slack)."""
    mu = m * box
    lo, hi = sps.poisson.ppf(1e-7, mu), sps.poisson.ppf(1 - 1e-7, mu)
    return (total >= lo - 1e-3) & (total <= hi + 1e-3)


def _mixed_dir_tree():
    """A building tree with cells of side 1/4 to 1/128, from a random sampling tree."""
    tree = sdtree.new(np.zeros(3), np.ones(3), TEST_CONFIG)
    tree = install(tree, [random_dtree(np.random.default_rng(1), max_depth=7, p_split=0.5)])
    tree = refine(tree, 0, 4, d_tree_threshold=0.002)[0]
    depth = np.asarray(tree.building.depth)[:int(tree.building.count)]
    assert depth.max() >= 5 and depth.min() == 1
    return tree


def test_directional_stochastic_equals_box_in_expectation():
    tree = _mixed_dir_tree()
    rng = np.random.default_rng(2)
    n, m = 3000, 24
    w = dirs_at(_border_heavy(rng, n, 2))
    x = np.full((3, n), 0.5)
    box, _ = rec(tree, x, w, np.ones(n), np.ones(n), df="box")
    # some footprints wholly cover inner quadrants, whose sums hold the energy for their subtrees
    assert np.any(np.asarray(box.building.sums)[np.asarray(box.building.child) >= 0] > 0)
    box = leaf_energy(box)
    stoch, _ = _mean_stochastic(tree, x, w, n, "nearest", "stochastic", m)
    assert np.all(_within_bound(stoch, m, box))
    near, _ = _mean_stochastic(tree, x, w, n, "nearest", "nearest", 1)   # the bound has power
    assert not np.all(_within_bound(m * near, m, box))


def test_spatial_stochastic_equals_box_in_expectation_both_domains():
    tree = split_tree(extra=(7, 10, 12))
    rng = np.random.default_rng(3)
    n, m = 3000, 24
    x = _border_heavy(rng, n, 3)
    w = dirs_at(_border_heavy(rng, n, 2))
    box, _ = rec(tree, x, w, np.ones(n), np.ones(n), "box", "box")
    box_s = leaf_energy(box)
    box_w = np.asarray(box.build_weight, np.float64)
    stoch_s, stoch_w = _mean_stochastic(tree, x, w, n, "stochastic", "stochastic", m)
    assert np.all(_within_bound(stoch_w, m, box_w))
    assert np.all(_within_bound(stoch_s, m, box_s))
    _, near_w = _mean_stochastic(tree, x, w, n, "nearest", "nearest", 1)
    assert not np.all(_within_bound(m * near_w, m, box_w))


_FAST = {("nearest", "nearest"), ("stochastic", "box"), ("box", "box")}


@pytest.mark.parametrize("sf, df", [
    (sf, df) if (sf, df) in _FAST else pytest.param(sf, df, marks=pytest.mark.slow)
    for sf in splat.FILTERS for df in splat.FILTERS])
def test_weight_and_energy_conserved_at_borders(sf, df):
    tree = split_tree(extra=(8, 13))
    rng = np.random.default_rng(4)
    n = 2000
    value = rng.uniform(0.1, 2.0, n)
    weight = rng.uniform(0.5, 1.5, n)
    out, rej = rec(tree, _border_heavy(rng, n, 3), dirs_at(_border_heavy(rng, n, 2)), value, weight, sf, df)
    assert int(rej) == 0
    assert float(jnp.sum(out.build_weight)) == pytest.approx(weight.sum(), rel=1e-5)
    assert float(jnp.sum(out.building.sums)) == pytest.approx((value * weight).sum(), rel=1e-5)
