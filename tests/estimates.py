"""Statistical comparisons shared by the render tests.

Each comparison is a z-score: (estimate - expected) / (standard error from the estimator's own
sample variance), so tolerances follow the sample count instead of being tuned by hand.
"""
import numpy as np

import jaxppg
from jaxppg.render import film as film_ops
from jaxppg.render.driver import render_path


def render_with_variance(scene, spp, nee="always", seed=0):
    """jaxppg render: ``(mean [H, W, 3], variance of each pixel mean [H, W, 3], stats)``."""
    image, stats, film = render_path(scene, spp=spp, nee=nee, seed=seed)
    var = np.asarray(film_ops.to_image(film_ops.sample_variance(film), scene.width, scene.height))
    return image, var / spp, stats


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
