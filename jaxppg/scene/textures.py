"""``<texture>`` elements: Mitsuba 3's ``bitmap`` and ``checkerboard`` → `texture.Texture`.

``bitmap``: ``filename`` (found by the scene's file resolver, read by `images.read_image`),
``filter_type`` (``bilinear`` or ``nearest``), ``wrap_mode`` (``repeat``, ``mirror``,
``clamp``), ``raw`` (keep an sRGB file's encoded values), ``to_uv``; ``format`` and ``accel``
choose Mitsuba's storage precision and GPU texture units, and change nothing here.
``checkerboard``: ``color0`` (0.4), ``color1`` (0.2), ``to_uv``. A 4×4 ``to_uv`` acts on
(u, v) through its x and y rows and columns and its translation, as Mitsuba 3 reduces it.
"""
import os

import numpy as np

from ..render.texture import BITMAP, CHECKERBOARD, WRAP_MODES, Texture
from . import images
from .xml import PROPERTY_TAGS, Properties

TYPES = ("bitmap", "checkerboard")
FILTERS = ("bilinear", "nearest")
FORMATS = ("auto", "variant", "float16", "fp16", "uint8")


def _uv_map(matrix):
    """The 2×3 map [A | b] of (u, v) from a ``to_uv`` 4×4 matrix."""
    return np.asarray(matrix, np.float64)[np.ix_([0, 1], [0, 1, 3])]


def _choice(props, name, allowed, default, error):
    value = props.get(name, "str", default)
    if value not in allowed:
        raise error(props.line_of(name), f"parameter '{name}'=\"{value}\" is invalid; it must "
                                         f"be one of {', '.join(allowed)}")
    return value


def load_texture(node, ctx, resolver) -> Texture:
    """The `Texture` of a ``<texture>`` element; a `SceneError` naming the file, line and
    element for anything unsupported, a missing or unreadable image included."""
    kind = node.attrs.get("type")
    if kind not in TYPES:
        raise ctx.error(node, f"unsupported texture type '{kind}' (supported: {', '.join(TYPES)})")
    for child in node.children:
        if child.tag not in PROPERTY_TAGS:
            raise ctx.error(child, f"a {kind} texture takes no <{child.tag}> (nested textures "
                                   "are not supported)")
    props = Properties(node, ctx)
    to_uv = _uv_map(props.transform("to_uv"))
    if kind == "checkerboard":
        colors = [props.get(name, "spectrum", default) for name, default in
                  (("color0", 0.4), ("color1", 0.2))]
        props.check_unused()
        rgb = [tuple(np.broadcast_to(np.asarray(c, np.float64), (3,)).tolist()) for c in colors]
        return Texture(CHECKERBOARD, to_uv=to_uv, color0=rgb[0], color1=rgb[1])
    nearest = _choice(props, "filter_type", FILTERS, "bilinear", ctx.error) == "nearest"
    wrap = _choice(props, "wrap_mode", WRAP_MODES, "repeat", ctx.error)
    _choice(props, "format", FORMATS, "auto", ctx.error)
    props.get("accel", "bool", True)
    pixels = read_image_parameter(props, ctx, resolver, raw=props.get("raw", "bool", False))
    props.check_unused()
    return Texture(BITMAP, to_uv=to_uv, pixels=pixels, nearest=nearest, wrap=wrap)


def read_image_parameter(props, ctx, resolver, raw=False):
    """The pixels (`images.read_image`) of the image file a plugin's ``filename`` names,
    found by the scene's file resolver; a `SceneError` at that parameter (or the plugin,
    when it is missing) for a missing, unfound or unreadable file."""
    filename = props.get("filename", "str")
    if filename is None:
        raise ctx.error(props.node, "missing parameter 'filename'")
    file = resolver.resolve(filename)
    where = props.line_of("filename")
    if not os.path.isfile(file):
        raise ctx.error(where, f"image file \"{filename}\" not found (looked in "
                               f"{resolver.describe()})")
    try:
        return images.read_image(file, raw=raw)
    except (OSError, ValueError) as e:
        raise ctx.error(where, f"cannot read image file \"{file}\": {e}") from None
