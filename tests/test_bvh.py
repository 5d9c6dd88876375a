"""Accelerator queries (JAX brute force, JAX BVH, Embree) against an independent float64
numpy brute force, and the BVH's build invariants."""
import jax
import numpy as np
import pytest
import trimesh

from jaxppg.accel import build_bvh, intersect, occluded
from jaxppg.accel.build import build_tree
from jaxppg.accel.choice import build_embree

METHODS = ["brute", "bvh", "embree"]


def build(tris, method, **options):
    """``(accel, order)`` of one of `METHODS`."""
    return build_embree(*tris) if method == "embree" else build_bvh(*tris, method=method, **options)


def reference(p0, p1, p2, o, d, tmax):
    """Möller–Trumbore in float64 over all rays x triangles: ``(t [N,T], b1, b2)``, inf = miss."""
    p0, p1, p2 = (np.asarray(p, np.float64)[None] for p in (p0, p1, p2))
    o, d = (np.asarray(x, np.float64).T[:, None, :] for x in (o, d))
    e1, e2 = p1 - p0, p2 - p0
    pv = np.cross(d, e2)
    det = np.sum(e1 * pv, -1)
    ok = np.abs(det) > 1e-300
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o - p0
    u = np.sum(tv * pv, -1) * inv
    qv = np.cross(tv, e1)
    v = np.sum(d * qv, -1) * inv
    t = np.sum(e2 * qv, -1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < np.asarray(tmax)[:, None])
    return np.where(hit, t, np.inf), u, v


def soup(rng, n, spread=1.0):
    """Random triangles of varied size in [-1, 1]^3."""
    c = rng.uniform(-1, 1, (n, 3))
    size = spread * rng.uniform(0.02, 0.4, (n, 1, 1))
    v = c[:, None, :] + size * rng.normal(size=(n, 3, 3))
    return [v[:, k].astype(np.float32) for k in range(3)]


