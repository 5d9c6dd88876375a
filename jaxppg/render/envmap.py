"""Mitsuba 3's ``envmap`` emitter: a latitude-longitude image at infinity, importance-sampled.

A world direction ω is looked up in the emitter's frame, d = to_world⁻¹ ω, at
u = atan2(d_x, −d_z) / 2π, v = θ / π with θ = acos d_y: the image's top row looks along +y,
its middle column along −z. The radiance is ``scale`` times the bilinear blend of the W × H
texels around (x, y) = (u W − ½, v (H − 1)): column i sits at u = (i + ½) / W and wraps in
φ, row j at v = j / (H − 1), rows 0 and H − 1 at the poles (an image lower than 3 rows or
narrower than 2 columns is first padded by repeating its last row or column).

Sampling draws (u, v) from a density p(u, v) on the unit square that is bilinear between the
same texel centres, of the vertex values w_ij = max(lum(L_ij) − c, 0) · sin(π j / (H − 1))
normalised to ∫ p = 1, c the mean texel luminance with ``mis_compensation`` (0 where it is
within 1 % of the minimum) and else 0: Mitsuba's ``Hierarchical2D`` on the (W + 1) × H grid
whose last column repeats the first, half a texel off in u. Per unit solid angle,
dω = 2π² sin θ du dv, so p(ω) = p(u, v) / (2π² max(sin θ, 2⁻²⁴)).

A sample picks one of the W (H − 1) bilinear cells by its mass (its row by the marginal cdf,
then its column by the row's conditional cdf, each uniform rescaled to the chosen interval),
then a point in the cell by inverting the cell's linear marginal in y and linear conditional
in x (Mitsuba's ``square_to_bilinear``): Mitsuba's density, by another map from the uniforms.
"""
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import backend, vecmath

SIN_EPSILON = 2.0 ** -24   # Mitsuba's dr::Epsilon<float>, the floor of sin θ in p(ω)


class EnvMap(NamedTuple):
    texels: jnp.ndarray    # [3, H W] scale · L, row-major (row 0 the image's top)
    weights: jnp.ndarray   # [H (W + 1)] p(u, v) at the grid's vertices, row-major
    row_cdf: jnp.ndarray   # [H − 1] inclusive cdf of the cell rows' masses, ending at 1
    col_cdf: jnp.ndarray   # [(H − 1) W] inclusive cdf of the cells in each row, each ending at 1
    to_world: jnp.ndarray  # [9] row-major linear part of to_world
    to_local: jnp.ndarray  # [9] its inverse


def _size(env: EnvMap):
    """``(W, H)`` of the image, static (from the tables' shapes)."""
    height = env.row_cdf.shape[0] + 1
    return env.col_cdf.shape[0] // (height - 1), height


def _luminance_integral(lum):
    """∫ lum(L(ω)) dω of the bilinear radiance over the sphere, for texel luminances ``lum
    [H, W]``: 2π² ∫₀¹ m(v) sin(πv) dv with m the rows' mean luminance, linear in v between
    rows (φ's blend averages out); on row j's interval, v = (j + t) h with h = 1 / (H − 1),
    ∫₀¹ sin(a + ct) dt = (cos a − cos(a + c)) / c and ∫₀¹ t sin(a + ct) dt =
    (sin(a + c) − sin a) / c² − cos(a + c) / c, with a = π j h and c = π h."""
    m = lum.mean(axis=1)
    h = 1.0 / (len(m) - 1)
    a, c = np.pi * h * np.arange(len(m) - 1), np.pi * h
    s0 = (np.cos(a) - np.cos(a + c)) / c
    s1 = (np.sin(a + c) - np.sin(a)) / c ** 2 - np.cos(a + c) / c
    return 2 * np.pi ** 2 * h * float(np.sum(m[:-1] * (s0 - s1) + m[1:] * s1))


