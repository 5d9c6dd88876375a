"""The perspective (pinhole) sensor of Mitsuba 3.

Camera space looks along +z with +y up and +x to the image's left (Mitsuba's convention,
which ``lookat`` builds). A film position (x, y) in [0, 1]² (y down) maps to the camera-space
direction ``(-(2x - 1) tan(fov_x / 2), -(2y - 1) tan(fov_x / 2) / aspect, 1)``, aspect = W / H.
Near and far clip planes are not modelled (Mitsuba's defaults 0.01 / 10⁴ only matter for
geometry closer or farther than them).
"""
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .. import vecmath


class Camera(NamedTuple):
    origin: jnp.ndarray      # [3]
    axes: jnp.ndarray        # [3, 3]: columns are to_world images of camera x, y, z
    tan_half_fov: jnp.ndarray  # [2]: tan(fov_x / 2), tan(fov_x / 2) / aspect


def make_camera(description) -> Camera:
    """Camera from a ``CameraDescription`` (to_world 4×4, fov_x_degrees, width, height)."""
    m = np.asarray(description.to_world, dtype=np.float64)
    tan_x = np.tan(np.radians(description.fov_x_degrees) / 2)
    aspect = description.width / description.height
    return Camera(origin=jnp.asarray(m[:3, 3], jnp.float32),
                  axes=jnp.asarray(m[:3, :3], jnp.float32),
                  tan_half_fov=jnp.asarray([tan_x, tan_x / aspect], jnp.float32))


def generate_rays(camera: Camera, width: int, height: int, pixel, jitter):
    """Primary rays through pixels ``pixel[N]`` (row-major index) at offsets ``jitter[2, N]``.

    Returns origins ``[3, N]`` and unit directions ``[3, N]`` (box pixel filter: the
    position is uniform inside the pixel).
    """
    x = ((pixel % width).astype(jnp.float32) + jitter[0]) / width
    y = ((pixel // width).astype(jnp.float32) + jitter[1]) / height
    local = jnp.stack([-(2 * x - 1) * camera.tan_half_fov[0],
                       -(2 * y - 1) * camera.tan_half_fov[1],
                       jnp.ones_like(x)])
    direction = vecmath.normalize(camera.axes @ local)
    origin = jnp.broadcast_to(camera.origin[:, None], direction.shape)
    return origin, direction
