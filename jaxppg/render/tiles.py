"""Pixel tiles: which pixels a launch traces, so that any resolution renders in bounded memory.

The film's P pixels (row-major) are cut into ⌈P / B⌉ tiles of B consecutive pixels; a launch
traces m samples for each pixel of one tile (m·B paths), so a launch's working set is bounded
by the paths per launch, whatever the resolution; only the film grows with P. The last tile
may run past the film: those lanes trace rays below the image and are dropped by
`film.accumulate`. With one tile a launch covers the whole image. On several devices a
launch may be cut into pieces of consecutive pixels, one per device (`launch_lanes`), whose
lanes keep the path ids they have in the whole launch.
"""
from typing import NamedTuple, Optional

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


class Lanes(NamedTuple):
    """The lanes of a launch, or of one piece of it: ``pixel [samples·b]`` the pixel of each
    lane, ``ids`` their path ids (None: the lane numbers 0, 1, …), and the film block they
    fill, pixels ``first_pixel`` … ``first_pixel + block − 1``."""
    pixel: jnp.ndarray
    ids: Optional[jnp.ndarray]
    first_pixel: jnp.ndarray
    block: int


def pieces_for(tiles: Tiles, devices: int) -> int:
    """Pieces a launch is cut into for ``devices`` devices: ``devices`` when they divide the
    tile's pixels, else 1 (the launch stays whole)."""
    return devices if tiles.size % devices == 0 else 1


def launch_lanes(tiles: Tiles, tile, samples: int, pieces: int = 1, piece=0) -> Lanes:
    """The lanes of a launch of ``samples`` paths per pixel on tile ``tile``, or of its piece
    ``piece`` (may be traced) of ``pieces`` (static, dividing B = ``tiles.size``): the
    b = B / pieces pixels from tile·B + piece·b on, every sample. Lane i is sample ⌊i / b⌋
    of pixel tile·B + piece·b + (i mod b); its path id is the lane number of that path in the
    whole launch, ⌊i / b⌋·B + piece·b + (i mod b), so the pieces trace the launch's paths."""
    block = tiles.size // pieces
    first = jnp.asarray(tile, jnp.int32) * tiles.size + jnp.asarray(piece, jnp.int32) * block
    lane = jnp.arange(samples * block, dtype=jnp.int32)
    column = lane % block
    ids = None
    if pieces > 1:
        ids = (lane // block * tiles.size + jnp.asarray(piece, jnp.int32) * block + column).astype(jnp.uint32)
    return Lanes(pixel=first + column, ids=ids, first_pixel=first, block=block)


def launch_key(tiles: Tiles, root, launch, tile):
    """The key of launch number ``launch`` on tile ``tile``: fold_in(root, launch) with one
    tile, fold_in(fold_in(root, launch), tile) with several (distinct for every pair)."""
    key = jax.random.fold_in(root, launch)
    return key if tiles.count == 1 else jax.random.fold_in(key, tile)
