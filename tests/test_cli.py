"""The command line: outputs, stats contract, and one clear message for each kind of bad input."""
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from jaxppg import RenderResult, cli, io

STATS_KEYS = {"scene", "integrator", "spp", "width", "height", "compile_seconds",
              "render_seconds", "paths_per_second", "device", "paths", "partial",
              "partial_reason", "spp_requested"}


def test_render_writes_exr_png_and_stats(tmp_path):
    out, stats = tmp_path / "box.exr", tmp_path / "stats.json"
    assert cli.main(["render", "--spp", "4", "--set", "res=16", "--out", str(out),
                     "--stats", str(stats)]) == 0
    image = io.read_exr(out)
    assert image.shape == (16, 16, 3) and np.all(np.isfinite(image)) and image.mean() > 0
    assert (tmp_path / "box.png").stat().st_size > 0
    data = json.loads(stats.read_text())
    assert STATS_KEYS <= set(data)
    assert (data["spp"], data["width"], data["height"], data["integrator"]) == (4, 16, 16, "path")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.exr", "box.png", "stats.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert all(p.stat().st_mode & 0o777 == 0o666 & ~umask for p in tmp_path.iterdir())


def test_guided_render_writes_per_iteration_stats(tmp_path):
    out, stats = tmp_path / "g.exr", tmp_path / "g.json"
    assert cli.main(["render", "--integrator", "ppg", "--preset", "paper", "--spp", "12",
                     "--set", "res=8", "--set", "sppPerPass=2", "--out", str(out), "--stats", str(stats)]) == 0
    data = json.loads(stats.read_text())
    assert STATS_KEYS <= set(data) and data["integrator"] == "ppg" and data["spp"] == 12
    iterations = data["iterations"]
    # 6 passes of 2 spp: iterations of 1 and 5 passes (1 leaves 5 ≥ 2; 2 would leave 3 < 4)
    assert [it["spp"] for it in iterations] == [2, 10]
    for it in iterations:
        assert {"spp", "seconds", "variance", "weight", "mean_bsdf_fraction", "stree_leaves", "dtree_nodes"} <= set(it)
    assert iterations[-1]["weight"] == 1.0            # paper: automatic = keep the final iteration
    assert iterations[0]["mean_bsdf_fraction"] == 1.0  # nothing learned yet: BSDF sampling only
    assert iterations[1]["mean_bsdf_fraction"] == 0.5  # paper: fixed α
    assert data["parameters"]["sppPerPass"] == 2 and data["parameters"]["spatialFilter"] == "nearest"
    assert np.all(np.isfinite(io.read_exr(out)))


def test_same_seed_same_image_other_seed_other_image(tmp_path):
    paths = [tmp_path / f"{name}.exr" for name in ("a", "b", "c")]
    for path, seed in zip(paths, ("7", "7", "8")):
        assert cli.main(["render", "--spp", "2", "--set", "res=8", "--seed", seed, "--out", str(path)]) == 0
    a, b, c = (io.read_exr(p) for p in paths)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("argv,needle", [
    (["render", "--spp", "0"], "--spp: 0"),
    (["render", "--spp", "x"], "--spp: 'x'"),
    (["render", "--time", "inf"], "--time: inf"),
    (["render", "--time", "-1"], "--time: -1"),
    (["render", "--seed", "99999999999999999999"], "--seed: 99999999999999999999"),
    (["render", "--bogus"], "--bogus"),
    (["render", "--nee", "sometimes"], "--nee"),
    (["render", "--nee", "kickstart"], "kickstart"),
    (["render", "--integrator", "ppg", "--set", "spatialFilter=gaussian"], "spatialFilter"),
    (["render", "--integrator", "ppg", "--preset", "fancy"], "--preset"),
    (["render", "--set", "res"], "NAME=VALUE"),
    (["render", "--set", "sTreeThreshold=4000"], "sTreeThreshold"),
    (["render", "--out", "image.png"], ".exr"),
    (["render", "--spp", "1", "--time", "3"], "--time"),
    (["render", "missing-scene.xml"], "missing-scene.xml"),
    (["render", "--set", "no_such_default=3"], "no_such_default"),
    (["render", "--out", "/no/such/folder/x.exr", "--spp", "1", "--set", "res=4"], "/no/such/folder"),
])
def test_bad_input_is_one_message(tmp_path, monkeypatch, capsys, argv, needle):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxppg: error:") and needle in err, err
    assert list(tmp_path.iterdir()) == []


