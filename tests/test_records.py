"""Training records of the guided integrator: crediting contributions and local radiance.

In the white furnace (closed diffuse cube of albedo a emitting Le, max_depth D) the radiance
arriving at vertex i along its sampled direction is Le Σ_{k=0}^{D−i−2} a^k, and with NEE on
(the vertex's own emitter hit and NEE belong to the vertex before) Le Σ_{k=1}^{D−i−2} a^k.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimates import load
from jaxppg.guiding import records, sdtree
from jaxppg.render import vertices
from jaxppg.guiding.mixture import make_guide
from jaxppg.render.camera import generate_rays
from jaxppg.render.driver import path_settings
from jaxppg.render.path import trace
from test_render_closed_form import ALBEDO, FURNACE, LE

MAX_DEPTH = 5


def test_credit_goes_to_each_paths_own_slot():
    rec = vertices.empty(3, 5)
    contribution = jnp.arange(15, dtype=jnp.float32).reshape(3, 5) + 1.0
    before = jnp.asarray([0, 3, 1, 1, 2], jnp.int32)
    path = jnp.asarray([3, 0, 4, 1, 2], jnp.int32)           # lane l holds path path[l]
    credit = np.asarray(vertices.credit(rec, before, contribution, path).credit)
    expected = np.zeros((4, 3, 5), np.float32)
    expected[np.asarray(before), :, np.asarray(path)] = np.asarray(contribution).T
    np.testing.assert_array_equal(credit, expected)
    # a scalar index credits every path at that slot
    np.testing.assert_array_equal(
        np.asarray(vertices.credit(rec, jnp.int32(2), contribution, jnp.arange(5)).credit)[2],
        np.asarray(contribution))


def _furnace_records(tmp_path, nee, guided, spp=64, seed=1, raw=False):
    scene = load(FURNACE.format(albedo=ALBEDO, le=LE), tmp_path, max_depth=str(MAX_DEPTH))
    settings = path_settings(scene, nee)._replace(record_vertices=MAX_DEPTH - 1)
    config = sdtree.SDTreeConfig(spatial_capacity=15, dir_capacity=64)
    tree = sdtree.new(scene.bbox_min, scene.bbox_max, config)
    guide = make_guide(tree, jnp.full((15,), 0.5), jnp.asarray(guided), jnp.asarray(nee == "always"))
    n = scene.width * scene.height * spp
    pixel = jnp.arange(n, dtype=jnp.int32) % (scene.width * scene.height)
    key = jax.random.key(seed)
    o, d = generate_rays(scene.arrays.camera, scene.width, scene.height, pixel,
                         jax.random.uniform(key, (2, n)))
    _, _, rec = trace(scene.arrays, settings, key, o, d, guide)
    if raw:
        return rec
    data = records.training_data(rec, 1.0)
    shape = rec.valid.shape      # [K, lanes]: more lanes than paths when the batch is chunked
    radiance = np.asarray(data.irradiance * rec.pdf.reshape(-1)).reshape(shape)
    product = np.asarray(data.selection.product).reshape(shape)
    f_cos = np.asarray(rec.f_cos).mean(axis=0)
    return radiance, product, f_cos, np.asarray(rec.valid)


def expected_radiance(vertex, first):
    return LE * sum(ALBEDO ** j for j in range(first, MAX_DEPTH - 1 - vertex))


def test_bsdf_sampled_furnace_records_are_exact(tmp_path):
    # cosine sampling of a diffuse BSDF has weight a exactly: every record is deterministic
    radiance, product, f_cos, valid = _furnace_records(tmp_path, "never", guided=False, spp=8)
    for i in range(MAX_DEPTH - 1):
        assert valid[i].all()
        np.testing.assert_allclose(radiance[i], expected_radiance(i, 0), rtol=1e-4)
        np.testing.assert_allclose(product[i], radiance[i] * f_cos[i], rtol=1e-4)


@pytest.mark.parametrize("nee,guided", [("always", False), ("never", True), ("always", True)])
def test_furnace_records_are_unbiased(tmp_path, nee, guided):
    radiance, _, f_cos, valid = _furnace_records(tmp_path, nee, guided, spp=128)
    first = 1 if nee == "always" else 0
    # a guided direction below the surface (f·cos = 0) ends the path and records 0
    assert np.all(radiance[valid & (f_cos == 0)] == 0)
    for i in range(MAX_DEPTH - 1):
        values = radiance[i][valid[i] & (f_cos[i] > 0)]
        expected = expected_radiance(i, first)
        assert values.size > 0.3 * valid[0].sum()   # 0.75^i of the paths reach vertex i
        if expected == 0:
            assert np.all(values == 0)
            continue
        standard_error = values.std() / np.sqrt(values.size)
        # precise enough to see a 3 % error, and within 5 standard errors
        assert standard_error < 0.006 * expected, (i, standard_error)
        assert abs(values.mean() - expected) < 5 * standard_error, (i, values.mean(), expected)


@pytest.mark.slow
def test_compacted_wavefront_keeps_every_paths_records(tmp_path, monkeypatch):
    """With paths moved between lanes after every bounce (compaction in chunks), each path's
    vertex records and their local radiance are those of the wavefront that never moves them."""
    from jaxppg import backend

    def per_path(rec):
        data = records.training_data(rec, 1.0)
        k, n = rec.valid.shape
        valid = np.asarray(rec.valid).reshape(-1)
        key = (np.arange(k)[:, None] * n + np.asarray(rec.path)).reshape(-1)[valid]
        order = np.argsort(key)
        fields = [data.irradiance, data.weight, data.selection.product, data.position[0],
                  data.direction[2], rec.pdf.reshape(-1)]
        return key[order], [np.asarray(f)[valid][order] for f in fields]

    args = dict(nee="always", guided=True, spp=8)
    whole = _furnace_records(tmp_path, **args, raw=True)
    monkeypatch.setattr(backend, "TRACE_CHUNK", 512)          # 1536 paths: 3 chunks of lanes
    compacted = _furnace_records(tmp_path, **args, raw=True)
    assert not np.array_equal(np.asarray(compacted.path), np.asarray(whole.path))   # it moved them
    key_w, values_w = per_path(whole)
    key_c, values_c = per_path(compacted)
    np.testing.assert_array_equal(key_c, key_w)
    for a, b in zip(values_c, values_w):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=0)
