"""The breadth-first binned-SAH builder (`jaxppg.accel.build.build_tree`): tree invariants in
every layout, queries against brute force on ordinary and degenerate inputs, and split
quality against a float64 reference of the binned-SAH rule."""
import jax
import numpy as np
import pytest
import trimesh

from jaxppg.accel import build_bvh, intersect, occluded
from jaxppg.accel.build import BINS, C_TRAV, SMALL, build_tree


def _mesh(m):
    v = m.vertices[m.faces].astype(np.float32)
    return [v[:, k] for k in range(3)]


def _centred(rng, centres, size):
    """Triangles whose box centres are exactly ``centres``: vertices ``c - s``, ``c + s``
    and ``c + s * (1, -1, 0)``, ``s`` positive per triangle (a box ``[c - s, c + s]``)."""
    s = size * rng.uniform(0.2, 1.0, centres.shape)
    v = np.stack([centres - s, centres + s, centres + s * [1, -1, 0]], 1).astype(np.float32)
    return [v[:, k] for k in range(3)]


def scene(name, rng):
    """Triangle soups and meshes ``[p0, p1, p2]`` (float32 [T, 3]), degenerate ones included."""
    if name == "one":
        return [np.float32([[0, 0, 0]]), np.float32([[1, 0, 0]]), np.float32([[0, 1, 0.5]])]
    if name == "identical":
        return [np.repeat(p, 100, 0) for p in scene("one", rng)]
    if name == "line":              # every box centre on the x axis: y, z coincide
        c = np.zeros((400, 3))
        c[:, 0] = rng.uniform(-1, 1, 400)
        return _centred(rng, c, 0.05)
    if name == "point":             # every box centre at one point, boxes of many sizes
        return _centred(rng, np.full((300, 3), 0.25), 1.0)
    if name == "tiny":              # 2^14 triangles 2^-16 wide in a box 2^-10 wide
        return tiny_box(rng, 2 ** 14, 0.0, 2 ** -16)
    if name == "quantized":         # the same at 1: coordinates 2^-23 apart, so many
        return tiny_box(rng, 2 ** 14, 1.0, 2 ** -14)       # coincident centroids
    if name == "leaf+1":
        return soup(rng, 5)
    if name == "soup":
        return soup(rng, 700)
    if name == "clustered":         # dense clusters of small triangles and a few large ones
        c = rng.normal(size=(6, 3))[rng.integers(0, 6, 1500)]
        c += rng.normal(scale=0.05, size=(1500, 3))
        size = np.where(rng.uniform(size=1500) < 0.02, 1.0, 0.02)[:, None, None]
        v = c[:, None] + size * rng.normal(size=(1500, 3, 3))
        return [v[:, k].astype(np.float32) for k in range(3)]
    if name == "mesh":              # a room (five walls) around an icosphere
        room = trimesh.creation.box(extents=[4, 4, 4])
        ball = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
        ball.apply_translation([0.5, -0.3, 0.2])
        return [np.concatenate(p) for p in zip(_mesh(room), _mesh(ball))]
    raise ValueError(name)


def tiny_box(rng, n, at, size):
    v = at + rng.uniform(0, 2 ** -10, (n, 1, 3)) + rng.normal(scale=size, size=(n, 3, 3))
    return [v[:, k].astype(np.float32) for k in range(3)]


def soup(rng, n):
    c = rng.uniform(-1, 1, (n, 3))
    v = c[:, None, :] + rng.uniform(0.02, 0.4, (n, 1, 1)) * rng.normal(size=(n, 3, 3))
    return [v[:, k].astype(np.float32) for k in range(3)]


DEGENERATE = ["one", "identical", "line", "point", "tiny", "quantized", "leaf+1"]
SCENES = DEGENERATE + ["soup", "clustered", "mesh"]
# Not "quantized": there triangles are only ~30 times the triangle test's edge tolerance
# (64 2^-24 (|o| + |p|), `triangle.py`), so brute force also reports hits in the tolerance
# band outside a triangle's box, which the tree's exact boxes cull (either builder).
QUERY_SCENES = [s for s in SCENES if s != "quantized"]


def default_run(values, kept):
    """``values`` as pytest parameters, those not in ``kept`` marked slow (each brute-force
    comparison compiles its own programs: the default run keeps a few)."""
    return [v if v in kept else pytest.param(*(v if isinstance(v, tuple) else (v,)),
                                             marks=pytest.mark.slow) for v in values]


def boxes(tris):
    v = np.stack(tris, 1).astype(np.float64)                   # [T, 3, 3]
    lo, hi = v.min(1), v.max(1)
    return lo, hi, 0.5 * (lo + hi)


