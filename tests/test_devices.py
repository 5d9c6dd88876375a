"""Rendering on several devices and processes (`jaxppg.render.devices`, `jaxppg.distributed`).

The renders run in subprocesses whose ``XLA_FLAGS`` force several host devices (the rest of
the suite keeps one); each writes its results to an ``.npz`` that the test compares.
"""
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from estimates import agreement

ROOT = Path(__file__).resolve().parent.parent

# a lit floor seen from above: the smallest scene worth rendering (compiles fastest)
TINY = """<scene version="3.0.0">
  <default name="res" value="16"/>
  <integrator type="path"><integer name="max_depth" value="3"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="60"/>
    <transform name="to_world"><lookat origin="0, 1, 3" target="0, 0, 0" up="0, 1, 0"/></transform>
    <sampler type="independent"><integer name="sample_count" value="4"/></sampler>
    <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/>
      <rfilter type="box"/></film>
  </sensor>
  <shape type="rectangle">
    <transform name="to_world"><rotate x="1" angle="-90"/><scale value="2"/></transform>
    <bsdf type="diffuse"><rgb name="reflectance" value="0.6, 0.5, 0.4"/></bsdf>
  </shape>
  <shape type="rectangle">
    <transform name="to_world"><rotate x="1" angle="90"/><scale value="0.5"/><translate y="1.5"/></transform>
    <emitter type="area"><rgb name="radiance" value="5, 5, 5"/></emitter>
  </shape>
</scene>
"""


def _environment(devices):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
               JAXPPG_CACHE_DIR="", PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    return env


def _script(tmp_path, body, name="job.py"):
    path = tmp_path / name
    path.write_text("import sys\nimport numpy as np\nimport jaxppg\n"
                    "from jaxppg.render import driver\n" + textwrap.dedent(body))
    return path


def run_forced(tmp_path, body, devices=4, timeout=600):
    """Run ``body`` (Python; ``SCENE`` is the tiny scene's path, ``OUT`` an .npz to write)
    with ``devices`` forced host devices; the arrays it saved."""
    scene = tmp_path / "tiny.xml"
    scene.write_text(TINY)
    out = tmp_path / "out.npz"
    script = _script(tmp_path, f"SCENE, OUT = {str(scene)!r}, {str(out)!r}\n" + textwrap.dedent(body))
    done = subprocess.run([sys.executable, str(script)], env=_environment(devices), cwd=tmp_path,
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-4000:]
    return dict(np.load(out))


@pytest.mark.slow
@pytest.mark.parametrize("res, accel, method", [(16, "bvh", "brute"), (15, "bvh", "brute"),
                                               (16, "embree", "embree")])
def test_path_on_four_devices_traces_the_paths_of_one(tmp_path, res, accel, method):
    """The same launches, four at a time: every pixel gets the same samples, the same rays
    are traced, and the image and its variance agree to float summation order. 2 spp per
    launch: the 12 spp are 6 launches, one step of four and two launches cut into pieces
    (at 15 × 15, whose 225 pixels 4 does not divide, a second step of whole launches that
    leaves 2 devices idle); with Embree's host callbacks on every device too."""
    r = run_forced(tmp_path, f"""
        driver.MAX_PATHS_PER_LAUNCH = {res} * {res} * 2
        scene = jaxppg.load_scene(SCENE, res="{res}", accel="{accel}")
        f1, s1 = driver.path_film(scene, spp=12, seed=7, devices=1)
        f4, s4 = driver.path_film(scene, spp=12, seed=7, devices=4)
        np.savez(OUT, one=np.asarray(f1.mean), four=np.asarray(f4.mean), m2_one=np.asarray(f1.m2), m2_four=np.asarray(f4.m2),
                 n_one=np.asarray(f1.samples), n_four=np.asarray(f4.samples),
                 rays=[s1["rays"], s4["rays"]], devices=[s1["devices"], s4["devices"]],
                 paths=[s1["paths"], s4["paths"]], accel=[s1["accel"], s4["accel"]])
    """)
    assert list(r["devices"]) == [1, 4] and list(r["accel"]) == [method] * 2
    assert (r["n_one"] == 12).all() and (r["n_four"] == 12).all()
    assert r["paths"][0] == r["paths"][1] == 12 * res * res
    assert r["rays"][0] == r["rays"][1]            # the very same paths
    scale = r["one"].max()
    assert scale > 0
    np.testing.assert_allclose(r["four"], r["one"], rtol=1e-5, atol=1e-6 * scale)
    np.testing.assert_allclose(r["m2_four"], r["m2_one"], rtol=1e-4, atol=1e-5 * r["m2_one"].max())


