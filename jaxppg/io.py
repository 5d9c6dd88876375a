"""Image and stats output: EXR (RGB float32, OpenEXR), an sRGB PNG preview, stats JSON.

Every file is written under a temporary name in the target folder and renamed into place,
so an interrupted run never leaves a half-written output; a render's files (`write_render`)
are all written or none is left. `check_output` validates a target before the work starts.
"""
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image

from .errors import JaxppgError


def check_output(path, option):
    """Raise a `JaxppgError` naming ``option`` unless a file can be written at ``path``:
    its folder exists and is writable, and ``path`` is not a folder."""
    path = Path(path)
    folder = path.parent
    if path.is_dir():
        raise JaxppgError(f"{option} {path}: is a folder; give a file name")
    if not folder.is_dir():
        raise JaxppgError(f"{option} {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise JaxppgError(f"{option} {path}: the folder {folder} is not writable")


@contextmanager
def _staged(*paths):
    """Temporary names beside each of ``paths`` for the caller to write; afterwards every one
    is renamed into place, and on any failure none of them is left (nor a temporary file)."""
    paths = [Path(p) for p in paths]
    for path in paths:
        check_output(path, "output")
    umask = os.umask(0)
    os.umask(umask)
    temporaries, placed = [], []
    try:
        for path in paths:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
            os.close(fd)
            temporaries.append(tmp)
        yield temporaries
        for tmp, path in zip(temporaries, paths):
            os.chmod(tmp, 0o666 & ~umask)     # mkstemp makes 0600; outputs get the usual mode
            os.replace(tmp, path)
            placed.append(path)
    except BaseException:
        for path in placed:
            path.unlink(missing_ok=True)
        raise
    finally:
        for tmp in temporaries:
            if os.path.exists(tmp):
                os.unlink(tmp)


def _exr(tmp, image):
    pixels = np.ascontiguousarray(image, dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": pixels}).write(tmp)


def _png(tmp, image, exposure=0.0):
    Image.fromarray(srgb_preview(image, exposure)).save(tmp, format="PNG")


def _json(tmp, data):
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, sort_keys=False)
        f.write("\n")


def write_render(exr_path, image, stats_path=None, stats=None):
    """A render's outputs: ``image`` as EXR at ``exr_path`` with its sRGB PNG preview beside it,
    and ``stats`` as JSON at ``stats_path`` if given; all of them or, on any failure, none."""
    exr_path = Path(exr_path)
    paths = [exr_path, exr_path.with_suffix(".png")] + ([stats_path] if stats_path else [])
    try:
        with _staged(*paths) as tmp:
            _exr(tmp[0], image)
            _png(tmp[1], image)
            if stats_path:
                _json(tmp[2], stats)
    except OSError as e:
        names = ", ".join(str(p) for p in paths)
        raise JaxppgError(f"{names}: could not be written ({e.strerror or e}); none was left") from None


def write_exr(path, image):
    """Write ``image[H, W, 3]`` as a ZIP-compressed scanline EXR with one RGB float32 layer."""
    with _staged(path) as (tmp,):
        _exr(tmp, image)


def read_exr(path):
    """The RGB channels of an EXR file as ``[H, W, 3]`` float32."""
    channels = OpenEXR.File(str(path)).channels()
    if "RGB" in channels:
        return np.asarray(channels["RGB"].pixels, np.float32)
    return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], axis=-1)


PREVIEW_ROWS = 256     # rows tonemapped at a time: the float64 temporaries stay small


def srgb_preview(image, exposure=0.0):
    """Linear RGB → 8-bit sRGB (clamped, IEC 61966-2-1 transfer curve), after 2^exposure."""
    image = np.asarray(image)
    out = np.empty(image.shape, np.uint8)
    for row in range(0, image.shape[0], PREVIEW_ROWS):
        x = np.clip(np.nan_to_num(image[row:row + PREVIEW_ROWS].astype(np.float64) * 2.0 ** exposure), 0.0, 1.0)
        srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
        out[row:row + PREVIEW_ROWS] = np.round(srgb * 255)
    return out


def write_png(path, image, exposure=0.0):
    with _staged(path) as (tmp,):
        _png(tmp, image, exposure)


def write_json(path, data):
    with _staged(path) as (tmp,):
        _json(tmp, data)