def make_envmap(pixels, scale, to_world, mis_compensation=False):
    """Device tables of an envmap of linear ``pixels [H, W, C]`` (C = 1 or 3, as
    `jaxppg.scene.images.read_image` gives them), and its ``scale`` · ∫ lum(L) dω
    (`_luminance_integral`) for its power."""
    rgb = np.broadcast_to(np.asarray(pixels, np.float64), pixels.shape[:2] + (3,))
    rgb = np.pad(rgb, ((0, max(0, 3 - rgb.shape[0])), (0, max(0, 2 - rgb.shape[1])), (0, 0)),
                 mode="edge")
    height, width = rgb.shape[:2]
    lum = vecmath.luminance(np.moveaxis(rgb, 2, 0))
    offset = 0.0
    if mis_compensation:
        offset = float(lum.mean())
        if offset - lum.min() <= 0.01 * offset:
            offset = 0.0
    sin_theta = np.maximum(np.sin(np.pi * np.arange(height) / (height - 1)), 0.0)[:, None]
    grid = lambda values: np.concatenate([values, values[:, :1]], axis=1) * sin_theta
    cells = lambda w: 0.25 * (w[:-1, :-1] + w[:-1, 1:] + w[1:, :-1] + w[1:, 1:])
    w = grid(np.maximum(lum - offset, 0.0))
    mass = cells(w)
    col_cdf = np.cumsum(mass, axis=1)
    rows = col_cdf[:, -1:]
    uniform = np.broadcast_to(np.arange(1, width + 1) / width, col_cdf.shape)
    col_cdf = np.where(rows > 0, col_cdf / np.where(rows > 0, rows, 1.0), uniform)
    row_cdf = np.cumsum(rows)
    if row_cdf[-1] > 0:
        row_cdf, w = row_cdf / row_cdf[-1], w * (mass.size / row_cdf[-1])
    else:
        row_cdf = np.arange(1, height) / (height - 1)
    linear = np.asarray(to_world, np.float64)[:3, :3]
    f32 = lambda a: jnp.asarray(np.ascontiguousarray(a), jnp.float32)
    table = EnvMap(texels=f32((float(scale) * rgb).reshape(-1, 3).T), weights=f32(w.ravel()),
                   row_cdf=f32(row_cdf), col_cdf=f32(col_cdf.ravel()),
                   to_world=f32(linear.ravel()), to_local=f32(np.linalg.inv(linear).ravel()))
    return table, float(scale) * _luminance_integral(lum)


def _apply(m, d):
    """The row-major 3×3 ``m [9]`` times directions ``d [3, N]``."""
    return jnp.stack([m[3 * i] * d[0] + m[3 * i + 1] * d[1] + m[3 * i + 2] * d[2] for i in range(3)])


def _cell(env: EnvMap, u, v):
    """The cell (column i, row j) holding (u, v) and the position (fx, fy) in it: x = u W − ½
    wrapped into [0, W), y = v (H − 1)."""
    width, height = _size(env)
    x = u * width - 0.5
    x = x - width * jnp.floor(x / width)
    y = jnp.clip(v, 0.0, 1.0) * (height - 1)
    i = jnp.clip(jnp.floor(x), 0, width - 1)
    j = jnp.clip(jnp.floor(y), 0, height - 2)
    return i.astype(jnp.int32), j.astype(jnp.int32), x - i, y - j


def _corners(table, row_length, i, i1, j):
    """``table[..., r c]`` at the cell's corners (i, j), (i1, j), (i, j + 1), (i1, j + 1)."""
    at = lambda col, row: backend.take(table, row * row_length + col)
    return at(i, j), at(i1, j), at(i, j + 1), at(i1, j + 1)


def _lerp2(corners, fx, fy):
    """Bilinear blend of the ``corners`` (`_corners`) at (fx, fy)."""
    v00, v10, v01, v11 = corners
    return (1 - fy) * ((1 - fx) * v00 + fx * v10) + fy * ((1 - fx) * v01 + fx * v11)


def _texels(env: EnvMap, i, j, fx, fy):
    """``[3, N]`` scale · L blended over the cell (i, j) at (fx, fy)."""
    width, _ = _size(env)
    return _lerp2(_corners(env.texels, width, i, jnp.where(i + 1 < width, i + 1, 0), j), fx, fy)


def _weights(env: EnvMap, i, j):
    """p(u, v) at the corners of the cells (i, j)."""
    width, _ = _size(env)
    return _corners(env.weights, width + 1, i, i + 1, j)


