"""Warps: samples follow the stated density (chi-square), densities integrate to 1."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxppg.render import warp
from sphere_chi2 import chi2_pvalue, fine_grid, sphere_fit_pvalue

N = 200_000
ALPHA = 1e-3  # significance per test


def _uniforms(seed, n=N):
    return jax.random.uniform(jax.random.PRNGKey(seed), (2, n), jnp.float32)


WARPS = [
    ("cosine_hemisphere", warp.cosine_hemisphere, warp.cosine_hemisphere_pdf,
     lambda v: np.maximum(v[2], 0) / np.pi),
    ("uniform_sphere", warp.uniform_sphere, warp.uniform_sphere_pdf,
     lambda v: np.full(v.shape[1:], 1 / (4 * np.pi))),
    ("uniform_hemisphere", warp.uniform_hemisphere, warp.uniform_hemisphere_pdf,
     lambda v: np.where(v[2] >= 0, 1 / (2 * np.pi), 0.0)),
]


@pytest.mark.parametrize("name,fn,pdf,closed_form", WARPS, ids=[w[0] for w in WARPS])
def test_direction_warp_matches_pdf(name, fn, pdf, closed_form):
    v = np.asarray(jax.jit(fn)(_uniforms(1)))
    np.testing.assert_allclose(np.linalg.norm(v, axis=0), 1.0, atol=1e-5)
    # the pdf is the closed form, and it integrates to 1 over the sphere
    dirs, dw = fine_grid(20, 40, 8)
    p = np.asarray(pdf(jnp.asarray(dirs.reshape(3, -1))))
    np.testing.assert_allclose(p, closed_form(dirs.reshape(3, -1)), rtol=1e-5, atol=1e-7)
    assert abs(np.sum(p * dw.ravel()) - 1.0) < 2e-3
    # samples follow it
    pval, total = sphere_fit_pvalue(lambda d: pdf(jnp.asarray(d)), v, np.ones(N, bool))
    assert pval > ALPHA, (name, pval)


def test_chi2_detects_a_wrong_density():
    """The test has power: cosine samples do not pass as uniform-hemisphere samples."""
    v = np.asarray(warp.cosine_hemisphere(_uniforms(2, 20_000)))
    pval, _ = sphere_fit_pvalue(lambda d: warp.uniform_hemisphere_pdf(jnp.asarray(d)), v,
                                np.ones(v.shape[1], bool))
    assert pval < 1e-6


def test_uniform_triangle():
    b1, b2 = (np.asarray(x) for x in jax.jit(warp.uniform_triangle)(_uniforms(3)))
    assert np.all(b1 >= 0) and np.all(b2 >= 0) and np.all(b1 + b2 <= 1 + 1e-6)
    # pdf integrates to 1 over the unit square (midpoint rule, 400² points)
    g = (np.arange(400) + 0.5) / 400
    gb1, gb2 = np.meshgrid(g, g, indexing="ij")
    p = np.asarray(warp.uniform_triangle_pdf(jnp.asarray(gb1), jnp.asarray(gb2)))
    assert abs(p.mean() - 1.0) < 1e-2
    # uniform: chi-square over a 20×20 grid of the square, cells weighted by their
    # exact overlap with the triangle (only the diagonal cells are cut, in half)
    n = 20
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    frac = np.where(i + j < n - 1, 1.0, np.where(i + j == n - 1, 0.5, 0.0))
    probs = frac * 2.0 / n**2
    ci = np.minimum((b1 * n).astype(int), n - 1)
    cj = np.minimum((b2 * n).astype(int), n - 1)
    counts = np.bincount(ci * n + cj, minlength=n * n)
    assert chi2_pvalue(counts, probs, N) > ALPHA
    # the point density is area-uniform: E[b1] = E[b2] = 1/3 (4σ bound)
    for b in (b1, b2):
        assert abs(b.mean() - 1 / 3) < 4 * b.std() / np.sqrt(N)
