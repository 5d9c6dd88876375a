"""The memory a render needs, estimated before anything is allocated, and the refusal of one
that cannot fit.

A render holds its film (`film.BYTES_PER_PIXEL` per pixel), the host copies made when the
image is written (the image and its PNG preview), and one launch's working set, which is
bounded by the paths per launch whatever the resolution (`jaxppg.render.tiles`). The guided
integrator adds its SD-tree (fixed capacities) and the estimates of the iterations it keeps
for the combination.
"""
import os

import jax

from ..errors import JaxppgError
from . import film as film_ops

# Device bytes per path in flight during a launch (path state, hit records, shading; the
# vertex records of a learning launch come on top), from XLA's memory analysis of the
# compiled launch on the bundled scenes, with a margin.
BYTES_PER_PATH = 1024
BYTES_PER_GUIDED_PATH = 4096
# Bytes per pixel of the image at the end: the pixel means and their [H, W, 3] transpose on
# the device, the host image, the EXR writer's copy of it and the 8-bit preview (tonemapped
# a few rows at a time).
OUTPUT_BYTES_PER_PIXEL = 2 * 3 * 4 + 3 * 4 + 3 * 4 + 3


def path_bytes(num_pixels: int, paths_per_launch: int) -> int:
    """Peak bytes of a ``path`` render."""
    return (num_pixels * (film_ops.BYTES_PER_PIXEL + OUTPUT_BYTES_PER_PIXEL)
            + paths_per_launch * BYTES_PER_PATH)


def available_bytes() -> int | None:
    """Memory the render may use: the accelerator's limit, or the host's available memory
    (Linux ``MemAvailable``) on the CPU; None when unknown."""
    device = jax.devices()[0]
    if device.platform != "cpu":
        stats = device.memory_stats() or {}
        limit = stats.get("bytes_limit")
        return None if limit is None else limit - stats.get("bytes_in_use", 0)
    try:
        with open("/proc/meminfo") as f:
            fields = dict(line.split(":", 1) for line in f)
        return int(fields["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None if not hasattr(os, "sysconf") else os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_fits(scene, needed: int):
    """Raise a `JaxppgError` naming the resolution when ``needed`` bytes exceed what is available."""
    available = available_bytes()
    if available is not None and needed > available:
        raise JaxppgError(f"{scene.width}x{scene.height} pixels: the render needs about "
                          f"{needed / 2**30:.1f} GiB of memory and {available / 2**30:.1f} GiB "
                          "is available; lower the resolution")


def guided_bytes(num_pixels: int, paths_per_launch: int, tree_bytes: int, kept_iterations: int) -> int:
    """Peak bytes of a ``ppg`` render: the running iteration's film, the ``kept_iterations``
    estimates (image, variance, counts), the combined image and variance, the outputs, a
    launch of recorded paths, and the SD-tree thrice (refinement and build make new ones)."""
    estimate = 3 * 4 + 3 * 4 + 4
    per_pixel = film_ops.BYTES_PER_PIXEL + kept_iterations * estimate + 2 * 3 * 4 + OUTPUT_BYTES_PER_PIXEL
    return num_pixels * per_pixel + paths_per_launch * BYTES_PER_GUIDED_PATH + 3 * tree_bytes