def area(lo, hi):
    e = np.maximum(np.asarray(hi, np.float64) - lo, 0.0)
    return e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0]


class Layout:
    """One layout of a FlatTree with per-position structure: ``near``, ``far`` children
    (-1 for leaves) and each node's triangle positions ``tris[i]`` (into ``tree.order``)."""

    def __init__(self, tree, k):
        self.lo, self.hi = tree.lo[k], tree.hi[k]
        self.skip, self.first, self.count = tree.skip[k], tree.first[k], tree.count[k]
        m = len(self.count)
        inner = self.count == 0
        self.near = np.where(inner, np.arange(m) + 1, -1)
        self.far = np.full(m, -1)
        self.far[inner] = self.skip[self.near[inner]]
        self.tris = [None] * m
        for i in range(m - 1, -1, -1):                         # children come after parents
            self.tris[i] = (np.arange(self.first[i], self.first[i] + self.count[i])
                            if self.count[i] else
                            np.concatenate([self.tris[self.near[i]], self.tris[self.far[i]]]))

    def key(self, i):
        """The node's identity across layouts: (its lowest triangle position, its size)."""
        return int(self.tris[i].min()), len(self.tris[i])


def check_structure(tree, ntri, leaf_size):
    """Invariants of every layout; returns the layouts' `Layout` views."""
    k_layouts, m = tree.skip.shape
    assert np.array_equal(np.sort(tree.order), np.arange(ntri))
    views = []
    for k in range(k_layouts):
        lay = Layout(tree, k)
        skip, count, first = lay.skip, lay.count, lay.first
        inner = count == 0
        # Threading: every node's miss link is the end of its subtree, whose positions are
        # the node itself followed by its near and its far child's subtrees, so the root's
        # subtree tiles [0, M) and a walk visits every node exactly once.
        assert skip[0] == m and np.all(skip > np.arange(m)) and np.all(skip <= m)
        assert np.all(skip[~inner] == np.flatnonzero(~inner) + 1)
        i = np.flatnonzero(inner)
        assert np.all(skip[lay.far[i]] == skip[i])
        assert np.all(lay.far[i] > lay.near[i])
        seen = np.zeros(m, int)
        stack = [0]
        while stack:
            j = stack.pop()
            seen[j] += 1
            if count[j] == 0:
                stack += [lay.far[j], lay.near[j]]
        assert np.all(seen == 1)
        # Leaves: small, own disjoint ranges covering every triangle once; interior: 0, 0.
        assert np.all(count[~inner] >= 1) and count.max() <= leaf_size
        assert np.all(first[inner] == 0)
        ranges = np.concatenate([lay.tris[j] for j in np.flatnonzero(~inner)])
        assert np.array_equal(np.sort(ranges), np.arange(ntri))
        assert inner[0] == (m > 1)
        views.append(lay)
    return views


def check_boxes(tree, views, tris):
    lo, hi, _ = boxes(tris)
    lo, hi = lo[tree.order], hi[tree.order]
    for lay in views:
        for j, t in enumerate(lay.tris):
            # The node's box is exactly the union of its triangles' boxes, so it contains
            # them and its children.
            np.testing.assert_array_equal(lay.lo[j], lo[t].min(0).astype(np.float32))
            np.testing.assert_array_equal(lay.hi[j], hi[t].max(0).astype(np.float32))
            if lay.count[j] == 0:
                for c in (lay.near[j], lay.far[j]):
                    assert np.all(lay.lo[c] >= lay.lo[j]) and np.all(lay.hi[c] <= lay.hi[j])


def check_near_child_rule(tree, views, tris):
    """Layout k puts the upper child first iff bit a of k is set, a the split axis: across
    the eight layouts a node's flips spell out one axis, along which its lower child's
    centroids all lie at or below its upper child's."""
    cen = boxes(tris)[2][tree.order]
    base = views[0]                                            # layout 0: lower child first
    where = [{lay.key(j): j for j in range(len(lay.count))} for lay in views]
    for j in np.flatnonzero(base.count == 0):
        lower = base.key(base.near[j])
        flips = [lay.key(lay.near[where[k][base.key(j)]]) != lower for k, lay in enumerate(views)]
        axes = [a for a in range(3) if flips == [bool((k >> a) & 1) for k in range(8)]]
        assert len(axes) == 1, flips
        assert separated(cen, base.tris[base.near[j]], base.tris[base.far[j]], axes[0])


