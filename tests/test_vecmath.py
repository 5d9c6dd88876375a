"""The vectorisable elementary functions of `jaxppg.vecmath` against numpy's float64 ones."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxppg import backend, vecmath


def test_atan2_matches_numpy_in_every_octant_and_on_the_axes():
    rng = np.random.default_rng(0)
    y, x = rng.normal(size=(2, 200000)) * 10.0 ** rng.uniform(-30, 30, (2, 200000))
    axes = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 1.0],
                     [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [1e-30, 1.0], [1.0, 1e-30]]).T
    y, x = np.concatenate([y, axes[0]]), np.concatenate([x, axes[1]])
    y32, x32 = y.astype(np.float32), x.astype(np.float32)
    got = np.asarray(backend.atan2(jnp.asarray(y32), jnp.asarray(x32)), np.float64)
    want = np.arctan2(y32.astype(np.float64), x32.astype(np.float64))
    # float32 rounding of the result near ±π is 2.4e-7; the argument reduction adds ~1 ulp
    assert np.max(np.abs(got - want)) < 4e-7


def test_sincos_2pi_matches_numpy():
    u = np.concatenate([np.linspace(0.0, 1.0, 100001), [0.125, 0.25, 0.375, 0.5, 0.75]]).astype(np.float32)
    c, s = (np.asarray(a, np.float64) for a in backend.sincos_2pi(jnp.asarray(u)))
    phi = 2 * np.pi * u.astype(np.float64)
    assert np.max(np.abs(c - np.cos(phi))) < 2e-7 and np.max(np.abs(s - np.sin(phi))) < 2e-7


def test_take_by_selects_equals_the_gather():
    rng = np.random.default_rng(1)
    for size in (1, 3, backend.SELECT_MAX, backend.SELECT_MAX + 1):
        table = jnp.asarray(rng.normal(size=(3, size)), jnp.float32)
        index = jnp.asarray(rng.integers(0, size + 2, (5, 7)), jnp.int32)   # beyond the end: clamped
        want = np.asarray(table)[:, np.clip(np.asarray(index), 0, size - 1)]
        np.testing.assert_array_equal(np.asarray(backend.take(table, index)), want)
        np.testing.assert_array_equal(np.asarray(backend.take(table[0], index)), want[0])


def test_pow2_is_exact_over_the_normal_exponents():
    k = np.arange(-126, 128, dtype=np.int32)
    np.testing.assert_array_equal(np.asarray(vecmath.pow2(jnp.asarray(k))), np.ldexp(np.float32(1.0), k))


def test_uniform_rows_are_uniform_and_uncorrelated():
    """2^16 lanes x 3 rows: each row's 64-bin histogram passes a chi-square test, and the
    rows (and neighbouring lanes) are uncorrelated within 5 standard errors (1/sqrt(n))."""
    import jax
    from scipy import stats

    n = 1 << 16
    u = np.asarray(vecmath.uniform(jax.random.key(3), (3, n)), np.float64)
    assert u.min() >= 0.0 and u.max() < 1.0
    for row in u:
        counts = np.bincount((row * 64).astype(int), minlength=64)
        assert stats.chisquare(counts).pvalue > 1e-4
    bound = 5 / np.sqrt(n)
    for a, b in [(u[0], u[1]), (u[1], u[2]), (u[0, :-1], u[0, 1:])]:
        assert abs(np.corrcoef(a, b)[0, 1]) < bound
    other = np.asarray(vecmath.uniform(jax.random.key(4), (1, n)), np.float64)[0]
    assert abs(np.corrcoef(u[0], other)[0, 1]) < bound


@pytest.mark.parametrize("n,fraction", [(1, 1.0), (31, 0.5), (32, 0.0), (1000, 0.3), (33_000, 0.7),
                                        (70_000, 1.0)])   # one word, part words, many rows of words
def test_running_count_is_the_inclusive_cumulative_sum(n, fraction):
    mask = np.random.default_rng(n).random(n) < fraction
    got = np.asarray(backend.running_count(jnp.asarray(mask)))
    assert got.dtype == np.int32
    np.testing.assert_array_equal(got, np.cumsum(mask))


def test_live_first_is_a_stable_partition_into_two_or_three_parts():
    rng = np.random.default_rng(2)
    mask, then = rng.random((2, 1000)) < np.array([[0.3], [0.5]])
    lane = np.arange(1000)
    perm = np.asarray(vecmath.live_first(jnp.asarray(mask)))
    np.testing.assert_array_equal(perm, np.concatenate([lane[mask], lane[~mask]]))
    perm = np.asarray(vecmath.live_first(jnp.asarray(mask), jnp.asarray(then)))
    second = then & ~mask
    np.testing.assert_array_equal(perm, np.concatenate([lane[mask], lane[second], lane[~mask & ~second]]))
