"""Memory: a render that cannot fit is refused before it starts; a huge image renders in
tiles within the stated bound; a long guided render does not grow."""
import json
import subprocess
import sys
import time

import numpy as np
import pytest

import jaxppg
from jaxppg import io
from jaxppg.render import memory

from estimates import bonferroni_z, render_with_variance, z_scores

# The peak a path render may reach beyond `memory.path_bytes`: the Python process, JAX and
# the scene (measured ~0.6 GB on the CPU), with a margin.
BASELINE_BYTES = 1 << 30


def test_cli_refuses_a_huge_film_before_rendering(tmp_path):
    """40000² pixels (1.6·10⁹, within int32 pixel indices) need ~100 GiB: one line naming the
    resolution, exit 2, nothing written."""
    proc = subprocess.run([sys.executable, "-m", "jaxppg.cli", "render", "--set", "res=40000",
                           "--spp", "1", "--out", str(tmp_path / "x.exr")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "40000x40000 pixels" in proc.stderr and "GiB" in proc.stderr
    assert not list(tmp_path.iterdir())


def _rss_bytes(pid):
    with open(f"/proc/{pid}/status") as f:
        fields = dict(line.split(":", 1) for line in f)
    return int(fields["VmRSS"].split()[0]) * 1024, int(fields["VmHWM"].split()[0]) * 1024


def _watch(argv, interval=0.5):
    """Run ``argv``; returns its exit status, stderr and (seconds, RSS, peak RSS) samples."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0, samples = time.perf_counter(), []
    while proc.poll() is None:
        try:
            samples.append((time.perf_counter() - t0, *_rss_bytes(proc.pid)))
        except (OSError, KeyError):
            pass
        time.sleep(interval)
    return proc.returncode, proc.stderr.read(), np.asarray(samples)


@pytest.mark.slow
def test_an_8k_image_renders_within_the_memory_bound(tmp_path):
    """8192² pixels at 1 spp (256 tiles of 2^18 paths): the image is complete and finite and
    the process's peak RSS stays within `memory.path_bytes` plus the baseline (a launch of
    every pixel at once, or the preview tonemapped in float64 at once, would exceed it)."""
    out = tmp_path / "big.exr"
    status, stderr, samples = _watch([sys.executable, "-m", "jaxppg.cli", "render", "--set", "res=8192",
                                      "--spp", "1", "--out", str(out), "--stats", str(tmp_path / "s.json")])
    assert status == 0, stderr
    peak = samples[:, 2].max()
    bound = memory.path_bytes(8192 ** 2, 1 << 18) + BASELINE_BYTES
    print(f"8192² at 1 spp: peak RSS {peak / 2**30:.2f} GiB, bound {bound / 2**30:.2f} GiB")
    assert peak < bound
    stats = json.loads((tmp_path / "s.json").read_text())
    assert stats["spp"] == 1 and stats["paths"] == 8192 ** 2 and not stats["partial"]
    image = io.read_exr(out).astype(np.float64)
    assert image.shape == (8192, 8192, 3) and np.all(np.isfinite(image))
    # Every tile was traced once: 512² blocks of the image (262144 samples each, spread
    # uniformly over the block) agree with a 16² render of the scene. A tile is 32 rows, so
    # a lost or doubled one shifts its block row by 1/16, many standard errors.
    blocks = image.reshape(16, 512, 16, 512, 3)
    mean, var = blocks.mean(axis=(1, 3)), blocks.var(axis=(1, 3), ddof=1) / 512 ** 2
    reference, reference_var, _ = render_with_variance(jaxppg.load_scene(None, res="16"), spp=1024, seed=5)
    z = z_scores(mean, var, reference, reference_var)
    assert np.max(np.abs(z)) < bonferroni_z(z.size), np.max(np.abs(z))


@pytest.mark.slow
def test_a_long_guided_render_does_not_grow(tmp_path):
    """A 150 s `ppg` render (about ten iterations): over its second half the RSS grows by
    less than 64 MB (the SD-tree has fixed capacities and four iterations' estimates are
    kept; a leak of one image or tree per iteration would grow it step by step)."""
    status, stderr, samples = _watch([sys.executable, "-m", "jaxppg.cli", "render", "--integrator", "ppg",
                                      "--set", "res=32", "--time", "150", "--out", str(tmp_path / "g.exr")],
                                     interval=1.0)
    assert status == 0, stderr
    t, rss = samples[:, 0], samples[:, 1]
    late = t > t[-1] / 2
    growth = rss[late].max() - rss[late][:5].mean()
    print(f"RSS over the second half: {rss[late].min() / 2**20:.0f}–{rss[late].max() / 2**20:.0f} MiB, "
          f"growth {growth / 2**20:.1f} MiB")
    assert growth < 64 << 20
