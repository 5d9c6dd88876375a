"""Writes the bundled scenes' textures: ``tiles.png`` (8-bit sRGB), ``bands.exr`` (linear
float) and ``leaves.png`` (an 8-bit grey opacity mask). Run from anywhere:
``python scenes/textures/make_textures.py``."""
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image

HERE = Path(__file__).resolve().parent


def tiles(size=64, count=8):
    """Warm tiles with darker grout and a per-tile tint, as an sRGB-encoded image."""
    y, x = np.mgrid[0:size, 0:size]
    cell = size // count
    grout = (x % cell < 2) | (y % cell < 2)
    tint = np.sin(1.7 * (x // cell) + 2.3 * (y // cell)) * 0.5 + 0.5
    base = np.stack([0.75 + 0.2 * tint, 0.55 + 0.1 * tint, 0.35 + 0.05 * tint], axis=-1)
    image = np.where(grout[..., None], 0.12, base)
    return np.round(255 * image).astype(np.uint8)


def bands(width=96, height=48):
    """Latitude bands of blue and sand with a soft longitudinal wave: linear reflectances."""
    v, u = np.mgrid[0:height, 0:width] / np.array([height, width])[:, None, None]
    wave = 0.5 + 0.5 * np.sin(2 * np.pi * (6 * v + 0.15 * np.sin(2 * np.pi * u)))
    sand, sea = np.array([0.6, 0.45, 0.25]), np.array([0.05, 0.15, 0.4])
    return (sea + (sand - sea) * wave[..., None]).astype(np.float32)


def leaves(size=128, count=90, seed=3):
    """Opacity of a canopy of leaves: ``count`` pointed ellipses of random place, size and
    angle (a fixed seed), opaque (255) inside with a soft one-texel rim, open (0) between."""
    rng = np.random.default_rng(seed)
    y, x = (np.mgrid[0:size, 0:size] + 0.5) / size
    opacity = np.zeros((size, size))
    for cx, cy, length, angle in zip(rng.random(count), rng.random(count),
                                     rng.uniform(0.06, 0.14, count), rng.uniform(0, np.pi, count)):
        # the leaf on a repeating texture: distances to the nearest copy of its centre
        dx, dy = (x - cx + 0.5) % 1 - 0.5, (y - cy + 0.5) % 1 - 0.5
        along = dx * np.cos(angle) + dy * np.sin(angle)
        across = -dx * np.sin(angle) + dy * np.cos(angle)
        t = np.clip(np.abs(along) / length, 0, 1)
        half_width = 0.4 * length * np.sqrt(1 - t * t) * (1 - 0.5 * t)   # pointed at the tips
        inside = np.clip((half_width - np.abs(across)) * size + 0.5, 0, 1)
        opacity = np.maximum(opacity, np.where(np.abs(along) < length, inside, 0))
    return np.round(255 * opacity).astype(np.uint8)


if __name__ == "__main__":
    Image.fromarray(leaves(), "L").save(HERE / "leaves.png")
    Image.fromarray(tiles(), "RGB").save(HERE / "tiles.png")
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": bands()}).write(str(HERE / "bands.exr"))