def random_rays(rng, n):
    o = rng.uniform(-1.5, 1.5, (3, n)).astype(np.float32)
    d = rng.normal(size=(3, n))
    # Some axis-parallel rays and rays with zero components.
    d[:, : n // 8] = 0.0
    d[rng.integers(0, 3, n // 8), np.arange(n // 8)] = rng.choice([-1.0, 1.0], n // 8)
    d[0, n // 8: n // 4] = 0.0
    d /= np.linalg.norm(d, axis=0)
    return o, d.astype(np.float32)


def check_closest(tris, o, d, tmax, method, **options):
    accel, order = build(tris, method, **options)
    hit = jax.jit(intersect)(accel, o, d, tmax)
    t, prim, b1, b2 = (np.asarray(x) for x in hit)
    tr, ur, vr = reference(*tris, o, d, tmax)
    best = tr.min(1)
    miss = ~np.isfinite(best)
    np.testing.assert_array_equal(prim < 0, miss)
    assert np.all(np.isinf(t[miss]))
    h = ~miss
    np.testing.assert_allclose(t[h], best[h], rtol=1e-4, atol=1e-5)
    # The reported triangle is a closest one (ties allowed) and its barycentrics match.
    k = order[prim[h]]
    rows = np.flatnonzero(h)
    np.testing.assert_allclose(tr[rows, k], best[h], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(b1[h], ur[rows, k], atol=2e-4)
    np.testing.assert_allclose(b2[h], vr[rows, k], atol=2e-4)
    occ = np.asarray(jax.jit(occluded)(accel, o, d, tmax))
    np.testing.assert_array_equal(occ, ~miss)
    return miss.mean()


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("ntri", [40, 300])
def test_random_soup_matches_reference(method, ntri):
    rng = np.random.default_rng(ntri)
    tris = soup(rng, ntri)
    o, d = random_rays(rng, 3000)
    tmax = np.full(3000, np.inf, np.float32)
    tmax[:1000] = rng.uniform(0.0, 2.0, 1000)          # cut-offs
    miss = check_closest(tris, o, d, tmax, method)
    assert 0.02 < miss < 0.98                           # both hits and misses exercised


@pytest.mark.parametrize("method", ["brute", "bvh"])
def test_rays_leaving_a_surface_do_not_rehit_it(method):
    """The JAX test never hits a triangle from an origin within rounding of its plane (Embree
    may, at t ~ 0, as in Mitsuba 3: the path tracer's origins are pushed off, see
    tests/test_embree.py)."""
    rng = np.random.default_rng(3)
    tris = soup(rng, 100, spread=2.0)
    accel, order = build(tris, method)
    # Origins exactly on triangles (float32 barycentric points), leaving along +-normal.
    k = rng.integers(0, 100, 2000)
    u, v = rng.uniform(0, 0.5, (2, 2000))
    p0, p1, p2 = (x[k].astype(np.float64) for x in tris)
    o = (p0 + u[:, None] * (p1 - p0) + v[:, None] * (p2 - p0)).astype(np.float32).T
    n = np.cross(p1 - p0, p2 - p0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = (n * rng.choice([-1.0, 1.0], (2000, 1))).astype(np.float32).T
    tmax = np.full(2000, np.inf, np.float32)
    hit = jax.jit(intersect)(accel, o, d, tmax)
    own = order[np.asarray(hit.prim)] == k
    assert not np.any(own & (np.asarray(hit.prim) >= 0))
    # Everything else still agrees with the reference once the own triangle is removed.
    tr, _, _ = reference(*tris, o, d, tmax)
    tr[np.arange(2000), k] = np.inf
    best = tr.min(1)
    far = np.isfinite(best)
    np.testing.assert_array_equal(np.asarray(hit.prim) >= 0, far)
    np.testing.assert_allclose(np.asarray(hit.t)[far], best[far], rtol=1e-4, atol=1e-5)


def cube(rng):
    """A closed, randomly rotated, translated and scaled cube mesh (12 triangles)."""
    m = trimesh.creation.box(extents=[1.0, 0.7, 1.3])
    rot = trimesh.transformations.random_rotation_matrix(rng.uniform(size=3))
    m.apply_transform(rot)
    m.apply_scale(2.5)
    m.apply_translation([3.0, -1.0, 0.5])
    v = m.vertices[m.faces].astype(np.float32)
    return m, [v[:, k] for k in range(3)]


def grazing(mesh, edge, s, d):
    """``bool [n]``: the ray of direction ``d [3, n]`` aimed at point ``s`` along ``edge [n, 2]``
    (``s = 0``: its first vertex) touches the mesh on its silhouette: the faces around the
    target face both towards the ray and away from it."""
    faces = mesh.faces
    out = np.zeros(len(edge), bool)
    for i, (a, b) in enumerate(edge):
        around = np.isin(faces, [a] if s[i] == 0.0 else [a, b]).sum(1) >= (1 if s[i] == 0.0 else 2)
        facing = mesh.face_normals[around] @ d[:, i]
        out[i] = facing.min() < 0 < facing.max()
    return out


@pytest.mark.parametrize("method", METHODS)
def test_closed_cube_edges_and_vertices_never_leak(method):
    rng = np.random.default_rng(7)
    m, tris = cube(rng)
    accel, _ = build(tris, method)
    verts = m.vertices
    edges = m.edges_unique
    n = 6000
    e = edges[rng.integers(0, len(edges), n)]
    s = rng.uniform(0, 1, (n, 1))
    s[: n // 6] = 0.0                                   # vertices
    s[n // 6: n // 3] = 0.5                             # edge midpoints
    target = verts[e[:, 0]] * (1 - s) + verts[e[:, 1]] * s
    centre = verts.mean(0)
    # A ray from outside a convex body aimed at a boundary point must hit it (at or before the
    # target); so must a ray from inside. One ray count for all queries: one compilation.
    # Embree's watertight test may miss a ray that only grazes the body (aimed at a silhouette
    # edge or vertex: rounded to float32 it passes just outside); the JAX test's widened edges
    # take those too.
    outside = centre + 4.0 * (target - centre) + rng.normal(size=(n, 3)) * 3.0
    inside = centre + rng.uniform(-0.2, 0.2, (n, 3))
    find, occ = jax.jit(intersect), jax.jit(occluded)
    tmax = np.full(n, np.inf, np.float32)
    for start in (outside, inside):
        d = target - start
        o = start.astype(np.float32).T
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32).T
        must = np.ones(n, bool)
        if method == "embree" and start is outside:
            must = ~grazing(m, e, s[:, 0], d)
            assert must.mean() > 0.7
        assert np.all(np.asarray(find(accel, o, d, tmax).prim)[must] >= 0)
        assert np.all(np.asarray(occ(accel, o, d, tmax))[must])
    # From inside a closed mesh every direction hits.
    o = (centre + rng.uniform(-0.3, 0.3, (n, 3))).astype(np.float32).T
    d = rng.normal(size=(3, n))
    d[:, :600] = np.eye(3)[:, rng.integers(0, 3, 600)]
    d = (d / np.linalg.norm(d, axis=0)).astype(np.float32)
    assert np.all(np.asarray(find(accel, o, d, tmax).prim) >= 0)


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_triangles_never_hit(method):
    rng = np.random.default_rng(11)
    tris = soup(rng, 80)
    bad = np.arange(0, 80, 5)
    tris[1][bad[::2]] = tris[0][bad[::2]]                           # two equal vertices
    col = bad[1::2]                                                 # exactly collinear
    tris[0][col] = np.round(tris[0][col] * 64) / 64
    tris[1][col] = tris[0][col] + np.float32([0.25, 0.5, 0.75])
    tris[2][col] = tris[0][col] + np.float32([0.5, 1.0, 1.5])
    tris[0][3] = np.nan
    accel, order = build(tris, method)
    assert sorted(order.tolist()) == list(range(80))
    o, d = random_rays(rng, 2000)
    tmax = np.full(2000, np.inf, np.float32)
    prim = np.asarray(jax.jit(intersect)(accel, o, d, tmax).prim)
    assert not np.isin(order[prim[prim >= 0]], np.r_[bad, 3]).any()
    good = [np.delete(x, np.r_[bad, 3], axis=0) for x in tris]
    check_closest(good, o, d, tmax, method)


@pytest.mark.parametrize("method", METHODS)
def test_no_hit_where_tmax_is_not_positive(method):
    """0 < t < tmax: rays whose tmax is 0 or negative (dead lanes, unusable shadow rays)
    neither hit nor are occluded, and the others in their packets are unaffected."""
    rng = np.random.default_rng(8)
    tris = soup(rng, 100 if method == "brute" else 1000)
    o, d = random_rays(rng, 1024)
    tmax = np.where(rng.uniform(size=1024) < 0.5, np.inf, rng.choice([0.0, -1.0, -np.inf], 1024))
    tmax = tmax.astype(np.float32)
    accel, _ = build(tris, method)
    hit = jax.jit(intersect)(accel, o, d, tmax)
    occ = np.asarray(jax.jit(occluded)(accel, o, d, tmax))
    off = tmax <= 0
    assert np.all(np.asarray(hit.prim)[off] == -1) and not occ[off].any()
    best = reference(*tris, o, d, np.full(1024, np.inf))[0].min(1)[~off]
    np.testing.assert_allclose(np.asarray(hit.t)[~off], best, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(occ[~off], np.isfinite(best))


@pytest.mark.parametrize("method", METHODS)
def test_empty_scene(method):
    empty = [np.zeros((0, 3), np.float32)] * 3
    accel, order = build(empty, method)
    assert order.shape == (0,)
    o = np.zeros((3, 5), np.float32)
    d = np.tile(np.float32([[1], [0], [0]]), (1, 5))
    hit = intersect(accel, o, d, np.full(5, np.inf, np.float32))
    assert np.all(np.isinf(np.asarray(hit.t))) and np.all(np.asarray(hit.prim) == -1)
    assert not np.any(np.asarray(occluded(accel, o, d, np.full(5, np.inf, np.float32))))


def test_sah_build_invariants():
    rng = np.random.default_rng(5)
    tris = soup(rng, 700)
    tree = build_tree(*tris, leaf_size=4, layouts=8)
    k_layouts, m = tree.skip.shape
    assert k_layouts == 8
    assert sorted(tree.order.tolist()) == list(range(700))
    v = np.stack(tris, 1)[tree.order]                                 # [T, 3, 3] in order
    boxes0 = None
    for k in range(8):
        lo, hi, skip = tree.lo[k], tree.hi[k], tree.skip[k]
        first, count = tree.first[k], tree.count[k]
        leaves = np.flatnonzero(count > 0)
        # Every triangle in exactly one leaf; leaves are small and contain their triangles.
        ranges = np.concatenate([np.arange(first[i], first[i] + count[i]) for i in leaves])
        assert sorted(ranges.tolist()) == list(range(700))
        assert count.max() <= 4
        for i in leaves:
            tv = v[first[i]: first[i] + count[i]].reshape(-1, 3)
            assert np.all(tv >= lo[i]) and np.all(tv <= hi[i])
        # Children (first = i + 1, second = skip[i + 1]) lie inside their parent; the
        # root's miss link ends the traversal and every node is reached exactly once.
        assert skip[0] == m
        seen = np.zeros(m, int)
        stack = [0]
        while stack:
            i = stack.pop()
            seen[i] += 1
            if count[i] == 0:
                for c in (i + 1, skip[i + 1]):
                    assert np.all(lo[c] >= lo[i]) and np.all(hi[c] <= hi[i])
                    stack.append(c)
                assert skip[skip[i + 1]] == skip[i]
        assert np.all(seen == 1)
        # All layouts hold the same nodes, in different orders.
        boxes = np.sort(np.concatenate([lo, hi], 1).view(np.complex64).ravel())
        if boxes0 is None:
            boxes0 = boxes
        np.testing.assert_array_equal(boxes, boxes0)


@pytest.mark.parametrize("layouts,leaf_size", [(1, 1), (8, 1), (1, 4), (8, 4)])
def test_layouts_and_leaf_sizes_agree(layouts, leaf_size):
    rng = np.random.default_rng(9)
    tris = soup(rng, 200)
    o, d = random_rays(rng, 1500)
    accel, _ = build_bvh(*tris, method="bvh", layouts=layouts, leaf_size=leaf_size)
    tree = build_tree(*tris, leaf_size=leaf_size, layouts=layouts)
    # One row per interior node and one per triangle (leaves have no row of their own), and
    # the done row.
    assert accel.rows.shape[0] == layouts * (np.sum(tree.count[0] == 0) + 200 + 1)
    check_closest(tris, o, d, np.full(1500, np.inf, np.float32), "bvh", layouts=layouts,
                  leaf_size=leaf_size)


@pytest.mark.parametrize("leaf_size", [1, 3])
def test_node_rows_are_a_threaded_box_hierarchy(leaf_size):
    """In each layout the rows are depth-first: an interior row's subtree is the rows up to
    its miss link, subtrees nest, every triangle has exactly one row (its own affine data),
    inside the box of every interior row whose subtree holds it, and linked to the next row;
    the last row ends traversal (zeros, linked to itself)."""
    rng = np.random.default_rng(4)
    tris = soup(rng, 300)
    accel, order = build_bvh(*tris, method="bvh", leaf_size=leaf_size, layouts=8)
    verts = np.stack(tris, 1)[order]                                   # [T, 3, 3] in order
    rows = np.asarray(accel.rows).reshape(8, -1, 16)
    m = rows.shape[1] - 1
    for r in rows:
        assert np.all(r[m, :14] == 0) and tuple(r[m].view(np.int32)[14:]) == (m, 0)
        r = r[:m]
        link, prim = r.view(np.int32)[:, 14], r.view(np.int32)[:, 15]
        tri = np.flatnonzero(prim >= 0)
        assert sorted(prim[tri].tolist()) == list(range(300))
        np.testing.assert_array_equal(r[tri, :14], np.asarray(accel.tris)[prim[tri], :14])
        np.testing.assert_array_equal(link[tri], tri + 1)
        assert link[0] == m
        for i in np.flatnonzero(prim < 0):
            inside = np.arange(i + 1, link[i])
            assert i < link[i] <= m and np.all(link[inside] <= link[i])
            v = verts[prim[inside[prim[inside] >= 0]]].reshape(-1, 3)
            assert len(v) and np.all(v >= r[i, :3]) and np.all(v <= r[i, 3:6])


def test_auto_method_by_size():
    rng = np.random.default_rng(1)
    assert build_bvh(*soup(rng, 30))[0].method == "brute"
    assert build_bvh(*soup(rng, 1000))[0].method == "bvh"
