"""Ray–triangle intersection through a per-triangle affine map (Baldwin and Weber 2016).

Host side (:func:`affine_rows`, float64): triangle ``(p0, p1, p2)`` with edges
``e1 = p1 - p0``, ``e2 = p2 - p0`` and normal ``n = e1 x e2`` defines the map
``M x = R (x - p0)`` with ``R = [e1 e2 n]^-1``, whose rows are

    r1 = (e2 x n) / |n|^2,   r2 = (n x e1) / |n|^2,   rn = n / |n|^2,

so that ``M p0 = 0``, ``M p1 = (1, 0, 0)``, ``M p2 = (0, 1, 0)``: in the mapped space the
triangle is the unit right triangle in the plane z = 0 and the first two coordinates of a
point on it are its barycentrics ``(b1, b2)``; ``b0 = 1 - b1 - b2`` has the row
``r0 = -(r1 + r2)``. Each barycentric is an affine function ``r_k . x + c_k``, and
``|r_k| = 1 / h_k``, ``h_k`` the altitude from vertex k.

Which two are stored: computed in float32, ``b_k`` has an absolute error of about
``u |r_k| |x|``, i.e. ``u |x|`` in world units across its edge, whatever the triangle's
shape; but the third, formed as ``1 - b_a - b_b``, inherits the errors of both, which in
its own world units are ``u |x| (|r_a| + |r_b|) / |r_k|``: on a sliver (two long edges,
one short) the apex's coordinate changes slowly (small ``|r_k|``) and the other two fast,
so forming the apex's from the others would place a hit anywhere along the sliver (an
error of its aspect ratio times ``u |x|``). The rows of the two coordinates that change
slowest are stored, and the one that changes fastest (the vertex with the smallest
altitude, never a sliver's apex) is formed as ``1 - b_a - b_b``: every coordinate is then
accurate to a few ``u |x|`` in world units. 16 floats: ``(r_a, c_a)``, ``(r_b, c_b)``,
``(rn, cn)``, ``|r_a|_1``, ``|r_b|_1``, the formed vertex k (0, 1 or 2) and a zero.

Device side (:func:`intersect`): with ``z(x) = rn . x + cn`` the hit distance is
``t = -z(o) / (rn . d)``, then ``b_a = r_a . h + c_a``, ``b_b = r_b . h + c_b`` at
``h = o + t d``. About 25 flops and no per-ray axis permutation: measured 3.5x faster than
the watertight shear test of Woop et al. 2013 (which needs ~60 operations and per-ray
selects) in a fused brute-force loop on the CPU. :func:`barycentrics` turns ``(b_a, b_b)``
into ``(b1, b2)``.

Robustness ("Möller–Trumbore with care"): each edge test is widened by a bound on the
rounding error of its own coordinate, ``b_a >= -eps_a``, ``b_b >= -eps_b`` and
``b_a + b_b <= 1 + eps_a + eps_b`` with

    eps_j = ray_scale |r_j|_1,   ray_scale = 64 u (|o|_inf + |p|_max),   u = 2^-24.

``|r . h + c|`` is computed from terms of size at most
``|r|_1 (|o| + |p|_max)`` (the hit point lies in the scene's bounds), each with a few
roundings, so ``eps_j`` exceeds the error and a ray through an edge shared by two triangles
(or a vertex) is accepted by at least one of them: no leaks, at worst a tie reported by
either side. In world units each edge moves out by at most ``2 sqrt(3) ray_scale``, for any
shape: a tolerance scaled by the triangle's largest ``|r|`` instead would stretch a
sliver's far end by its aspect ratio. Likewise an origin whose plane distance ``z(o)`` is
within its rounding bound ``ray_scale |rn|_1`` of the plane never hits that triangle (a ray
leaving a surface cannot re-hit it at t ~ 0). A ray parallel to the plane gets
``t = ±inf`` or NaN and fails ``0 < t < tmax``.
"""
import numpy as np
import jax.numpy as jnp

ROWS = 16          # 12 affine coefficients, 2 error scales, the formed vertex, a zero
TEST_COLUMNS = 14  # the columns `intersect` reads (the BVH's node rows hold only these)
ERROR_ULPS = 64.0  # safety factor on the rounding-error bound, in units of 2^-24


