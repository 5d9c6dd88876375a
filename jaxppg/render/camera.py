"""The perspective (pinhole) sensor of Mitsuba 3.

Camera space looks along +z with +y up and +x to the image's left (Mitsuba's convention,
which ``lookat`` builds). A film position (x, y) in [0, 1]² (y down) maps to the camera-space
direction ``(-(2x - 1) tan(fov_x / 2), -(2y - 1) tan(fov_x / 2) / aspect, 1)``, aspect = W / H.
Near and far clip planes are not modelled (Mitsuba's defaults 0.01 / 10⁴ only matter for
geometry closer or farther than them).

The pixel filter (`PixelFilter`, Mitsuba's ``rfilter``) is importance-sampled: a pixel's
film positions are drawn from its kernel around the pixel's centre, restricted to the image,
so that the pixel's mean estimates the filtered image
∫ k(x − c) L(x) dx / ∫ k(x − c) dx over the image, which Mitsuba 3's normalised splatting
(Σ k L / Σ k over the samples of the whole image) also converges to.
"""
from dataclasses import dataclass
from functools import lru_cache
from math import ceil, erf, exp, pi, sqrt
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import vecmath

FILTER_TABLE_BINS = 4096


@jax.tree_util.register_static
@dataclass(frozen=True)
class PixelFilter:
    """A separable pixel filter k(dx) k(dy) of Mitsuba 3, dx, dy the offsets in pixels from
    the pixel's centre (static: it shapes the compiled program):

    - ``box``: 1 on [−½, ½) (``radius`` ½);
    - ``tent``: max(0, 1 − |x| / r), r = ``radius``;
    - ``gaussian``: max(0, exp(−x² / 2σ²) − exp(−8)) on |x| ≤ r = 4σ (``radius`` = 4 ×
      ``stddev``: Mitsuba cuts the Gaussian off at 4σ and shifts it to reach 0 there).

    These are the exact kernels, as Mitsuba's vectorised variants evaluate them (its scalar
    ones use a table of 31 steps per side: docs/scenes.md).
    """
    kind: str = "box"
    radius: float = 0.5

    def integral(self, x):
        """∫₀ˣ k for the tent and the Gaussian (float64; x clamped to the support)."""
        x = max(-self.radius, min(self.radius, float(x)))
        if self.kind == "tent":
            return x - x * abs(x) / (2 * self.radius)
        sigma = self.radius / 4
        return sigma * sqrt(pi / 2) * erf(x / (sigma * sqrt(2))) - exp(-8.0) * x


@lru_cache(maxsize=16)
def _filter_tables(pixel_filter: PixelFilter, size: int):
    """The sampling tables of the kernel restricted to [−e, e], e = min(radius, ``size``), on
    an axis of ``size`` pixels (float32): ``inverse``, its inverse CDF at K + 1 probabilities
    evenly spaced on [0, 1] (read by linear interpolation, `_lerp`: the density is uniform
    between two entries, with mass 1/K each), and ``edge``, the CDF of that density at
    −(i + ½): the image's edge as seen from the centre of pixel i, counted from that edge."""
    e = min(pixel_filter.radius, size)
    x = np.linspace(-e, e, FILTER_TABLE_BINS + 1)
    below = np.array([pixel_filter.integral(v) for v in x]) - pixel_filter.integral(-e)
    probability = np.linspace(0.0, 1.0, FILTER_TABLE_BINS + 1)
    inverse = np.interp(probability, below / below[-1], x)
    edge = np.interp(-(np.arange(ceil(e - 0.5) + 1) + 0.5), inverse, probability)
    return inverse.astype(np.float32), edge.astype(np.float32)


def _lerp(table, t):
    """``table`` (values at K + 1 points evenly spaced on [0, 1]) linearly interpolated at
    ``t`` in [0, 1]."""
    s = t * (len(table) - 1)
    k = jnp.clip(s.astype(jnp.int32), 0, len(table) - 2)
    table = jnp.asarray(table)
    return table[k] + (s - k) * (table[k + 1] - table[k])


def film_position(pixel_filter: PixelFilter, index, size: int, u):
    """Film coordinates (in pixels) of samples for pixels ``index`` along an axis of ``size``
    pixels, from uniforms ``u`` in [0, 1): index + u for the box; otherwise c + F⁻¹(lo + u
    (hi − lo)), c = index + ½, lo = F(−c), hi = F(size − c) = 1 − F(c − size) (k is even),
    F the kernel's CDF (`_filter_tables`): an offset drawn from the kernel restricted to the
    image."""
    if pixel_filter.kind == "box":
        return index + u
    inverse, edge = _filter_tables(pixel_filter, size)
    edge, last = jnp.asarray(edge), len(edge) - 1
    i = index.astype(jnp.int32)
    lo = edge[jnp.clip(i, 0, last)]
    hi = 1.0 - edge[jnp.clip(size - 1 - i, 0, last)]
    return index + 0.5 + _lerp(inverse, lo + u * (hi - lo))


class Camera(NamedTuple):
    origin: jnp.ndarray      # [3]
    axes: jnp.ndarray        # [3, 3]: columns are to_world images of camera x, y, z
    tan_half_fov: jnp.ndarray  # [2]: tan(fov_x / 2), tan(fov_x / 2) / aspect
    pixel_filter: PixelFilter


def make_camera(description) -> Camera:
    """Camera from a ``CameraDescription`` (to_world 4×4, fov_x_degrees, width, height,
    pixel_filter)."""
    m = np.asarray(description.to_world, dtype=np.float64)
    tan_x = np.tan(np.radians(description.fov_x_degrees) / 2)
    aspect = description.width / description.height
    return Camera(origin=jnp.asarray(m[:3, 3], jnp.float32),
                  axes=jnp.asarray(m[:3, :3], jnp.float32),
                  tan_half_fov=jnp.asarray([tan_x, tan_x / aspect], jnp.float32),
                  pixel_filter=description.pixel_filter)


def generate_rays(camera: Camera, width: int, height: int, pixel, u):
    """Primary rays through pixels ``pixel[N]`` (row-major index), their film positions drawn
    by `film_position` from uniforms ``u[2, N]`` in [0, 1).

    Returns origins ``[3, N]`` and unit directions ``[3, N]``.
    """
    f = camera.pixel_filter
    x = film_position(f, (pixel % width).astype(jnp.float32), width, u[0]) / width
    y = film_position(f, (pixel // width).astype(jnp.float32), height, u[1]) / height
    local = jnp.stack([-(2 * x - 1) * camera.tan_half_fov[0],
                       -(2 * y - 1) * camera.tan_half_fov[1],
                       jnp.ones_like(x)])
    direction = vecmath.normalize(camera.axes @ local)
    origin = jnp.broadcast_to(camera.origin[:, None], direction.shape)
    return origin, direction
