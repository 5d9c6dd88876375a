"""Embree against the JAX BVH: the same hits on the bundled and random scenes, the same images
for a fixed seed, the choice of accelerator, and the Embree scene's lifetime.

The queries themselves are checked against a float64 brute force in tests/test_bvh.py (every
test there runs with ``embree`` too)."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxppg
from jaxppg import accel, cli
from jaxppg.accel import choice, embree
from jaxppg.errors import JaxppgError
from jaxppg.render import geometry
from random_scenes import random_scene
from differential import _random_rays

pytestmark = pytest.mark.skipif(not embree.available(), reason="embreex is not installed")

# Rays whose closest triangle may differ between the two accelerators: ties through a shared
# edge or vertex and coincident faces, decided by float32 rounding in each test's own way.
TIE_SHARE = 0.005


def hits(scene_accel, order, o, d, tmax):
    """``(input triangle or -1, t, b1, b2)`` of rays ``o, d [N, 3]``."""
    h = jax.jit(accel.intersect)(scene_accel, jnp.asarray(o.T), jnp.asarray(d.T), tmax)
    prim = np.asarray(h.prim)
    return (np.where(prim >= 0, order[np.maximum(prim, 0)], -1),) + tuple(
        np.asarray(x) for x in (h.t, h.b1, h.b2))


def compare(p0, p1, p2, o, d, tmax, tie_share=TIE_SHARE):
    """The hits of both accelerators; asserts they agree but for at most ``tie_share`` of the
    rays, bit for bit where they chose the same triangle, and that ties are at the same
    distance. Returns Embree's hits and where the triangles are the same."""
    a = hits(*choice.build_embree(p0, p1, p2), o, d, tmax)
    b = hits(*accel.build_bvh(p0, p1, p2), o, d, tmax)
    same = a[0] == b[0]
    assert same.mean() >= 1 - tie_share, f"{(~same).sum()} of {len(same)} rays differ"
    for x, y in zip(a[1:], b[1:]):
        np.testing.assert_array_equal(x[same], y[same])
    tie = ~same & (a[0] >= 0) & (b[0] >= 0)
    np.testing.assert_allclose(a[1][tie], b[1][tie], rtol=1e-5)
    return a, same


@pytest.mark.parametrize("seed", [0, 1] + [pytest.param(k, marks=pytest.mark.slow) for k in range(2, 6)])
def test_random_scenes_same_hits(seed, tmp_path):
    """The random scenes of the differential tests: rays from all over their bounds."""
    path = random_scene(seed).write(tmp_path)
    d = jaxppg.scene.load_description(str(path))
    scene = jaxppg.load_scene(path, accel="bvh")
    o, direction = _random_rays(scene, np.random.default_rng(seed), 4096)
    tmax = np.full(4096, np.inf, np.float32)
    tmax[:1024] = np.random.default_rng(seed).uniform(0, 2, 1024).astype(np.float32)
    (prim, *_), _ = compare(d.p0, d.p1, d.p2, o, direction, tmax)
    # scenes whose shapes are mostly analytic hold few triangles (seed 4: 2.3 % of the rays hit)
    assert (prim >= 0).sum() >= 40


def test_bundled_scene_and_spawned_rays():
    """Camera-like rays into the Cornell box, then rays leaving the hit points along random
    directions from origins pushed off by `geometry.spawn` (as the path tracer's): neither
    accelerator re-hits the surface left, and both agree."""
    d = jaxppg.scene.load_description(str(jaxppg.api.DEFAULT_SCENE))
    rng = np.random.default_rng(1)
    n = 8192
    o = np.tile(np.float32([0.0, 0.0, 3.9]), (n, 1))
    target = np.c_[rng.uniform(-1, 1, (n, 2)), np.full(n, -1.0)]
    direction = (target - o) / np.linalg.norm(target - o, axis=1, keepdims=True)
    direction = direction.astype(np.float32)
    (prim, t, b1, b2), _ = compare(d.p0, d.p1, d.p2, o, direction, np.full(n, np.inf, np.float32))
    assert (prim >= 0).all()
    p0, p1, p2 = (np.asarray(x, np.float64)[prim] for x in (d.p0, d.p1, d.p2))
    p = p0 + b1[:, None] * (p1 - p0) + b2[:, None] * (p2 - p0)
    ng = np.cross(p1 - p0, p2 - p0)
    ng /= np.linalg.norm(ng, axis=1, keepdims=True)
    out = rng.normal(size=(n, 3))
    out *= np.sign(np.sum(out * ng, 1) * np.sum(-direction * ng, 1))[:, None]   # back out
    out = (out / np.linalg.norm(out, axis=1, keepdims=True)).astype(np.float32)
    origin = np.asarray(geometry.spawn(jnp.asarray(p.T, jnp.float32), jnp.asarray(ng.T, jnp.float32),
                                       jnp.asarray(out.T))).T
    (again, t2, _, _), _ = compare(d.p0, d.p1, d.p2, origin, out, np.full(n, np.inf, np.float32))
    assert not np.any((again == prim) & (t2 < 1e-3))