def affine_rows(p0, p1, p2):
    """``[T, 16]`` float32 per-triangle data (columns ``r_a, c_a, r_b, c_b, rn, cn,
    |r_a|_1, |r_b|_1, k, 0``; see the module docstring).

    Needs non-degenerate triangles (``|n| > 0``); computed in float64.
    """
    p0, p1, p2 = (np.asarray(p, np.float64) for p in (p0, p1, p2))
    e1, e2 = p1 - p0, p2 - p0
    n = np.cross(e1, e2)
    inv = 1.0 / np.einsum("ij,ij->i", n, n)[:, None]
    r1, r2, rn = np.cross(e2, n) * inv, np.cross(n, e1) * inv, n * inv
    c1, c2 = -np.einsum("ij,ij->i", r1, p0), -np.einsum("ij,ij->i", r2, p0)
    rows = np.stack([-(r1 + r2), r1, r2])                 # [3, T, 3]: rows of b0, b1, b2
    consts = np.stack([1.0 - c1 - c2, c1, c2])            # [3, T]
    formed = np.argmax(np.linalg.norm(rows, axis=2), axis=0)      # the fastest-changing one
    kept = np.array([[1, 2], [0, 2], [0, 1]])[formed]     # [T, 2], in vertex order
    t = np.arange(len(p0))
    cols = []
    for j in (0, 1):
        cols += [rows[kept[:, j], t], consts[kept[:, j], t][:, None]]
    cols += [rn, -np.einsum("ij,ij->i", rn, p0)[:, None]]
    scales = [np.abs(rows[kept[:, j], t]).sum(1)[:, None] for j in (0, 1)]
    pad = np.zeros((len(p0), 1))
    return np.concatenate(cols + scales + [formed[:, None], pad], axis=1).astype(np.float32)


def ray_scale(o, scene_scale):
    """Per-ray factor of the edge tolerance: ``64 u (|o|_inf + scene_scale)``, ``[N]``."""
    # Row-wise maximum: XLA CPU reduces over the leading axis of [3, N] very slowly.
    inf_norm = jnp.maximum(jnp.maximum(jnp.abs(o[0]), jnp.abs(o[1])), jnp.abs(o[2]))
    return (ERROR_ULPS * 2.0 ** -24) * (inf_norm + scene_scale)


def intersect(m, o, d, rscale, tmax):
    """Rays ``o, d [3, ...]`` against triangles ``m`` (a sequence of the `TEST_COLUMNS` used
    columns of :func:`affine_rows`, each broadcastable against the ray shape).

    Returns ``(hit, t, b_a, b_b)``, ``hit = 0 < t < tmax`` and inside (with tolerance);
    :func:`barycentrics` gives ``(b1, b2)`` from ``(b_a, b_b)``. Where ``hit`` is false the
    other outputs are meaningless (possibly non-finite).
    """
    zo = m[8] * o[0] + m[9] * o[1] + m[10] * o[2] + m[11]
    zd = m[8] * d[0] + m[9] * d[1] + m[10] * d[2]
    t = -zo / zd
    hx, hy, hz = o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]
    ba = m[0] * hx + m[1] * hy + m[2] * hz + m[3]
    bb = m[4] * hx + m[5] * hy + m[6] * hz + m[7]
    eps_a, eps_b = rscale * m[12], rscale * m[13]
    off = jnp.abs(zo) > rscale * (jnp.abs(m[8]) + jnp.abs(m[9]) + jnp.abs(m[10]))
    hit = (off & (t > 0) & (t < tmax) & (ba >= -eps_a) & (bb >= -eps_b)
           & (ba + bb <= 1 + (eps_a + eps_b)))
    return hit, t, ba, bb


def barycentrics(formed, ba, bb):
    """``(b1, b2)`` from the stored coordinates ``(b_a, b_b)`` of :func:`intersect` and the
    formed vertex ``k`` (column 14 of :func:`affine_rows`): the stored ones are the two
    vertices other than k in vertex order, and ``b_k = 1 - b_a - b_b``."""
    bk = 1.0 - ba - bb
    b1 = jnp.where(formed == 0.0, ba, jnp.where(formed == 1.0, bk, bb))
    b2 = jnp.where(formed == 2.0, bk, bb)
    return b1, b2
