"""Per-pixel accumulation of path samples: running means, sums of squared deviations and
sample counts (each sample belongs to one pixel: `camera.generate_rays` samples the pixel
filter).

A pixel keeps its n samples' mean x̄ and M2 = Σ(x_j − x̄)²; its per-sample variance is
M2 / (n − 1), which the guided integrator combines iterations with. A launch's m samples of
a pixel are reduced to their own mean and M2 (two passes over the batch), then merged into
the pixel's (Chan, Golub & LeVeque 1979):

    n = n_a + n_b,  δ = x̄_b − x̄_a,  x̄ = x̄_a + δ n_b / n,  M2 = M2_a + M2_b + δ² n_a n_b / n.

Unlike Σx² − (Σx)² / n, this keeps the variance of a pixel whose samples barely vary (a
directly seen light) in float32. Counts are kept per pixel, so a render cut short part-way
through the tiles of a pass (`jaxppg.render.tiles`) is still an unbiased image. Non-finite
samples are replaced by 0 and counted, so no NaN or Inf reaches an image.
"""
from typing import NamedTuple

import jax.numpy as jnp

from .. import vecmath


class Film(NamedTuple):
    mean: jnp.ndarray       # [3, P] mean of the samples per pixel and channel
    m2: jnp.ndarray         # [3, P] Σ (x − mean)² per pixel and channel
    samples: jnp.ndarray    # [P] samples per pixel so far (int32)
    rejected: jnp.ndarray   # [] non-finite samples replaced by 0 (int32)


BYTES_PER_PIXEL = 3 * 4 + 3 * 4 + 4


def empty_film(num_pixels: int) -> Film:
    zeros = jnp.zeros((3, num_pixels), jnp.float32)
    return Film(mean=zeros, m2=zeros, samples=jnp.zeros(num_pixels, jnp.int32),
                rejected=jnp.asarray(0, jnp.int32))


def accumulate(film: Film, values, count=None, first_pixel=0, block=None) -> Film:
    """Add ``values[3, m·B]``: m samples for each of the B pixels first_pixel … first_pixel+B−1
    (sample i belongs to pixel first_pixel + i mod B; B = ``block``, by default the whole
    film). Pixels past the film's end are dropped. With ``count`` (≤ m, may be traced) only
    the first ``count`` samples per pixel were traced; the rest are not counted."""
    num_pixels = film.mean.shape[1]
    block = num_pixels if block is None else block
    finite = jnp.isfinite(vecmath.max3(values)) & jnp.isfinite(vecmath.mean3(values))
    values = jnp.where(finite, values, 0.0).reshape(3, -1, block)
    m = values.shape[1]
    count = m if count is None else count
    traced = (jnp.arange(m) < count)[:, None]                      # [m, 1]
    n_b = jnp.asarray(count, jnp.float32)
    mean_b = jnp.sum(jnp.where(traced, values, 0.0), axis=1) / jnp.maximum(n_b, 1.0)
    m2_b = jnp.sum(jnp.where(traced, (values - mean_b[:, None]) ** 2, 0.0), axis=1)
    if block == num_pixels:
        inside = jnp.ones(block, bool)
        read = lambda a: a
        write = lambda a, x: x
    else:
        pixel = first_pixel + jnp.arange(block, dtype=jnp.int32)
        inside = pixel < num_pixels
        read = lambda a: jnp.take(a, pixel, axis=-1, mode="clip")
        write = lambda a, x: a.at[..., pixel].set(x, mode="drop")
    n_a = read(film.samples).astype(jnp.float32)
    n = n_a + n_b
    delta = mean_b - read(film.mean)
    share = n_b / jnp.maximum(n, 1.0)
    mean = read(film.mean) + delta * share
    m2 = read(film.m2) + m2_b + delta * delta * n_a * share
    rejected = jnp.sum(~finite.reshape(-1, block) & traced & inside, dtype=jnp.int32)
    return Film(mean=write(film.mean, mean), m2=write(film.m2, m2),
                samples=write(film.samples, read(film.samples) + count),
                rejected=film.rejected + rejected)


def mean(film: Film):
    """Pixel estimates ``[3, P]``."""
    return film.mean


def sample_variance(film: Film):
    """Unbiased per-sample variance ``[3, P]`` of each pixel's samples (0 with < 2 samples)."""
    n = film.samples.astype(jnp.float32)
    return jnp.where(n > 1, jnp.maximum(film.m2, 0.0) / jnp.maximum(n - 1.0, 1.0), 0.0)


def variance_of_mean(film: Film):
    """The variance ``[3, P]`` of each pixel's mean: its per-sample variance over its count."""
    return sample_variance(film) / jnp.maximum(film.samples, 1)


def to_image(pixels, width: int, height: int):
    """``[3, P]`` → ``[H, W, 3]``."""
    return pixels.reshape(3, height, width).transpose(1, 2, 0)
