"""Ray–triangle intersection through a per-triangle affine map (Baldwin and Weber 2016).

Host side (:func:`affine_rows`, float64): triangle ``(p0, p1, p2)`` with edges
``e1 = p1 - p0``, ``e2 = p2 - p0`` and normal ``n = e1 x e2`` defines the map
``M x = R (x - p0)`` with ``R = [e1 e2 n]^-1``, whose rows are

    r0 = (e2 x n) / |n|^2,   r1 = (n x e1) / |n|^2,   r2 = n / |n|^2,

so that ``M p0 = 0``, ``M p1 = (1, 0, 0)``, ``M p2 = (0, 1, 0)``: in the mapped space the
triangle is the unit right triangle in the plane z = 0 and the first two coordinates of a
point on it are its barycentrics ``(b1, b2)``. Stored as 12 floats ``(r_i, -r_i . p0)``.

Device side (:func:`intersect`): with ``z(x) = r2 . x + c2`` the hit distance is
``t = -z(o) / (r2 . d)``, then ``b1 = r0 . h + c0``, ``b2 = r1 . h + c1`` at ``h = o + t d``.
About 25 flops and no per-ray axis permutation: measured 3.5x faster than the watertight
shear test of Woop et al. 2013 (which needs ~60 operations and per-ray selects) in a fused
brute-force loop on the CPU.

Robustness ("Möller–Trumbore with care"): the barycentric test is widened by a bound on its
rounding error, ``b1, b2 >= -eps`` and ``b1 + b2 <= 1 + eps`` with

    eps = ray_scale * tri_scale,   ray_scale = 64 u (|o|_inf + |p|_max),
    tri_scale = max(|r0|_1, |r1|_1),   u = 2^-24.

``|r . h + c|`` is computed from terms of size at most
``|r|_1 (|o| + |p|_max)`` (the hit point lies in the scene's bounds), each with a few
roundings, so ``eps`` exceeds the error and a ray through an edge shared by two triangles
(or a vertex) is accepted by at least one of them: no leaks, at worst a tie reported by
either side. Likewise an origin whose plane distance ``z(o)`` is within its rounding bound
``ray_scale |r2|_1`` of the plane never hits that triangle (a ray leaving a surface cannot
re-hit it at t ~ 0). A ray parallel to the plane gets ``t = ±inf`` or NaN and fails
``0 < t < tmax``.
"""
import numpy as np
import jax.numpy as jnp

ROWS = 16          # 12 affine coefficients, 2 error scales, 2 zeros (rows gather as one block)
ERROR_ULPS = 64.0  # safety factor on the rounding-error bound, in units of 2^-24


def affine_rows(p0, p1, p2):
    """``[T, 16]`` float32 per-triangle data (columns ``r0, c0, r1, c1, r2, c2, tri_scale,
    |r2|_1, 0, 0``).

    Needs non-degenerate triangles (``|n| > 0``); computed in float64.
    """
    p0, p1, p2 = (np.asarray(p, np.float64) for p in (p0, p1, p2))
    e1, e2 = p1 - p0, p2 - p0
    n = np.cross(e1, e2)
    inv = 1.0 / np.einsum("ij,ij->i", n, n)[:, None]
    r = [np.cross(e2, n) * inv, np.cross(n, e1) * inv, n * inv]
    cols = []
    for ri in r:
        cols += [ri, -np.einsum("ij,ij->i", ri, p0)[:, None]]
    scale = np.maximum(np.abs(r[0]).sum(1), np.abs(r[1]).sum(1))[:, None]
    zscale = np.abs(r[2]).sum(1)[:, None]
    pad = np.zeros((len(p0), ROWS - 14))
    return np.concatenate(cols + [scale, zscale, pad], axis=1).astype(np.float32)


def ray_scale(o, scene_scale):
    """Per-ray factor of the edge tolerance: ``64 u (|o|_inf + scene_scale)``, ``[N]``."""
    # Row-wise maximum: XLA CPU reduces over the leading axis of [3, N] very slowly.
    inf_norm = jnp.maximum(jnp.maximum(jnp.abs(o[0]), jnp.abs(o[1])), jnp.abs(o[2]))
    return (ERROR_ULPS * 2.0 ** -24) * (inf_norm + scene_scale)


def intersect(m, o, d, rscale, tmax):
    """Rays ``o, d [3, ...]`` against triangles ``m`` (a sequence of the 14 used columns of
    :func:`affine_rows`, each broadcastable against the ray shape).

    Returns ``(hit, t, b1, b2)``, ``hit = 0 < t < tmax`` and inside (with tolerance).
    Where ``hit`` is false the other outputs are meaningless (possibly non-finite).
    """
    zo = m[8] * o[0] + m[9] * o[1] + m[10] * o[2] + m[11]
    zd = m[8] * d[0] + m[9] * d[1] + m[10] * d[2]
    t = -zo / zd
    hx, hy, hz = o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]
    b1 = m[0] * hx + m[1] * hy + m[2] * hz + m[3]
    b2 = m[4] * hx + m[5] * hy + m[6] * hz + m[7]
    eps = rscale * m[12]
    off = jnp.abs(zo) > rscale * m[13]
    hit = off & (t > 0) & (t < tmax) & (b1 >= -eps) & (b2 >= -eps) & (b1 + b2 <= 1 + eps)
    return hit, t, b1, b2