def _no_render(monkeypatch):
    """Make `api.render` fail the test: the outputs must be refused before rendering."""
    def render(*args, **kwargs):
        raise AssertionError("rendered before the outputs were checked")
    monkeypatch.setattr(cli.api, "render", render)


@pytest.mark.parametrize("option,target,needle", [
    ("--out", "no-such-folder/x.exr", "no-such-folder does not exist"),
    ("--out", "folder.exr", "is a folder"),
    ("--stats", "no-such-folder/s.json", "no-such-folder does not exist"),
    ("--stats", "folder.exr", "is a folder"),
])
def test_output_paths_are_refused_before_the_render(tmp_path, monkeypatch, capsys, option, target, needle):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder.exr").mkdir()
    _no_render(monkeypatch)
    argv = ["render", option, target] + (["--out", "x.exr"] if option == "--stats" else [])
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxppg: error: " + option) and needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.exr"]


def test_a_failed_write_leaves_no_output(tmp_path, monkeypatch, capsys):
    """EXR, PNG and stats are written all or none: a stats write that fails removes the rest."""
    monkeypatch.chdir(tmp_path)
    stats = {"width": 4, "height": 4, "spp": 1, "render_seconds": 0.0, "paths_per_second": 0.0,
             "compile_seconds": 0.0, "device": "cpu", "paths": 16, "partial": False,
             "partial_reason": None}
    monkeypatch.setattr(cli.api, "render", lambda *a, **k: RenderResult(np.ones((4, 4, 3), np.float32), None, stats))

    def full_disk(tmp, data):
        raise OSError(28, "No space left on device", tmp)
    monkeypatch.setattr(io, "_json", full_disk)
    assert cli.main(["render", "--out", "x.exr", "--stats", "x.json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxppg: error:") and "No space left" in err, err
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli.api, "render", lambda *a, **k: RenderResult(np.ones((4, 4, 3), np.float32), None, stats))
    assert cli.main(["render", "--out", "x.exr", "--stats", "x.json"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.exr", "x.json", "x.png"]


def test_bad_scene_from_the_shell_has_no_traceback(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><shape type='teapot'/></scene>")
    run = subprocess.run([sys.executable, "-m", "jaxppg.cli", "render", str(bad)],
                         capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 2
    assert "Traceback" not in run.stderr and "bad.xml" in run.stderr and "teapot" in run.stderr


@pytest.mark.slow
def test_compiled_programs_are_kept_on_disk_between_runs(tmp_path):
    """The command line keeps its compiled programs in ~/.cache/jaxppg: the first run writes
    the path tracer's launch there, a second run finds everything it needs (writes nothing
    new) and renders the same image."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAXPPG_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR", "XDG_CACHE_HOME")}
    env["HOME"] = str(tmp_path)
    cache = tmp_path / ".cache" / "jaxppg"
    entries, images = [], []
    for run in range(2):
        out = tmp_path / f"run{run}.exr"
        subprocess.run([sys.executable, "-m", "jaxppg.cli", "render", "--spp", "2", "--set", "res=8",
                        "--out", str(out)], check=True, capture_output=True, env=env, cwd=tmp_path)
        entries.append(sorted(p.name for p in cache.iterdir()))
        images.append(io.read_exr(out))
    assert any("launch" in name for name in entries[0]), entries[0]
    assert entries[1] == entries[0]
    np.testing.assert_array_equal(images[0], images[1])


def test_non_finite_samples_are_reported_on_stderr(tmp_path, monkeypatch, capsys):
    """Samples made NaN in every 8th lane: each is set to 0, and stderr gives their count
    (1/8 of 2·7² = 98 paths, i.e. 13) and share; the image stays finite."""
    from jaxppg.render import driver
    real_trace = driver.trace

    def poisoned(*args, **kwargs):
        radiance, tally, rec = real_trace(*args, **kwargs)
        lane = jnp.arange(radiance.shape[1])
        return jnp.where(lane % 8 == 0, jnp.nan, radiance), tally, rec

    monkeypatch.setattr(driver, "trace", poisoned)
    out = tmp_path / "n.exr"
    assert cli.main(["render", "--spp", "2", "--set", "res=7", "--out", str(out),
                     "--stats", str(tmp_path / "n.json")]) == 0
    err = capsys.readouterr().err
    assert "jaxppg: warning: 13 non-finite samples (1.33e-01 of all 98) were set to 0" in err
    assert json.loads((tmp_path / "n.json").read_text())["rejected_samples"] == 13
    assert np.all(np.isfinite(io.read_exr(out)))