def separated(cen, lower, upper, a):
    """Whether ``lower``'s centroids lie at or below ``upper``'s along axis ``a``, up to the
    rounding of the builder's float32 centroids (2^-24 relative)."""
    tol = 2.0 ** -22 * np.abs(cen[np.r_[lower, upper], a]).max()
    return cen[lower, a].max() <= cen[upper, a].min() + tol


@pytest.mark.parametrize("name,leaf_size", default_run(
    [(name, size) for size in (1, 4) for name in SCENES], [
        (name, size) for size in (1, 4) for name in SCENES
        if (name, size) not in (("tiny", 1), ("quantized", 1))]))
def test_tree_invariants_in_every_layout(name, leaf_size):
    rng = np.random.default_rng(SCENES.index(name))
    tris = scene(name, rng)
    if len(tris[0]) > 5000:
        tris = [p[:3000] for p in tris]
    tree = build_tree(*tris, leaf_size=leaf_size, layouts=8)
    views = check_structure(tree, len(tris[0]), leaf_size)
    check_boxes(tree, views, tris)
    check_near_child_rule(tree, views, tris)


def test_one_layout_is_layout_zero_of_eight():
    tris = scene("mesh", np.random.default_rng(0))
    one, eight = build_tree(*tris, 4, 1), build_tree(*tris, 4, 8)
    for f1, f8 in zip(one[:5], eight[:5]):
        np.testing.assert_array_equal(f1[0], f8[0])
    np.testing.assert_array_equal(one.order, eight.order)


@pytest.mark.parametrize("t", [1, 2, 4, 5, 9])
def test_leaf_rule(t):
    """A node is a leaf iff it has at most leaf_size triangles: T <= leaf_size is one leaf."""
    tris = soup(np.random.default_rng(t), t)
    tree = build_tree(*tris, leaf_size=4, layouts=1)
    lay = Layout(tree, 0)
    sizes = np.array([len(x) for x in lay.tris])
    np.testing.assert_array_equal(lay.count > 0, sizes <= 4)
    assert (len(lay.count) == 1) == (t <= 4)


def reference_split_costs(lo, hi, cen):
    """float64 binned SAH of one node: ``(costs [3, BINS - 1], ambiguous)``, cost inf where a
    side is empty; ``ambiguous`` if a centroid lies within rounding of a bin boundary.

    A centroid's bin value ``BINS (c - cmin) / ext`` is computed by the builder in float32
    from float32 centroids, off by a few units of 2^-24 relative to ``max |c| + ext`` each
    step, so in bin units by ``eps = 2^-20 BINS (max |c| + ext) / ext`` at most."""
    n = len(cen)
    cmin, ext = cen.min(0), cen.max(0) - cen.min(0)
    costs = np.full((3, BINS - 1), np.inf)
    ambiguous = False
    total = area(lo.min(0), hi.max(0))
    for a in range(3):
        if ext[a] <= 0:
            continue
        u = BINS * (cen[:, a] - cmin[a]) / ext[a]
        eps = 2.0 ** -20 * BINS * (np.abs(cen[:, a]).max() + ext[a]) / ext[a]
        frac = np.abs(u - np.round(u))
        ambiguous |= bool(np.any((frac < eps) & (np.round(u) >= 1) & (np.round(u) < BINS)))
        b = np.minimum(np.floor(u), BINS - 1)
        for k in range(BINS - 1):
            left = b <= k
            nl = left.sum()
            if 0 < nl < n:
                sides = (area(lo[left].min(0), hi[left].max(0)) * nl
                         + area(lo[~left].min(0), hi[~left].max(0)) * (n - nl))
                costs[a, k] = C_TRAV + sides / total
    return costs, ambiguous


