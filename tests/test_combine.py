"""Inverse-variance combination on synthetic iterations of known variance."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxppg.guiding import combine
from jaxppg.render import film as film_ops


def test_weights_are_normalised_n_over_sigma2_of_the_last_four():
    spp = np.array([1, 2, 4, 8, 16, 32])
    var = np.array([9.0, 5.0, 3.0, 2.0, 1.5, 1.2])
    w = np.asarray(combine.combination_weights(spp, var, "inversevar"))
    expected = np.r_[0, 0, spp[2:] / var[2:]]
    np.testing.assert_allclose(w, expected / expected.sum(), rtol=1e-6)
    for mode in ("discard", "automatic"):
        np.testing.assert_array_equal(combine.combination_weights(spp, var, mode), np.eye(6)[-1])
    with pytest.raises(ValueError, match="sampleCombination"):
        combine.combination_weights(spp, var, "average")


def test_zero_variance_iterations_get_no_weight_unless_all_are_noise_free():
    # a black iteration (a tiny light not found yet) must not take over the final image
    w = np.asarray(combine.combination_weights([1, 2, 4], [1.0, 0.0, 2.0], "inversevar"))
    np.testing.assert_allclose(w, [1 / 3, 0, 2 / 3], rtol=1e-6)
    w = np.asarray(combine.combination_weights([1, 2, 4], [0.0, 0.0, 0.0], "inversevar"))
    np.testing.assert_allclose(w, [1 / 7, 2 / 7, 4 / 7], rtol=1e-6)


def test_iteration_variance_is_the_clamped_mean_luminance_of_pixel_variances():
    rng = np.random.default_rng(0)
    values = rng.normal(1.0, [[0.5], [1.0], [2.0]], size=(3, 16 * 4096)).astype(np.float32)
    values[:, 7] = 1e5      # one firefly pixel (pixel 7): its variance is clamped to 10⁴
    f = film_ops.accumulate(film_ops.empty_film(4096), jnp.asarray(values))
    pixel_var = np.var(values.reshape(3, 16, 4096), axis=1, ddof=1)
    lum = 0.212671 * pixel_var[0] + 0.715160 * pixel_var[1] + 0.072169 * pixel_var[2]
    expected = np.minimum(lum, 1e4).mean()
    assert abs(float(combine.iteration_variance(f)) - expected) < 1e-3 * expected


def test_combined_estimate_is_unbiased_and_no_worse_than_best_single_or_average():
    """K = 4 iterations estimating μ = 1 with N_i samples of per-sample σ_i; repeated R times.

    The combined estimate's mean must be within 5 standard errors of μ and its variance not
    above the best single iteration's or the plain average's (up to the sampling error of
    a variance estimated from R repetitions, ±5·sqrt(2/R))."""
    spp = jnp.array([4, 8, 16, 32])
    sigma = jnp.array([4.0, 2.0, 1.5, 1.4])
    reps, pixels = 400, 256

    def one(key):
        keys = jax.random.split(key, 4)
        images, variances = [], []
        for i in range(4):
            x = 1.0 + sigma[i] * jax.random.normal(keys[i], (int(spp[i]), 3, pixels))
            f = film_ops.accumulate(film_ops.empty_film(pixels), x.transpose(1, 0, 2).reshape(3, -1))
            images.append(film_ops.mean(f))
            variances.append(combine.iteration_variance(f))
        images = jnp.stack(images)
        combined, _, _ = combine.combine(images, jnp.zeros_like(images), spp, jnp.stack(variances), "inversevar")
        return combined[:, 0], images[:, :, 0], jnp.mean(images, axis=0)[:, 0]

    combined, singles, average = jax.vmap(one)(jax.random.split(jax.random.key(1), reps))
    combined, singles, average = (np.asarray(a)[..., 0] for a in (combined, singles, average))
    v_comb = combined.var(ddof=1)
    assert abs(combined.mean() - 1.0) < 5 * np.sqrt(v_comb / reps)
    slack = 1 + 5 * np.sqrt(2 / reps)
    best_single = min(singles[:, i].var(ddof=1) for i in range(4))
    assert v_comb <= best_single * slack
    assert v_comb <= average.var(ddof=1) * slack
    # and the optimum is clearly better than the plain average for these variances
    optimal = 1 / np.sum(np.asarray(spp) / np.asarray(sigma) ** 2)
    assert abs(v_comb / optimal - 1) < 5 * np.sqrt(2 / reps)


def test_one_sample_iterations_have_unknown_variance_and_no_weight():
    one = film_ops.accumulate(film_ops.empty_film(4), jnp.ones((3, 4)))
    assert np.isinf(float(combine.iteration_variance(one)))
    w = np.asarray(combine.combination_weights([1, 2, 4], [np.inf, 2.0, 1.0], "inversevar"))
    np.testing.assert_allclose(w, [0, 0.2, 0.8], rtol=1e-6)
    np.testing.assert_array_equal(combine.combination_weights([1], [np.inf], "inversevar"), [1.0])
    np.testing.assert_allclose(combine.combination_weights([1, 1, 2, 4, 8], [np.inf] * 5, "inversevar"),
                               [0, 1 / 15, 2 / 15, 4 / 15, 8 / 15], rtol=1e-6)
