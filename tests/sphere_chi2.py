"""Chi-square goodness of fit of sampled directions against a density on a (θ, φ) grid.

As in Mitsuba's test suite: cell probabilities are the density integrated over each cell
(midpoint rule on ``sub × sub`` points per cell), cells with an expected count below 5 are
pooled, and an extra category holds the samples that the sampler rejected (probability
1 − ∫pdf), so the test also checks that the density integrates to the accepted fraction.
"""
import numpy as np
from scipy import stats


def fine_grid(n_theta, n_phi, sub, sub_theta=None):
    """Midpoints ``[3, n_theta*sub_theta, n_phi*sub]`` of a (θ, φ) grid and their solid angles."""
    sub_theta = sub_theta or sub
    t_edges = np.linspace(0.0, np.pi, n_theta * sub_theta + 1)
    p_edges = np.linspace(0.0, 2 * np.pi, n_phi * sub + 1)
    t = 0.5 * (t_edges[1:] + t_edges[:-1])
    p = 0.5 * (p_edges[1:] + p_edges[:-1])
    tt, pp = np.meshgrid(t, p, indexing="ij")
    dirs = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)])
    # exact solid angle of each fine cell: (cos t0 - cos t1) dφ
    dw = (np.cos(t_edges[:-1]) - np.cos(t_edges[1:]))[:, None] * (2 * np.pi / (n_phi * sub))
    return dirs.astype(np.float32), np.broadcast_to(dw, tt.shape)


def cell_probabilities(pdf_fine, dw, n_theta, n_phi):
    """Sum ``pdf · dω`` of the fine grid ``dw.shape`` into ``[n_theta, n_phi]`` cells."""
    mass = np.asarray(pdf_fine, np.float64).reshape(dw.shape) * dw
    st, sp = dw.shape[0] // n_theta, dw.shape[1] // n_phi
    return mass.reshape(n_theta, st, n_phi, sp).sum(axis=(1, 3))


def bin_directions(wo, valid, n_theta, n_phi):
    """Counts ``[n_theta, n_phi]`` of the valid directions ``wo [3, N]``."""
    wo = np.asarray(wo, np.float64)[:, np.asarray(valid)]
    theta = np.arccos(np.clip(wo[2] / np.linalg.norm(wo, axis=0), -1, 1))
    phi = np.mod(np.arctan2(wo[1], wo[0]), 2 * np.pi)
    it = np.minimum((theta / np.pi * n_theta).astype(int), n_theta - 1)
    ip = np.minimum((phi / (2 * np.pi) * n_phi).astype(int), n_phi - 1)
    return np.bincount(it * n_phi + ip, minlength=n_theta * n_phi).reshape(n_theta, n_phi)


def chi2_pvalue(observed, probabilities, n_total, min_expected=5.0):
    """p-value of Pearson's test; ``observed``/``probabilities`` include every category."""
    obs = np.asarray(observed, np.float64).ravel()
    exp = np.asarray(probabilities, np.float64).ravel() * n_total
    low = exp < min_expected
    obs = np.append(obs[~low], obs[low].sum())
    exp = np.append(exp[~low], exp[low].sum())
    if exp[-1] < min_expected and exp.size > 1:   # pooled remainder too small: merge it
        j = np.argmin(exp[:-1])
        obs[j] += obs[-1]
        exp[j] += exp[-1]
        obs, exp = obs[:-1], exp[:-1]
    if np.any((exp <= 0) & (obs > 0)):
        return 0.0
    keep = exp > 0
    chi2 = np.sum((obs[keep] - exp[keep]) ** 2 / exp[keep])
    return float(stats.chi2.sf(chi2, keep.sum() - 1))


def sphere_fit_pvalue(pdf_fn, wo, valid, n_theta=20, n_phi=40, sub=16, sub_theta=64):
    """p-value that the valid samples ``wo`` (and the rejected ones) follow ``pdf_fn(dirs)``.

    Returns ``(p_value, integral_of_pdf)``. The θ sub-grid is fine (1280 rows by default) so
    that the midpoint rule resolves lobes of GGX α = 0.05 to ~1e-4 of their mass; such lobes
    at grazing incidence are also narrow in φ and need ``sub`` = 64.
    """
    dirs, dw = fine_grid(n_theta, n_phi, sub, sub_theta)
    flat = dirs.reshape(3, -1)
    k, chunk = flat.shape[1], 1 << 18   # fixed-size chunks: bounded memory, one compile
    flat = np.pad(flat, ((0, 0), (0, -k % chunk)), mode="edge")
    pdf_fine = np.concatenate([np.asarray(pdf_fn(flat[:, i:i + chunk]))
                               for i in range(0, flat.shape[1], chunk)])[:k]
    probs = cell_probabilities(pdf_fine, dw, n_theta, n_phi)
    total = probs.sum()
    counts = bin_directions(wo, valid, n_theta, n_phi)
    n = np.asarray(valid).size
    observed = np.append(counts.ravel(), n - counts.sum())
    probabilities = np.append(probs.ravel(), max(1.0 - total, 0.0))
    return chi2_pvalue(observed, probabilities, n), total