@pytest.mark.parametrize("name", ["soup", "clustered", "mesh"])
def test_every_split_follows_the_binned_sah_rule(name):
    """Every node of more than SMALL triangles takes a binned split no costlier than the
    cheapest of a float64 reference binning (up to float32 rounding of the builder's cost,
    a few units of 2^-24: relative 1e-5 is ample), or, where no boundary separates
    anything, a median split; smaller nodes split at the median of the widest centroid
    axis (``n // 2`` triangles below)."""
    tris = scene(name, np.random.default_rng(2))
    tree = build_tree(*tris, leaf_size=1, layouts=1)
    lay = Layout(tree, 0)
    lo, hi, cen = (x[tree.order] for x in boxes(tris))
    checked = binned = 0
    for j in np.flatnonzero(lay.count == 0):
        t, lower, upper = lay.tris[j], lay.tris[lay.near[j]], lay.tris[lay.far[j]]
        n = len(t)
        if n > SMALL:
            binned += 1
            costs, ambiguous = reference_split_costs(lo[t], hi[t], cen[t])
            if ambiguous:
                continue
            checked += 1
            if np.isfinite(costs.min()):
                got = C_TRAV + (area(lo[lower].min(0), hi[lower].max(0)) * len(lower)
                                + area(lo[upper].min(0), hi[upper].max(0)) * len(upper)
                                ) / area(lo[t].min(0), hi[t].max(0))
                assert got <= costs.min() * (1 + 1e-5), (j, got, costs.min())
                continue
        ext = cen[t].max(0) - cen[t].min(0)
        assert len(lower) == n // 2
        widest = [a for a in range(3) if ext[a] >= ext.max() - 2.0 ** -22 * np.abs(cen[t]).max()]
        assert any(separated(cen, lower, upper, a) for a in widest)
    assert binned > 20 and checked >= 0.8 * binned


def median_tree_cost(lo, hi, cen, leaf_size):
    """SAH cost (root area units) of the object-median tree (widest centroid axis)."""
    root = area(lo.min(0), hi.max(0))
    total, stack = 0.0, [np.arange(len(cen))]
    while stack:
        t = stack.pop()
        a = area(lo[t].min(0), hi[t].max(0)) / root
        if len(t) <= leaf_size:
            total += a * len(t)
            continue
        total += a * C_TRAV
        axis = np.argmax(np.ptp(cen[t], 0))
        t = t[np.argsort(cen[t, axis], kind="stable")]
        stack += [t[: len(t) // 2], t[len(t) // 2:]]
    return total


def tree_cost(tree):
    """SAH cost: interior nodes' area / root area times C_TRAV, leaves' times their count."""
    a = area(tree.lo[0], tree.hi[0])
    return float(np.sum(a / a[0] * np.where(tree.count[0] == 0, C_TRAV, tree.count[0])))


@pytest.mark.parametrize("name", ["clustered", "mesh"])
def test_sah_tree_no_costlier_than_median_tree(name):
    """Greedy SAH is not optimal, but on scenes of uneven density it beats the object median
    by far; a tree no cheaper than the median one means the SAH splits went wrong."""
    tris = scene(name, np.random.default_rng(3))
    lo, hi, cen = boxes(tris)
    tree = build_tree(*tris, leaf_size=4, layouts=1)
    assert tree_cost(tree) < median_tree_cost(lo, hi, cen, 4)


def flat_grid(n):
    """A flat ``n x n`` grid in the plane z = 0, in scanline order: ``2 n^2`` triangles."""
    u = np.linspace(-1, 1, n + 1)
    v = np.stack(np.meshgrid(u, u, [0.0], indexing="ij"), -1).reshape(-1, 3)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)).ravel()
    f = np.concatenate([np.stack([i, i + n + 1, i + 1], 1),
                        np.stack([i + 1, i + n + 1, i + n + 2], 1)])
    v = v[f].astype(np.float32)
    return [v[:, k] for k in range(3)]


def test_uniting_runs_changes_nothing(monkeypatch):
    """Runs of consecutive triangles in the same bins on all axes are united before binning
    (`build._merge_runs`: min of ``lo``, max of ``hi`` and their count, exact). A grid in
    scanline order has long runs near the root; its tree is the same without uniting."""
    from jaxppg.accel import build
    tris = flat_grid(100)
    united, unite = [], build._merge_runs

    def counting(x, keys):
        out = unite(x, keys)
        united.append(out[2] is not None and keys.shape[1] > 0)
        return out

    monkeypatch.setattr(build, "_merge_runs", counting)
    tree = build_tree(*tris, leaf_size=4, layouts=8)
    assert any(united)
    monkeypatch.setattr(build, "_MERGE", 0.0)
    plain = build_tree(*tris, leaf_size=4, layouts=8)
    for f, g in zip(tree, plain):
        np.testing.assert_array_equal(f, g)


@pytest.mark.parametrize("scale", [2.0 ** -100, 2.0 ** 100])
def test_power_of_two_scaling_gives_the_same_tree(scale):
    """Scaling every coordinate by a power of two is exact in float32 (far from under- and
    overflow: coordinates 2^-106 to 2^101, box areas beyond float32's range), and every cost
    the builder compares scales by the same factor, so the tree is the same."""
    tris = scene("clustered", np.random.default_rng(4))
    tree = build_tree(*tris, leaf_size=4, layouts=8)
    scaled = build_tree(*(p * np.float32(scale) for p in tris), leaf_size=4, layouts=8)
    np.testing.assert_array_equal(scaled.order, tree.order)
    for f, g in zip(tree[2:5], scaled[2:5]):
        np.testing.assert_array_equal(f, g)
    np.testing.assert_array_equal(scaled.lo, tree.lo * np.float32(scale))
    np.testing.assert_array_equal(scaled.hi, tree.hi * np.float32(scale))