@pytest.mark.parametrize("tile", [0, 2])
def test_the_pieces_of_a_launch_are_its_paths(tile):
    """Cut into 4 pieces, a launch's lanes are the same (pixel, path id) pairs as the whole
    launch's, each once, and each piece's pixels are the block it writes."""
    from jaxppg.render import tiles as tile_ops
    tiles = tile_ops.Tiles(pixels=1000, size=96)
    whole = tile_ops.launch_lanes(tiles, tile, 3)
    pairs = {(int(p), i) for i, p in enumerate(np.asarray(whole.pixel))}
    assert whole.ids is None and len(pairs) == 3 * 96
    cut = set()
    for piece in range(4):
        lanes = tile_ops.launch_lanes(tiles, tile, 3, pieces=4, piece=piece)
        pixel, ids = np.asarray(lanes.pixel), np.asarray(lanes.ids)
        first = int(lanes.first_pixel)
        assert lanes.block == 24 and set(pixel) == set(range(first, first + 24))
        cut |= set(zip(pixel.tolist(), ids.tolist()))
    assert cut == pairs
    assert tile_ops.pieces_for(tiles, 4) == 4 and tile_ops.pieces_for(tiles, 5) == 1


def test_launch_steps_cut_only_the_launches_left_over():
    from jaxppg.render.driver import launch_steps
    assert list(launch_steps(6, 4, 4)) == [(0, False), (4, True), (5, True)]
    assert list(launch_steps(6, 4, 1)) == [(0, False), (4, False)]
    assert list(launch_steps(1, 4, 4)) == [(0, True)]
    assert list(launch_steps(3, 1, 1)) == [(0, False), (1, False), (2, False)]


def test_a_single_launch_is_shared_by_the_devices(tmp_path):
    """An image whose budget is one launch (16 × 16, 4 spp): on 4 devices each traces a
    quarter of its pixels, and the image is the one-device image."""
    r = run_forced(tmp_path, """
        import jax
        from jaxppg.render import interrupt, tiles as tile_ops
        scene = jaxppg.load_scene(SCENE)
        tiles = tile_ops.tiles_for(256, 4, driver.MAX_PATHS_PER_LAUNCH)
        launcher = driver._Launcher(scene, driver.path_settings(scene, "always"), 4, tiles,
                                    driver.mesh_ops.mesh(4), jax.random.key(5), 1)
        launcher.compile(interrupt.Stop())
        film, _ = launcher(launcher.film, 0, 1, tiles, True)
        one = driver.render_path(scene, spp=4, seed=5, devices=1)
        four = driver.render_path(scene, spp=4, seed=5, devices=4)
        np.savez(OUT, one=one.image, four=four.image, rays=[one.stats["rays"], four.stats["rays"]],
                 device_samples=np.asarray(film.samples))
    """)
    quarters = np.repeat(np.eye(4, dtype=int), 64, axis=1) * 4      # device d: pixels 64d … 64d + 63
    np.testing.assert_array_equal(r["device_samples"], quarters)
    assert r["rays"][0] == r["rays"][1]
    np.testing.assert_allclose(r["four"], r["one"], rtol=1e-5, atol=1e-6 * r["one"].max())