def _uv(env: EnvMap, direction):
    """``(u, v, sin θ)`` of world directions ``[3, N]`` (not necessarily unit)."""
    d = _apply(env.to_local, direction)
    r = jnp.sqrt(d[0] * d[0] + d[2] * d[2])
    u = backend.atan2(d[0], -d[2]) * (0.5 / jnp.pi)
    theta = backend.atan2(r, d[1])
    length = jnp.sqrt(r * r + d[1] * d[1])
    return u, theta / jnp.pi, r / jnp.where(length > 0, length, 1.0)


def _solid_angle(pdf_uv, sin_theta):
    """p(ω) = p(u, v) / (2π² max(sin θ, ε))."""
    return pdf_uv / (2 * jnp.pi ** 2 * jnp.maximum(sin_theta, SIN_EPSILON))


def radiance(env: EnvMap, direction):
    """Radiance ``[3, N]`` arriving from the environment along ``direction [3, N]``."""
    u, v, _ = _uv(env, direction)
    return _texels(env, *_cell(env, u, v))


def pdf(env: EnvMap, direction):
    """p(ω) ``[N]`` of `sample` for world directions ``[3, N]``."""
    u, v, sin_theta = _uv(env, direction)
    i, j, fx, fy = _cell(env, u, v)
    return _solid_angle(_lerp2(_weights(env, i, j), fx, fy), sin_theta)


def _bisect(cdf, start, count, u):
    """Index in [0, count) of the first of ``cdf[start : start + count]`` above ``u`` (the last
    if none): a branch-free binary search of ⌈log₂ count⌉ gathers."""
    lo = jnp.zeros(u.shape, jnp.int32)
    n = count
    while n > 1:
        half = n // 2
        lo = jnp.where(cdf[start + lo + half - 1] <= u, lo + half, lo)
        n -= half
    return lo


def _rescale(cdf, start, index, u):
    """``u`` rescaled to [0, 1] within the cdf interval of entry ``index`` of ``cdf[start:]``."""
    hi = cdf[start + index]
    lo = jnp.where(index > 0, cdf[start + jnp.maximum(index - 1, 0)], 0.0)
    return jnp.clip((u - lo) / jnp.where(hi > lo, hi - lo, 1.0), 0.0, 1.0)


def _linear(v0, v1, u):
    """Inverse cdf on [0, 1] of the density linear from ``v0`` to ``v1`` (Mitsuba's
    ``interval_to_linear``: uniform where they differ by at most 10⁻⁴ of their sum)."""
    sloped = jnp.abs(v0 - v1) > 1e-4 * (v0 + v1)
    root = jnp.sqrt(jnp.maximum((1 - u) * v0 * v0 + u * v1 * v1, 0.0))
    return vecmath.divide_where(sloped, v0 - root, v0 - v1, u)


def sample(env: EnvMap, u):
    """Directions ``[3, N]`` drawn with p(ω) from uniforms ``u [2, N]`` (module docstring),
    their radiance ``[3, N]`` and p(ω) ``[N]`` (0, with radiance 0, where p(u, v) is 0)."""
    width, height = _size(env)
    j = _bisect(env.row_cdf, 0, height - 1, u[1])
    uy = _rescale(env.row_cdf, 0, j, u[1])
    start = j * width
    i = _bisect(env.col_cdf, start, width, u[0])
    ux = _rescale(env.col_cdf, start, i, u[0])
    v00, v10, v01, v11 = _weights(env, i, j)
    fy = _linear(v00 + v10, v01 + v11, uy)
    c0, c1 = v00 + (v01 - v00) * fy, v10 + (v11 - v10) * fy
    fx = _linear(c0, c1, ux)
    pdf_uv = c0 + (c1 - c0) * fx
    uu = (i + fx + 0.5) / width
    cos_phi, sin_phi = backend.sincos_2pi(uu - jnp.floor(uu))
    cos_theta, sin_theta = backend.sincos_2pi(0.5 * (j + fy) / (height - 1))
    local = jnp.stack([sin_phi * sin_theta, cos_theta, -cos_phi * sin_theta])
    valid = pdf_uv > 0
    return (vecmath.normalize(_apply(env.to_world, local)),
            jnp.where(valid, _texels(env, i, j, fx, fy), 0.0),
            jnp.where(valid, _solid_angle(pdf_uv, sin_theta), 0.0))
