"""Writes ``sky.exr``, a small latitude-longitude environment for Mitsuba 3's ``envmap``
emitter: a blue sky paling towards the horizon over a dim ground, and a sun. Linear
half-float radiance; row j looks at θ = π j / (H − 1) from +y (the zenith), column i at
φ = 2π (i + ½) / W, as the ``envmap`` reads them. Run from anywhere:
``python scenes/textures/make_envmap.py``."""
from pathlib import Path

import numpy as np
import OpenEXR

HERE = Path(__file__).resolve().parent


def sky(width=64, height=32, sun=(40, 10), sun_radius=0.06, sun_radiance=(900, 800, 650)):
    """Radiance ``[H, W, 3]``: zenith blue to a pale horizon above, a grey-brown ground
    below, and a sun around the texel centre ``sun`` (column, row): full within ``sun_radius``
    (radians), fading linearly to nothing at twice that angle."""
    theta = np.pi * np.arange(height)[:, None] / (height - 1)
    phi = 2 * np.pi * (np.arange(width)[None, :] + 0.5) / width
    d = np.stack(np.broadcast_arrays(np.sin(phi) * np.sin(theta), np.cos(theta),
                                     -np.cos(phi) * np.sin(theta)), axis=-1)
    up = np.clip(d[..., 1], 0.0, 1.0)[..., None]
    zenith, horizon = np.array([0.12, 0.25, 0.7]), np.array([0.65, 0.75, 0.9])
    image = np.where(d[..., 1:2] >= 0, horizon + (zenith - horizon) * np.sqrt(up),
                     np.array([0.12, 0.1, 0.08]))
    towards = d[sun[1], sun[0]]
    angle = np.arccos(np.clip(d @ towards, -1.0, 1.0))
    disc = np.clip((2 * sun_radius - angle) / sun_radius, 0.0, 1.0)[..., None]
    return (image + disc * np.asarray(sun_radiance, np.float64)).astype(np.float16)


if __name__ == "__main__":
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": sky()}).write(str(HERE / "sky.exr"))
