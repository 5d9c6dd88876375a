"""Combining the images of the learning iterations (docs/algorithm.md §9).

Iteration i renders N_i samples per pixel. Its per-sample variance estimate is
σ_i² = mean over pixels of min(lum(pixel sample variance), 10⁴) (the clamp keeps a few
fireflies from deciding the weights). The variance of its image is ≈ σ_i² / N_i, so the
inverse-variance combination of the last four iterations weights them by

    w_i = (N_i / σ_i²) / Σ_j (N_j / σ_j²).

N_i may be given per pixel (a render stopped part-way through an iteration's pass has
pixels with fewer samples, or none): the weights are then normalised per pixel.
``discard`` and ``automatic`` keep the final iteration alone (``automatic`` differs only in
when it stops learning, which the schedule decides). Everything here is jit-able.
"""
from functools import partial

import jax
import jax.numpy as jnp

from .. import vecmath
from ..render import film as film_ops

COMBINATIONS = ("discard", "automatic", "inversevar")
MAX_PIXEL_VARIANCE = 10000.0
INVERSEVAR_ITERATIONS = 4


@jax.jit
def iteration_variance(film: film_ops.Film):
    """σ² of one iteration: mean over its pixels with ≥ 2 samples of min(luminance of the
    sample variance, 10⁴); +inf (unknown: the iteration gets no inverse-variance weight)
    when no pixel has 2 samples."""
    pixel_variance = jnp.minimum(vecmath.luminance(film_ops.sample_variance(film)), MAX_PIXEL_VARIANCE)
    known = film.samples >= 2
    count = jnp.sum(known)
    variance = jnp.sum(jnp.where(known, pixel_variance, 0.0)) / jnp.maximum(count, 1)
    return jnp.where(count > 0, variance, jnp.inf)


def combination_weights(spp, variance, mode: str):
    """Weights of K iterations (oldest first) from their ``spp[K]`` or ``spp[K, P]`` (per
    pixel) and ``variance[K]``; the weights have the shape of ``spp``.

    σ² = 0 or inf says nothing usable (a black image at low spp, or fewer than 2 spp):
    such an iteration gets no weight, unless none of the kept iterations has a usable σ²
    (a noise-free scene), when they are weighted by N_i.
    """
    spp = jnp.asarray(spp, jnp.float32)
    k = spp.shape[0]
    column = (k,) + (1,) * (spp.ndim - 1)
    variance = jnp.asarray(variance, jnp.float32).reshape(column)
    last = jnp.broadcast_to(jnp.zeros(column).at[-1].set(1.0), spp.shape)
    if mode in ("discard", "automatic"):
        return last
    if mode != "inversevar":
        raise ValueError(f"sampleCombination '{mode}': choose one of {', '.join(COMBINATIONS)}")
    kept = (jnp.arange(k) >= k - INVERSEVAR_ITERATIONS).reshape(column)
    known = kept & (variance > 0) & jnp.isfinite(variance)
    precision = vecmath.divide_where(known, spp, variance)
    # no iteration with a usable σ² (a noise-free scene): weight the kept ones by N_i
    precision = jnp.where(jnp.any(known), precision, jnp.where(kept, spp, 0.0))
    total = jnp.sum(precision, axis=0)
    return vecmath.divide_where(total > 0, precision, total, last)


@partial(jax.jit, static_argnames="mode")
def combine(images, image_variances, spp, variance, mode: str):
    """Final image Σ_i w_i · image_i for ``images[K, 3, P]``, and its variance Σ_i w_i² ·
    image_variances_i (the iterations are independent); ``spp[K]`` or ``spp[K, P]``.
    Returns ``(image, variance, weights)``, the weights of the shape of ``spp``."""
    weights = combination_weights(spp, variance, mode)
    w = weights.reshape(weights.shape[:1] + (1,) * (images.ndim - weights.ndim) + weights.shape[1:])
    return jnp.sum(w * images, axis=0), jnp.sum(w * w * image_variances, axis=0), weights
