"""Per-pixel accumulation of path samples: sums, sums of squares and sample counts (box
pixel filter).

With n samples x_j in a pixel, the pixel estimate is Σx_j / n and the per-sample variance is
(Σx_j² - (Σx_j)² / n) / (n - 1); the guided integrator combines iterations with it. Counts
are kept per pixel, so a render cut short part-way through the tiles of a pass
(`jaxppg.render.tiles`) is still an unbiased image. Non-finite samples are replaced by 0 and
counted, so no NaN or Inf reaches an image.
"""
from typing import NamedTuple

import jax.numpy as jnp

from .. import vecmath


class Film(NamedTuple):
    sum: jnp.ndarray        # [3, P] Σ x per pixel and channel
    sum_sq: jnp.ndarray     # [3, P] Σ x² per pixel and channel
    samples: jnp.ndarray    # [P] samples per pixel so far (int32)
    rejected: jnp.ndarray   # [] non-finite samples replaced by 0 (int32)


BYTES_PER_PIXEL = 3 * 4 + 3 * 4 + 4


def empty_film(num_pixels: int) -> Film:
    zeros = jnp.zeros((3, num_pixels), jnp.float32)
    return Film(sum=zeros, sum_sq=zeros, samples=jnp.zeros(num_pixels, jnp.int32),
                rejected=jnp.asarray(0, jnp.int32))


def accumulate(film: Film, values, count=None, first_pixel=0, block=None) -> Film:
    """Add ``values[3, m·B]``: m samples for each of the B pixels first_pixel … first_pixel+B−1
    (sample i belongs to pixel first_pixel + i mod B; B = ``block``, by default the whole
    film). Pixels past the film's end are dropped. With ``count`` (≤ m, may be traced) only
    the first ``count`` samples per pixel were traced; the rest must be 0 and are not counted."""
    num_pixels = film.sum.shape[1]
    block = num_pixels if block is None else block
    finite = jnp.isfinite(vecmath.max3(values)) & jnp.isfinite(vecmath.mean3(values))
    values = jnp.where(finite, values, 0.0).reshape(3, -1, block)
    count = values.shape[1] if count is None else count
    total, total_sq = values.sum(axis=1), (values * values).sum(axis=1)
    if block == num_pixels:
        inside = jnp.ones(block, bool)
        add = lambda a, x: a + x
    else:
        pixel = first_pixel + jnp.arange(block, dtype=jnp.int32)
        inside = pixel < num_pixels
        add = lambda a, x: a.at[..., pixel].add(x, mode="drop")
    rejected = jnp.sum(~finite.reshape(-1, block) & inside, dtype=jnp.int32)
    return Film(sum=add(film.sum, total), sum_sq=add(film.sum_sq, total_sq),
                samples=add(film.samples, jnp.full(block, count, jnp.int32)),
                rejected=film.rejected + rejected)


def mean(film: Film):
    """Pixel estimates ``[3, P]``."""
    return film.sum / jnp.maximum(film.samples, 1)


def sample_variance(film: Film):
    """Unbiased per-sample variance ``[3, P]`` of each pixel's samples (0 with < 2 samples)."""
    n = film.samples.astype(jnp.float32)
    var = (film.sum_sq - film.sum * film.sum / jnp.maximum(n, 1.0)) / jnp.maximum(n - 1.0, 1.0)
    return jnp.where(n > 1, jnp.maximum(var, 0.0), 0.0)


def to_image(pixels, width: int, height: int):
    """``[3, P]`` → ``[H, W, 3]``."""
    return pixels.reshape(3, height, width).transpose(1, 2, 0)