def test_edge_cases_agree():
    """Grazing rays in a face's plane, rays along edges, coincident faces, tmax = 0 and
    negative, zero and non-finite directions."""
    rng = np.random.default_rng(2)
    square = np.float32([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    quad = [square[[0, 1]], square[[1, 2]], square[[2, 3]]]               # two triangles
    p0 = np.concatenate([quad[0], quad[0] + [0, 0, 0.5], quad[0] + [0, 0, 0.5]])
    p1 = np.concatenate([quad[1], quad[1] + [0, 0, 0.5], quad[1] + [0, 0, 0.5]])
    p2 = np.concatenate([quad[2], quad[2] + [0, 0, 0.5], quad[2] + [0, 0, 0.5]])  # coincident
    n = 2048
    o = np.c_[rng.uniform(-0.5, 1.5, (n, 2)), rng.choice([-1.0, 2.0], n)].astype(np.float32)
    d = np.c_[rng.normal(scale=0.1, size=(n, 2)), -np.sign(o[:, 2])].astype(np.float32)
    d[:256, 2] = 0.0                                  # grazing: in the planes z = 0, 0.5
    o[:256, 2] = rng.choice([0.0, 0.5], 256)
    d[256:512] = [1, 1, 0]                            # along the shared diagonal edge
    o[256:512] = np.c_[rng.uniform(-1, 0, (256, 1)).repeat(2, 1), np.zeros(256)]
    d[512:520] = 0.0
    d[520:528] = np.nan
    d /= np.where(np.linalg.norm(d, axis=1, keepdims=True) > 0,
                  np.linalg.norm(d, axis=1, keepdims=True), 1.0)
    tmax = np.full(n, np.inf, np.float32)
    tmax[600:700] = 0.0
    tmax[700:800] = -1.0
    tmax[800:900] = np.nan
    (prim, t, _, _), same = compare(p0, p1, p2, o, d, tmax, tie_share=1.0)
    # coincident faces and the shared edge are ties: both hit, at the same t (checked above);
    # grazing rays (in a face's plane) may hit or miss by rounding
    missed_by_one = ~same & ((prim < 0) | (hits(*accel.build_bvh(p0, p1, p2), o, d, tmax)[0] < 0))
    assert not missed_by_one[256:].any()
    assert (prim[512:528] == -1).all() and (prim[600:900] == -1).all()
    assert (prim[1024:] >= 0).mean() > 0.1
    occ = [np.asarray(jax.jit(accel.occluded)(a, jnp.asarray(o.T), jnp.asarray(d.T), tmax))
           for a, _ in (choice.build_embree(p0, p1, p2), accel.build_bvh(p0, p1, p2))]
    assert (occ[0] == occ[1])[same].all()
    assert not occ[0][600:900].any()


@pytest.mark.parametrize("integrator", ["path", pytest.param("ppg", marks=pytest.mark.slow)])
def test_images_agree_for_a_fixed_seed(integrator):
    """The Cornell box rendered with either accelerator: the same image but for the pixels
    where a path met a tie (a ray through an edge), at most `TIE_SHARE` of them."""
    images = [jaxppg.render(jaxppg.load_scene(None, accel=kind, res=32), spp=16,
                            integrator=integrator, seed=3)[0] for kind in ("embree", "bvh")]
    differ = (images[0] != images[1]).any(-1)
    assert differ.mean() <= TIE_SHARE


def test_choice_and_errors():
    """``auto``: Embree for scenes above 512 triangles on the CPU, the JAX BVH (brute force)
    below; an unknown name is refused before the scene loads."""
    on_cpu = jax.default_backend() == "cpu"
    assert accel.resolve("auto", 513) == ("embree" if on_cpu else "bvh")
    assert accel.resolve("auto", 512) == "bvh"
    assert jaxppg.load_scene(None, res=8).arrays.accel.method == "brute"
    assert jaxppg.load_scene(None, accel="embree", res=8).arrays.accel.method == "embree"
    with pytest.raises(JaxppgError, match="accel='kd-tree': choose one of auto, embree, bvh"):
        jaxppg.load_scene(None, accel="kd-tree")


def test_scenes_share_a_program_and_a_released_scene_is_an_error():
    """Two Embree scenes of the same shapes run one compiled program, each its own geometry;
    a query on a geometry that was freed raises a clear error instead of reading freed memory."""
    tri = np.float32([[[0, 0, 1], [1, 0, 1], [0, 1, 1]]])
    far = tri + np.float32([0, 0, 2])
    o = jnp.full((3, 1), 0.2, jnp.float32).at[2, 0].set(0.0)
    d = jnp.asarray([[0.0], [0.0], [1.0]], jnp.float32)
    find = jax.jit(lambda *args: accel.intersect(*args))     # a cache of its own
    near_accel, _ = choice.build_embree(*np.moveaxis(tri, 1, 0))
    far_accel, _ = choice.build_embree(*np.moveaxis(far, 1, 0))
    t = [float(find(a, o, d, jnp.full(1, jnp.inf)).t[0]) for a in (near_accel, far_accel)]
    assert t == pytest.approx([1.0, 3.0]) and find._cache_size() == 1
    stale = jnp.asarray(far_accel.geometry)
    del far_accel
    with pytest.raises(Exception, match="was released"):
        embree.closest_prim(stale, o, d, jnp.full(1, jnp.inf)).block_until_ready()


@pytest.mark.slow
def test_cli_accel_option(tmp_path, capsys):
    out, stats = tmp_path / "box.exr", tmp_path / "s.json"
    assert cli.main(["render", "--spp", "2", "--set", "res=16", "--set", "accel=embree",
                     "--out", str(out), "--stats", str(stats)]) == 0
    assert json.loads(stats.read_text())["accel"] == "embree"
    assert cli.main(["render", "--set", "accel=gpu", "--out", str(tmp_path / "x.exr")]) == 2
    assert "accel='gpu'" in capsys.readouterr().err and not (tmp_path / "x.exr").exists()
