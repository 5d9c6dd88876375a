"""Pixel tiles: which pixels a launch traces, so that any resolution renders in bounded memory.

The film's P pixels (row-major) are cut into ⌈P / B⌉ tiles of B consecutive pixels; a launch
traces m samples for each pixel of one tile (m·B paths), so a launch's working set is bounded
by the paths per launch, whatever the resolution; only the film grows with P. The last tile
may run past the film: those lanes trace rays below the image and are dropped by
`film.accumulate`. With one tile a launch covers the whole image.
"""
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Tiles(NamedTuple):
    """Static: ``pixels`` in the film, ``size`` pixels per tile."""
    pixels: int
    size: int

    @property
    def count(self) -> int:
        return -(-self.pixels // self.size)


def tiles_for(num_pixels: int, samples: int, max_paths: int) -> Tiles:
    """The largest tiles with ``samples`` paths per pixel within ``max_paths`` per launch."""
    return Tiles(pixels=num_pixels, size=max(1, min(num_pixels, max_paths // max(samples, 1))))


def pixel_indices(tiles: Tiles, tile, samples: int):
    """``[samples·B]`` pixel indices of a launch on tile ``tile`` (may be traced): lane i
    belongs to pixel tile·B + (i mod B)."""
    offset = jnp.asarray(tile, jnp.int32) * tiles.size
    return offset + jnp.arange(samples * tiles.size, dtype=jnp.int32) % tiles.size


def launch_key(tiles: Tiles, root, launch, tile):
    """The key of launch number ``launch`` on tile ``tile``: fold_in(root, launch) with one
    tile, fold_in(fold_in(root, launch), tile) with several (distinct for every pair)."""
    key = jax.random.fold_in(root, launch)
    return key if tiles.count == 1 else jax.random.fold_in(key, tile)
