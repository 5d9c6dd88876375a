"""Combining the images of the learning iterations (docs/algorithm.md §9).

Iteration i renders N_i samples per pixel. Its per-sample variance estimate is
σ_i² = mean over pixels of min(lum(pixel sample variance), 10⁴) (the clamp keeps a few
fireflies from deciding the weights). The variance of its image is ≈ σ_i² / N_i, so the
inverse-variance combination of the last four iterations weights them by

    w_i = (N_i / σ_i²) / Σ_j (N_j / σ_j²).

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
    """σ² of one iteration: mean over pixels of min(luminance of the sample variance, 10⁴);
    +inf (unknown: the iteration gets no inverse-variance weight) with fewer than 2 spp."""
    pixel_variance = vecmath.luminance(film_ops.sample_variance(film))
    variance = jnp.mean(jnp.minimum(pixel_variance, MAX_PIXEL_VARIANCE))
    return jnp.where(film.samples >= 2, variance, jnp.inf)


def combination_weights(spp, variance, mode: str):
    """Weights ``[K]`` of K iterations (oldest first) from their ``spp[K]`` and ``variance[K]``.

    σ² = 0 or inf says nothing usable (a black image at low spp, or fewer than 2 spp):
    such an iteration gets no weight, unless none of the kept iterations has a usable σ²
    (a noise-free scene), when they are weighted by N_i.
    """
    spp = jnp.asarray(spp, jnp.float32)
    variance = jnp.asarray(variance, jnp.float32)
    k = spp.shape[0]
    last = jnp.zeros(k).at[-1].set(1.0)
    if mode in ("discard", "automatic"):
        return last
    if mode != "inversevar":
        raise ValueError(f"sampleCombination '{mode}': choose one of {', '.join(COMBINATIONS)}")
    kept = jnp.arange(k) >= k - INVERSEVAR_ITERATIONS
    known = kept & (variance > 0) & jnp.isfinite(variance)
    precision = jnp.where(known, spp / jnp.where(known, variance, 1.0), 0.0)
    # no iteration with a usable σ² (a noise-free scene): weight the kept ones by N_i
    precision = jnp.where(jnp.any(known), precision, jnp.where(kept, spp, 0.0))
    total = jnp.sum(precision)
    return jnp.where(total > 0, precision / jnp.where(total > 0, total, 1.0), last)


@partial(jax.jit, static_argnames="mode")
def combine(images, image_variances, spp, variance, mode: str):
    """Final image Σ_i w_i · image_i for ``images[K, ...]``, and its variance Σ_i w_i² ·
    image_variances_i (the iterations are independent); returns ``(image, variance, weights[K])``."""
    weights = combination_weights(spp, variance, mode)
    return (jnp.tensordot(weights, images, axes=1),
            jnp.tensordot(weights * weights, image_variances, axes=1), weights)