def rays(tris, rng, n):
    """Rays from around the scene's box at random points of random triangles and of the box;
    a quarter with a finite ``tmax``."""
    v = np.concatenate(tris).astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    size = np.maximum(hi - lo, 1e-3 * np.abs(hi).max())
    k = rng.integers(0, len(tris[0]), n)
    u, w = rng.uniform(0, 0.5, (2, n, 1))
    target = tris[0][k] + u * (tris[1][k] - tris[0][k]) + w * (tris[2][k] - tris[0][k])
    target[n // 2:] = lo + rng.uniform(size=(n - n // 2, 3)) * (hi - lo)
    o = lo + (rng.uniform(size=(n, 3)) * 3 - 1) * size
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = np.full(n, np.inf)
    tmax[: n // 4] = rng.uniform(0, 2, n // 4) * np.linalg.norm(size)
    return o.T.astype(np.float32), d.T.astype(np.float32), tmax.astype(np.float32)


def check_against_brute(tris, rng, n, **options):
    o, d, tmax = rays(tris, rng, n)
    found = []
    for method in ("brute", "bvh"):
        accel, order = build_bvh(*tris, method=method, **options)
        hit = jax.jit(intersect)(accel, o, d, tmax)
        found.append((np.asarray(hit.t), np.asarray(hit.prim), order,
                      np.asarray(jax.jit(occluded)(accel, o, d, tmax))))
    (t0, p0, _, occ0), (t1, p1, _, occ1) = found
    # Both test the same triangles with the same code and the tree's boxes are
    # conservative: the same rays hit, at the same (closest) distance.
    np.testing.assert_array_equal(p1 < 0, p0 < 0)
    np.testing.assert_allclose(t1, t0, rtol=1e-6)
    np.testing.assert_array_equal(occ1, occ0)
    return np.mean(p0 >= 0)


@pytest.mark.parametrize("name", default_run(QUERY_SCENES, ("identical", "mesh")))
def test_queries_match_brute_force(name):
    rng = np.random.default_rng(7)
    tris = scene(name, rng)
    hits = check_against_brute(tris, rng, 2048, layouts=8, leaf_size=4)
    assert hits > 0.05


@pytest.mark.parametrize("layouts,leaf_size", default_run([(1, 1), (1, 4), (8, 1)], [(1, 1)]))
def test_queries_match_brute_force_other_options(layouts, leaf_size):
    rng = np.random.default_rng(8)
    check_against_brute(scene("clustered", rng), rng, 2048, layouts=layouts, leaf_size=leaf_size)


@pytest.mark.slow
def test_million_triangles_in_a_tiny_box():
    """2^20 triangles in a box 2^-10 wide: threading invariants and brute force."""
    rng = np.random.default_rng(9)
    tris = tiny_box(rng, 2 ** 20, 0.0, 2 ** -18)
    n = len(tris[0])
    tree = build_tree(*tris, leaf_size=4, layouts=1)
    assert np.array_equal(np.sort(tree.order), np.arange(n))
    skip, count, first = tree.skip[0], tree.count[0], tree.first[0]
    inner = np.flatnonzero(count == 0)
    assert skip[0] == len(count) and np.all(skip[count > 0] == np.flatnonzero(count > 0) + 1)
    assert np.all(skip[skip[inner + 1]] == skip[inner]) and np.all(skip[inner] > inner + 1)
    leaves = np.flatnonzero(count > 0)
    leaves = leaves[np.argsort(first[leaves])]                 # their ranges tile [0, T)
    assert np.array_equal(first[leaves], np.cumsum(count[leaves]) - count[leaves])
    assert count.sum() == n and count.max() <= 4
    lo, hi = tree.lo[0], tree.hi[0]
    v = np.stack(tris, 1)[tree.order]
    node = np.repeat(leaves, count[leaves])                    # the leaf of each triangle
    assert np.all(v.min(1) >= lo[node]) and np.all(v.max(1) <= hi[node])
    for c in (inner + 1, skip[inner + 1]):
        assert np.all(lo[c] >= lo[inner]) and np.all(hi[c] <= hi[inner])
    assert check_against_brute(tris, rng, 1024) > 0.05
