"""The vectorisable elementary functions of `jaxppg.vecmath` against numpy's float64 ones."""
import jax.numpy as jnp
import numpy as np

from jaxppg import vecmath


def test_atan2_matches_numpy_in_every_octant_and_on_the_axes():
    rng = np.random.default_rng(0)
    y, x = rng.normal(size=(2, 200000)) * 10.0 ** rng.uniform(-30, 30, (2, 200000))
    axes = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 1.0],
                     [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [1e-30, 1.0], [1.0, 1e-30]]).T
    y, x = np.concatenate([y, axes[0]]), np.concatenate([x, axes[1]])
    y32, x32 = y.astype(np.float32), x.astype(np.float32)
    got = np.asarray(vecmath.atan2(jnp.asarray(y32), jnp.asarray(x32)), np.float64)
    want = np.arctan2(y32.astype(np.float64), x32.astype(np.float64))
    # float32 rounding of the result near ±π is 2.4e-7; the argument reduction adds ~1 ulp
    assert np.max(np.abs(got - want)) < 4e-7


def test_sincos_2pi_matches_numpy():
    u = np.concatenate([np.linspace(0.0, 1.0, 100001), [0.125, 0.25, 0.375, 0.5, 0.75]]).astype(np.float32)
    c, s = (np.asarray(a, np.float64) for a in vecmath.sincos_2pi(jnp.asarray(u)))
    phi = 2 * np.pi * u.astype(np.float64)
    assert np.max(np.abs(c - np.cos(phi))) < 2e-7 and np.max(np.abs(s - np.sin(phi))) < 2e-7
