"""Renders cut short keep what they rendered: tiles, per-pixel counts, a `Stop`, and real
signals to the command line."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import jaxppg
from jaxppg import io
from jaxppg.guiding import integrator, parameters
from jaxppg.render import driver, interrupt
from jaxppg.render import film as film_ops

from estimates import z_scores

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def stop_after(monkeypatch, launches, reason="SIGINT"):
    """A `Stop` that is set as the ``launches``-th launch completes (a signal at a known
    moment), and a list counting the launches waited for."""
    stop, waited, real_wait = interrupt.Stop(), [], interrupt.wait

    def wait(array, s):
        done = real_wait(array, s)
        waited.append(done)
        if len(waited) >= launches:
            stop.request(reason)
        return done

    monkeypatch.setattr(interrupt, "wait", wait)
    return stop, waited


@pytest.fixture(scope="module")
def box():
    return jaxppg.load_scene(SCENES / "cornell-box.xml", res="16")


@pytest.mark.slow
def test_tiled_render_covers_every_pixel_once_per_sample(box, monkeypatch):
    """With 100 paths per launch the 256 pixels take 3 tiles, the last one running past the
    film: every pixel still gets exactly spp samples, and the image agrees with the untiled
    one within their noise (a dropped or doubled tile would be off by its whole share)."""
    whole_film, _ = driver.path_film(box, spp=32, seed=1)
    monkeypatch.setattr(driver, "MAX_PATHS_PER_LAUNCH", 100)
    film, stats = driver.path_film(box, spp=32, seed=2)
    assert np.all(np.asarray(film.samples) == 32) and stats["spp"] == 32 and stats["paths"] == 32 * 256
    # variance of the image mean: Σ over the 768 pixel channels of (sample variance / 32) / 768²
    var = lambda f: float(np.asarray(film_ops.sample_variance(f)).sum()) / 32 / 768 ** 2
    mean = lambda f: float(np.asarray(f.mean).mean())
    assert abs(float(z_scores(mean(film), var(film), mean(whole_film), var(whole_film)))) < 4


def test_stopped_path_render_keeps_the_completed_launches(box, monkeypatch):
    """Stopped as the second launch of a 3-tile render completes: tiles 0 and 1 have one
    sample per pixel, tile 2 none, and the stats say so."""
    monkeypatch.setattr(driver, "MAX_PATHS_PER_LAUNCH", 100)
    stop, _ = stop_after(monkeypatch, 2)
    film, stats = driver.path_film(box, spp=1000, stop=stop)
    samples = np.asarray(film.samples)
    assert np.all(samples[:200] == 1) and np.all(samples[200:] == 0)
    assert stats["partial"] and stats["partial_reason"] == "SIGINT" and stats["spp"] == 0
    assert stats["paths"] == 200 and stats["spp_requested"] == 1000
    mean = np.asarray(film.mean)
    assert np.all(np.isfinite(mean)) and mean[:, :200].mean() > 0


def test_stop_before_the_first_launch_is_nothing_rendered(box):
    stop = interrupt.Stop()
    stop.request("SIGTERM")
    with pytest.raises(interrupt.NothingRendered, match="SIGTERM"):
        driver.render_path(box, spp=4, stop=stop)


@pytest.mark.slow
def test_stopped_guided_render_combines_the_running_iteration(box, monkeypatch):
    """Stopped halfway through the launches of a 64-spp render: the stats list the running
    iteration with the samples it took, the weights sum to one, and the image is finite and
    as bright as the full render's within a wide margin (a running iteration combined with
    its unrendered pixels as zeros, or a lost iteration, would darken it)."""
    params = parameters.resolve("improved", {}, {"sppPerPass": 1})
    _, waited = stop_after(monkeypatch, 10 ** 9)
    full = integrator.render_ppg(box, params, spp=64, seed=3)
    stop, _ = stop_after(monkeypatch, len(waited) // 2)
    cut = integrator.render_ppg(box, params, spp=64, seed=3, stop=stop)
    stats = cut.stats
    assert stats["partial"] and stats["partial_reason"] == "SIGINT"
    assert 0 < stats["spp"] < 64 and stats["spp"] == sum(it["spp"] for it in stats["iterations"])
    assert abs(sum(it["weight"] for it in stats["iterations"]) - 1) < 1e-5
    assert len(stats["iterations"]) <= len(full.stats["iterations"])
    assert np.all(np.isfinite(cut.image)) and abs(cut.image.mean() / full.image.mean() - 1) < 0.3


def _cli(tmp_path, *args):
    """The command line in a subprocess rendering into ``tmp_path`` (its own compile cache)."""
    env = dict(os.environ, JAXPPG_CACHE_DIR=str(tmp_path / "cache"))
    argv = [sys.executable, "-m", "jaxppg.cli", "render", "--out", str(tmp_path / "out" / "r.exr"),
            "--stats", str(tmp_path / "out" / "r.json"), *args]
    (tmp_path / "out").mkdir(exist_ok=True)
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _compile_seconds(tmp_path, *args):
    """Run the command once to completion and read how long it compiled."""
    proc = _cli(tmp_path, *args)
    assert proc.wait(timeout=900) == 0, proc.stderr.read()
    return json.loads((tmp_path / "out" / "r.json").read_text())["compile_seconds"]


@pytest.mark.slow
def test_signals_write_the_partial_render(tmp_path):
    """A real SIGINT, then a real SIGTERM, to a 4096-spp ppg render (~40 s of rendering here)
    a few seconds into its rendering: each process ends within seconds, exits 130 / 143, and
    leaves a valid image and stats that say partial. Two short runs first fill the compile
    cache and measure compiling from it, so the signal comes while the render renders."""
    args = ("--integrator", "ppg", "--set", "res=64")
    # 128 spp: the same passes per call as 4096 (32 learning, 64 final), so the same programs
    _compile_seconds(tmp_path, *args, "--spp", "128")
    cached = _compile_seconds(tmp_path, *args, "--spp", "128")
    for signum, status in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
        for name in os.listdir(tmp_path / "out"):
            os.unlink(tmp_path / "out" / name)
        proc = _cli(tmp_path, *args, "--spp", "4096")
        time.sleep(3 + 2 * cached)
        proc.send_signal(signum)
        sent = time.perf_counter()
        assert proc.wait(timeout=60) == status, proc.stderr.read()
        latency = time.perf_counter() - sent
        assert "Traceback" not in proc.stderr.read()
        stats = json.loads((tmp_path / "out" / "r.json").read_text())
        assert stats["partial"] and stats["partial_reason"] == signal.Signals(signum).name
        assert 0 < stats["spp"] < 4096 and stats["spp_requested"] == 4096
        image = io.read_exr(tmp_path / "out" / "r.exr")
        assert image.shape == (64, 64, 3) and np.all(np.isfinite(image)) and image.mean() > 0
        assert sorted(os.listdir(tmp_path / "out")) == ["r.exr", "r.json", "r.png"]
        print(f"{signal.Signals(signum).name}: files written and the process ended {latency:.2f} s "
              f"after the signal, at {stats['spp']} spp")
        assert latency < 5


def test_signal_during_compilation_exits_at_once(tmp_path):
    """SIGINT while the program compiles (a fresh cache: compiling takes many seconds): exit
    130 within a second or two, nothing written, no traceback."""
    proc = _cli(tmp_path, "--integrator", "ppg", "--set", "res=16", "--spp", "64")
    time.sleep(8)        # imports done, scene loaded, compiling
    proc.send_signal(signal.SIGINT)
    sent = time.perf_counter()
    assert proc.wait(timeout=60) == 130
    assert time.perf_counter() - sent < 3
    stderr = proc.stderr.read()
    assert "nothing was written" in stderr and "Traceback" not in stderr
    assert not os.listdir(tmp_path / "out")
