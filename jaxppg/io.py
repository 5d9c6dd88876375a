"""Image and stats output: EXR (RGB float32, OpenEXR), an sRGB PNG preview, stats JSON.

Every file is written under a temporary name in the target folder and renamed into place,
so an interrupted run never leaves a half-written output.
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


@contextmanager
def _atomic(path, suffix):
    path = Path(path)
    if not path.parent.is_dir():
        raise JaxppgError(f"{path}: the folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~umask)     # mkstemp makes 0600; outputs get the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_exr(path, image):
    """Write ``image[H, W, 3]`` as a ZIP-compressed scanline EXR with one RGB float32 layer."""
    pixels = np.ascontiguousarray(image, dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with _atomic(path, ".exr") as tmp:
        OpenEXR.File(header, {"RGB": pixels}).write(tmp)


def read_exr(path):
    """The RGB channels of an EXR file as ``[H, W, 3]`` float32."""
    channels = OpenEXR.File(str(path)).channels()
    if "RGB" in channels:
        return np.asarray(channels["RGB"].pixels, np.float32)
    return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], axis=-1)


def srgb_preview(image, exposure=0.0):
    """Linear RGB → 8-bit sRGB (clamped, IEC 61966-2-1 transfer curve), after 2^exposure."""
    x = np.clip(np.nan_to_num(np.asarray(image, np.float64) * 2.0 ** exposure), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def write_png(path, image, exposure=0.0):
    with _atomic(path, ".png") as tmp:
        Image.fromarray(srgb_preview(image, exposure)).save(tmp, format="PNG")


def write_json(path, data):
    with _atomic(path, ".json") as tmp:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2, sort_keys=False)
            f.write("\n")
