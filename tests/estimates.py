"""Statistical comparisons shared by the render tests.

Each comparison is a z-score: (estimate - expected) / (standard error from the estimator's own
sample variance), so tolerances follow the sample count instead of being tuned by hand.
"""
from typing import NamedTuple

import numpy as np

import jaxppg
from jaxppg.render.driver import render_path


def render_with_variance(scene, spp, nee="always", seed=0):
    """jaxppg render: ``(mean [H, W, 3], variance of each pixel mean [H, W, 3], stats)``."""
    result = render_path(scene, spp=spp, nee=nee, seed=seed)
    return result.image, result.variance, result.stats


def block_means(image, var_of_mean, block):
    """Means of ``block × block`` pixel tiles and the variances of those means."""
    h, w, c = image.shape
    tiles = (h // block, block, w // block, block, c)
    mean = image[: tiles[0] * block, : tiles[2] * block].reshape(tiles).mean(axis=(1, 3))
    var = var_of_mean[: tiles[0] * block, : tiles[2] * block].reshape(tiles).sum(axis=(1, 3)) / block ** 4
    return mean, var


def z_scores(a, var_a, b, var_b=0.0):
    """(a - b) / sqrt(var_a + var_b + (float32 rounding of b)²)."""
    rounding = 4 * np.finfo(np.float32).eps * np.abs(np.asarray(b, np.float64))
    sd = np.sqrt(np.asarray(var_a) + np.asarray(var_b) + rounding ** 2)
    diff = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return np.where(sd > 0, diff / np.where(sd > 0, sd, 1.0), np.where(diff == 0, 0.0, np.inf))


def bonferroni_z(num_tests, alpha=1e-4):
    """Two-sided z threshold so that all of ``num_tests`` pass with probability ≥ 1 - alpha."""
    from scipy.stats import norm
    return float(norm.isf(alpha / (2 * num_tests)))


def load(xml_text, tmp_path, name="scene.xml", **defaults):
    path = tmp_path / name
    path.write_text(xml_text)
    return jaxppg.load_scene(path, **defaults)


class Agreement(NamedTuple):
    """Outcome of `agreement`: the worst block z-score against its Bonferroni bound, and the
    worst channel's image-mean z-score against ``MEAN_Z`` (with the ratio of the image means
    and the relative standard error of their difference)."""
    ok: bool
    block_z: float
    block_bound: float
    mean_z: float
    mean_ratio: float
    se_relative: float
    worst_block: tuple

    def __str__(self):
        return (f"worst block z {self.block_z:.1f} (bound {self.block_bound:.1f}) at "
                f"{self.worst_block}, image mean ratio {self.mean_ratio:.4f} "
                f"(worst channel z {self.mean_z:.1f}, se {self.se_relative:.2%})")


MEAN_Z = 4.5


def agreement(ours, var_ours, ref, var_ref, block=8, floor=1e-3):
    """Block means (``block × block`` pixels, per channel) and the image means (per channel)
    of two renders ``[H, W, 3]`` with the variances of their pixel means.

    The z-scores use both renders' variances, channel by channel: a pixel's channels are
    correlated (a white light's samples are equal in all three), so their variances do not
    add. A block that no sample of a rare, bright path reached has a sample variance of zero
    however far its mean is from the truth, so each block's standard deviation is at least
    ``floor`` times the reference's image mean: a block that dark counts as agreeing when
    within that absolute difference. ``se_relative`` bounds the standard error of the
    difference of the image means (all channels) relative to the reference's, taking the
    channels as fully correlated.
    """
    a, va = block_means(ours, var_ours, block)
    b, vb = block_means(ref, var_ref, block)
    level = float(np.mean(ref))
    z = z_scores(a, va + (floor * level) ** 2, b, vb)
    bound = bonferroni_z(z.size)
    worst = np.unravel_index(int(np.argmax(np.abs(z))), z.shape)
    pixels = ours.shape[0] * ours.shape[1]
    se = np.sqrt(np.sum(var_ours, axis=(0, 1)) + np.sum(var_ref, axis=(0, 1))) / pixels
    channel_z = z_scores(np.mean(ours, axis=(0, 1)), se ** 2, np.mean(ref, axis=(0, 1)))
    mean_z = float(channel_z[np.argmax(np.abs(channel_z))])
    diff = float(np.mean(ours)) - level
    ratio = float(np.mean(ours)) / level if level > 0 else (1.0 if diff == 0 else np.inf)
    ok = bool(np.all(np.isfinite(ours)) and np.abs(z[worst]) < bound and abs(mean_z) < MEAN_Z)
    return Agreement(ok=ok, block_z=float(z[worst]), block_bound=bound, mean_z=mean_z,
                     mean_ratio=ratio, se_relative=float(np.mean(se)) / level if level > 0 else 0.0,
                     worst_block=tuple(int(i) for i in worst))