def test_devices_reach_the_renderer_and_bad_counts_are_refused(monkeypatch):
    import jaxppg
    from jaxppg import api
    from jaxppg.errors import JaxppgError
    scene = jaxppg.load_scene(ROOT / "scenes" / "cornell-box.xml", res=8)
    seen = {}
    monkeypatch.setattr(api, "render_path",
                        lambda *a, **k: (seen.update(k), jaxppg.RenderResult(None, None, {"rejected_samples": 0}))[1])
    jaxppg.render(scene, spp=1, integrator="path", devices=1)
    assert seen["devices"] == 1
    for bad in (0, 2, 1.5, True, "1"):     # this process has one device
        with pytest.raises(JaxppgError, match="devices="):
            jaxppg.render(scene, spp=1, integrator="path", devices=bad)


@pytest.mark.slow
def test_records_of_all_devices_train_as_one_batch(tmp_path):
    """`_train_on_devices` on 4 devices' records (both reductions) gives the tree that
    `_train` gives on one device for all of them in device order: the same statistical
    weight per leaf, the same D-tree energies, the same α (trained in the same order)."""
    r = run_forced(tmp_path, """
        import jax, jax.numpy as jnp
        from functools import partial
        from jaxppg.guiding import integrator, parameters, refine, sdtree
        from jaxppg.guiding.alpha import SelectionSamples
        from jaxppg.guiding.records import Training
        from jaxppg.render import devices as mesh_ops

        params = parameters.resolve("paper", {}, {"bsdfSamplingFractionLoss": "kl"})
        config = sdtree.SDTreeConfig(spatial_capacity=63, dir_capacity=1 << 12)
        lo, hi = np.zeros(3, np.float32), np.ones(3, np.float32)

        def records(key, n):
            k = jax.random.split(key, 6)
            x = jax.random.uniform(k[0], (3, n))
            w = jax.random.normal(k[1], (3, n))
            w = w / jnp.linalg.norm(w, axis=0)
            value = jax.random.exponential(k[2], (n,))
            pdf = 0.1 + jax.random.uniform(k[3], (2, n))
            sel = SelectionSamples(leaf=jnp.zeros(n, jnp.int32), weight=jnp.ones(n), product=value,
                                   sample_pdf=0.5 * (pdf[0] + pdf[1]), p_bsdf=pdf[0], p_guide=pdf[1])
            return Training(position=x, direction=w, irradiance=value, weight=jnp.ones(n), selection=sel)

        # a tree with a few spatial leaves: record, build, refine with a low threshold
        tree = refine.refine(sdtree.new(lo, hi, config), 0, 1, 100.0, 0.01)[0]
        seed = records(jax.random.key(0), 1024)
        tree = refine.build(integrator._splat(tree, seed, jax.random.key(1), params)[0])
        tree = refine.refine(tree, 1, 1, 100.0, 0.01)[0]
        with_leaves = lambda t, d: d._replace(selection=d.selection._replace(
            leaf=sdtree.leaf_index(t, d.position)[0]))
        parts = [with_leaves(tree, records(jax.random.key(10 + d), 256)) for d in range(4)]
        batch = jax.tree.map(lambda *a: jnp.concatenate(a, axis=-1), *parts)
        built = jnp.bool_(True)
        one = integrator._train(tree, batch, jax.random.key(2), built, params)[0]
        mesh = mesh_ops.mesh(4)
        stacked = jax.tree.map(lambda *a: jnp.stack(a), *parts)
        out = {}
        for reduction in integrator.REDUCTIONS:
            def step(tree, data, key_data):
                return integrator._train_on_devices(tree, mesh_ops.local(data), jax.random.wrap_key_data(key_data),
                                                    built, params, reduction)
            fn = jax.jit(mesh_ops.on_mesh(mesh, step, (mesh_ops.SHARED, mesh_ops.SPLIT, mesh_ops.SHARED),
                                          (mesh_ops.SHARED, mesh_ops.SHARED)))
            many = fn(tree, stacked, jax.random.key_data(jax.random.key(2)))[0]
            out[reduction] = many
        leaf = np.asarray(sdtree.is_leaf(tree))
        save = dict(leaves=leaf.sum(), weight_one=np.asarray(one.build_weight)[leaf],
                    sums_one=np.asarray(one.building.sums), theta_one=np.asarray(one.payload.theta)[leaf],
                    recorded=float(jnp.sum(batch.weight)))
        for name, t in out.items():
            save.update({f"weight_{name}": np.asarray(t.build_weight)[leaf],
                         f"sums_{name}": np.asarray(t.building.sums),
                         f"theta_{name}": np.asarray(t.payload.theta)[leaf]})
        np.savez(OUT, **save)
    """)
    assert r["leaves"] > 1
    assert r["weight_one"].sum() == r["recorded"] == 1024
    assert np.abs(r["theta_one"]).max() > 0                # α learned something
    for name in ("sum", "gather"):
        np.testing.assert_array_equal(r[f"weight_{name}"], r["weight_one"])
        np.testing.assert_allclose(r[f"sums_{name}"], r["sums_one"], rtol=1e-5, atol=1e-6 * r["sums_one"].max())
        np.testing.assert_allclose(r[f"theta_{name}"], r["theta_one"], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_guided_render_on_four_devices(tmp_path):
    """ppg on 4 devices against 1 (same seed): the first iteration (one pass, cut into four
    pieces that trace the one-device pass's paths) records the same statistical weight and
    learns the same tree size; the final images agree within the block-mean test."""
    r = run_forced(tmp_path, """
        from jaxppg.guiding import integrator, parameters
        scene = jaxppg.load_scene(SCENE)
        params = parameters.resolve("improved", {}, {"sppPerPass": "2"})
        out = {}
        for n in (1, 4):
            g = integrator.render_ppg(scene, params, spp=32, seed=3, devices=n)
            first = g.stats["iterations"][0]
            out.update({f"image{n}": g.image, f"var{n}": g.variance, f"devices{n}": g.stats["devices"],
                        f"first{n}": [first["recorded_weight"], first["stree_leaves"], first["dtree_nodes"]],
                        f"iterations{n}": len(g.stats["iterations"])})
        np.savez(OUT, **out)
    """, timeout=1500)
    assert r["devices1"] == 1 and r["devices4"] == 4 and r["iterations1"] == r["iterations4"] >= 3
    assert r["first1"][0] > 0
    np.testing.assert_array_equal(r["first4"], r["first1"])
    result = agreement(r["image4"], r["var4"], r["image1"], r["var1"], block=4)
    assert result.ok, str(result)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_processes(tmp_path, body, processes=2, devices=2, timeout=30):
    """``processes`` processes running ``body`` together (coordinator on 127.0.0.1), each
    with ``devices`` forced host devices; ``PROCESS`` is its id."""
    port = _free_port()
    scene = tmp_path / "tiny.xml"
    scene.write_text(TINY)
    script = _script(tmp_path, textwrap.dedent(f"""
        from jaxppg import distributed
        PROCESS, SCENE, OUT = int(sys.argv[1]), {str(scene)!r}, {str(tmp_path)!r} + f"/out{{sys.argv[1]}}.npz"
        distributed.initialize("127.0.0.1:{port}", {processes}, PROCESS, timeout={timeout})
    """) + textwrap.dedent(body), name="process.py")
    return [subprocess.Popen([sys.executable, str(script), str(i)], env=_environment(devices), cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(processes)]


def _finish(procs, seconds):
    """Each process's ``(return code, stderr)``, all of them ended within ``seconds``."""
    deadline = time.monotonic() + seconds
    results = []
    try:
        for p in procs:
            _, err = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            results.append((p.returncode, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return results


@pytest.mark.slow
def test_two_processes_render_the_image_of_one(tmp_path):
    """Two processes of two devices each: the same launches as one device of one process,
    so the image agrees to float summation order; only process 0 writes."""
    procs = _start_processes(tmp_path, """
        driver.MAX_PATHS_PER_LAUNCH = 16 * 16 * 2
        scene = jaxppg.load_scene(SCENE)
        r = driver.render_path(scene, spp=12, seed=7)
        if distributed.is_writer():
            np.savez(OUT, image=r.image, devices=r.stats["devices"], processes=r.stats["processes"],
                     rays=r.stats["rays"])
    """)
    results = _finish(procs, 600)
    for code, err in results:
        assert code == 0, err[-4000:]
    assert not (tmp_path / "out1.npz").exists()
    many = dict(np.load(tmp_path / "out0.npz"))
    one = run_forced(tmp_path, """
        driver.MAX_PATHS_PER_LAUNCH = 16 * 16 * 2
        r = driver.render_path(jaxppg.load_scene(SCENE), spp=12, seed=7, devices=1)
        np.savez(OUT, image=r.image, rays=r.stats["rays"])
    """, devices=1)
    assert many["devices"] == 4 and many["processes"] == 2 and many["rays"] == one["rays"]
    np.testing.assert_allclose(many["image"], one["image"], rtol=1e-5, atol=1e-6 * one["image"].max())


@pytest.mark.slow
def test_processes_stop_together(tmp_path):
    """A stop requested in process 1 after its first launch ends both processes after the
    same launches, and process 0's stats say why; a time budget ends both after the same
    launches too, as a complete render."""
    procs = _start_processes(tmp_path, """
        from jaxppg.render import interrupt

        class StopInProcessOne:
            def __init__(self, stop):
                self.stop = stop

            def update(self, done_spp):
                if PROCESS == 1:
                    self.stop.request("test stop")

            def close(self):
                pass

        driver.MAX_PATHS_PER_LAUNCH = 16 * 16 * 2
        scene = jaxppg.load_scene(SCENE)
        stop = interrupt.Stop()
        stopped = driver.render_path(scene, spp=64, seed=1, stop=stop, progress=StopInProcessOne(stop)).stats
        budget = driver.render_path(scene, seconds=3.0, seed=1).stats
        np.savez(OUT, reason=str(stopped["partial_reason"]), spp=stopped["spp"], budget_spp=budget["spp"],
                 budget_partial=budget["partial"])
    """, devices=1)
    for code, err in _finish(procs, 600):
        assert code == 0, err[-4000:]
    zero, one = (dict(np.load(tmp_path / f"out{i}.npz")) for i in (0, 1))
    assert str(zero["reason"]) == "stopped in another process" and str(one["reason"]) == "test stop"
    assert 2 <= zero["spp"] == one["spp"] < 64
    assert zero["budget_spp"] == one["budget_spp"] > 0
    assert not zero["budget_partial"] and not one["budget_partial"]


def test_an_unreachable_coordinator_is_one_clear_error(tmp_path):
    """Process 1 of 2, its coordinator's port closed: one line naming the address, within
    the timeout (JAX's client alone would abort the process with a stack trace)."""
    script = _script(tmp_path, f"""
        from jaxppg import distributed
        from jaxppg.errors import JaxppgError
        try:
            distributed.initialize("127.0.0.1:{_free_port()}", 2, 1, timeout=3)
        except JaxppgError as e:
            print(e)
            sys.exit(2)
    """)
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, str(script)], env=_environment(1), cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr[-3000:]
    assert "not reachable within 3 s" in done.stdout and "127.0.0.1:" in done.stdout
    assert time.monotonic() - t0 < 60


@pytest.mark.slow
def test_a_process_that_dies_ends_the_others(tmp_path):
    """Process 1 dies before rendering: process 0 ends with JAX's error naming the task that
    stopped sending heartbeats, within the heartbeat timeout (no hang)."""
    procs = _start_processes(tmp_path, """
        import os
        if PROCESS == 1:
            os._exit(3)
        driver.render_path(jaxppg.load_scene(SCENE), spp=4, seed=0)
    """, devices=1, timeout=10)
    t0 = time.monotonic()
    (code0, err0), (code1, _) = _finish(procs, 300)
    assert code1 == 3
    assert code0 != 0 and "unhealthy" in err0, err0[-3000:]
    assert time.monotonic() - t0 < 240
