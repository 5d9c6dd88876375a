"""Image files for ``bitmap`` textures, read as Mitsuba 3's RGB variants read them.

Every format becomes linear float32 ``[H, W, C]`` (C = 1 for grey images, else 3; alpha is
dropped), row 0 the image's top row. 8- and 16-bit formats (PNG, JPEG, BMP, TGA, PPM/PGM)
are sRGB-encoded and are decoded with the sRGB transfer curve unless ``raw``; OpenEXR and
Radiance RGBE (``.hdr``) hold linear values. As Mitsuba 3 does, an image narrower or lower
than 2 pixels is padded to 2 by repeating its last column or row, so that bilinear
interpolation has a cell.
"""
import os

import numpy as np
import OpenEXR
from PIL import Image

SRGB_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tga", ".ppm", ".pgm", ".pnm")
SUFFIXES = SRGB_SUFFIXES + (".exr", ".hdr", ".rgbe")


def srgb_to_linear(x):
    """The IEC 61966-2-1 sRGB decoding curve on values in [0, 1]."""
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4))


def read_image(path, raw=False) -> np.ndarray:
    """Linear ``[H, W, C]`` float32 pixels of the image file ``path`` (see the module
    docstring); ``raw`` keeps an sRGB file's encoded values. Raises ``ValueError`` for an
    unknown format or a file that does not decode."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"unsupported image format \"{suffix}\" (supported: "
                         f"{', '.join(SUFFIXES)})")
    if suffix == ".exr":
        pixels = _read_exr(path)
    elif suffix in (".hdr", ".rgbe"):
        pixels = _read_rgbe(path)
    else:
        pixels = _read_encoded(path, raw)
    if not np.all(np.isfinite(pixels)):
        raise ValueError("the image holds NaN or infinite values")
    height, width = pixels.shape[:2]
    return np.pad(pixels, ((0, max(0, 2 - height)), (0, max(0, 2 - width)), (0, 0)), mode="edge")


def _read_encoded(path, raw):
    """An 8- or 16-bit image through Pillow: grey (with or without alpha) → 1 channel, anything
    else → RGB; values / (2^bits − 1), sRGB-decoded unless ``raw``."""
    try:
        with Image.open(path) as image:
            image.load()
            grey = image.mode in ("1", "L", "LA", "I", "I;16", "I;16B", "I;16L")
            if image.mode in ("I", "I;16", "I;16B", "I;16L"):
                pixels = np.asarray(image, np.float64)[..., None] / 65535.0
            else:
                pixels = np.asarray(image.convert("L" if grey else "RGB"), np.float64) / 255.0
    except (OSError, SyntaxError, ValueError) as e:
        raise ValueError(f"cannot decode the image: {e}") from None
    pixels = pixels.reshape(pixels.shape[0], pixels.shape[1], -1)
    return (pixels if raw else srgb_to_linear(pixels)).astype(np.float32)


def _read_exr(path):
    """The first part of an EXR: its RGB(A) channels, or its one luminance channel Y."""
    try:
        channels = OpenEXR.File(str(path)).channels()
    except Exception as e:   # OpenEXR raises bare Exceptions for corrupt files
        raise ValueError(f"cannot read the EXR file: {e}") from None
    for name in ("RGB", "RGBA"):
        if name in channels:
            return np.asarray(channels[name].pixels, np.float32)[..., :3]
    if all(c in channels for c in "RGB"):
        return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], axis=-1)
    if "Y" in channels:
        return np.asarray(channels["Y"].pixels, np.float32)[..., None]
    raise ValueError(f"the EXR file has no R, G, B or Y channels (it has {', '.join(channels)})")


def _read_rgbe(path):
    """A Radiance RGBE file: header lines up to ``-Y height +X width``, then scanlines, flat
    or with per-channel run-length encoding; a pixel (r, g, b, e) is (r, g, b) · 2^(e − 136),
    0 where e = 0."""
    with open(path, "rb") as f:
        data = f.read()
    if not data.startswith(b"#?"):
        raise ValueError("not a Radiance RGBE file (no \"#?\" header)")
    end = data.find(b"\n\n")
    size_end = data.find(b"\n", end + 2)
    if end < 0 or size_end < 0:
        raise ValueError("the RGBE header is incomplete")
    header = data[:end].decode("latin-1")
    if "FORMAT=32-bit_rle_rgbe" not in header:
        raise ValueError("only RGBE files with FORMAT=32-bit_rle_rgbe are supported")
    tokens = data[end + 2:size_end].split()
    if len(tokens) != 4 or tokens[0] != b"-Y" or tokens[2] != b"+X":
        raise ValueError("the RGBE resolution line must read \"-Y height +X width\"")
    height, width = int(tokens[1]), int(tokens[3])
    body = np.frombuffer(data, np.uint8, offset=size_end + 1)
    rgbe = _rgbe_scanlines(body, height, width)
    scale = np.where(rgbe[..., 3] > 0, np.ldexp(1.0, rgbe[..., 3].astype(np.int32) - 136), 0.0)
    return (rgbe[..., :3] * scale[..., None]).astype(np.float32)


def _rgbe_scanlines(body, height, width):
    """``[H, W, 4]`` bytes of the RGBE pixel data ``body``."""
    if not 8 <= width <= 0x7FFF or body.size < 4 or body[0] != 2 or body[1] != 2 or body[2] & 0x80:
        if body.size < height * width * 4:
            raise ValueError("the RGBE pixel data is truncated")
        return body[:height * width * 4].reshape(height, width, 4)
    out = np.empty((height, 4, width), np.uint8)
    at = 0
    for y in range(height):
        if body[at:at + 2].tolist() != [2, 2] or (int(body[at + 2]) << 8 | int(body[at + 3])) != width:
            raise ValueError(f"RGBE scanline {y} has a bad run-length header")
        at += 4
        for channel in range(4):
            x = 0
            while x < width:
                if at >= body.size:
                    raise ValueError("the RGBE pixel data is truncated")
                count = int(body[at])
                if count > 128:
                    count -= 128
                    values, at = body[at + 1], at + 2
                else:
                    values, at = body[at + 1:at + 1 + count], at + 1 + count
                if count == 0 or x + count > width or np.size(values) not in (1, count):
                    raise ValueError(f"RGBE scanline {y} is corrupt")
                out[y, channel, x:x + count] = values
                x += count
    return out.transpose(0, 2, 1)
