"""Textures: Mitsuba 3's ``bitmap`` and ``checkerboard`` on a BSDF's colour parameters.

A texture is looked up at the hit point's uv, first mapped by its ``to_uv`` affine map
(u', v') = A (u, v) + b:

- ``checkerboard``: ``color0`` where the fractional parts of u' and v' are both above 1/2 or
  both not, else ``color1``;
- ``bitmap``: texel (i, j) covers [i, i + 1) / W × [j, j + 1) / H, row j = 0 the image's top.
  ``nearest`` takes texel (⌊u' W⌋, ⌊v' H⌋); ``bilinear`` blends the four texels around
  (u' W − ½, v' H − ½) with the fractional parts as weights. Indices outside the image wrap
  per ``wrap_mode``: ``repeat`` (i mod W), ``mirror`` (the image reflected at its edges)
  or ``clamp``.

A scalar parameter (a roughness, an opacity) reads a texture as Mitsuba 3's ``eval_1``: a
bitmap's luminance, a checkerboard's colour as its channel mean, with the two colours trading
places (``color1`` where the fractional parts are both above 1/2 or both not), as Mitsuba
3.9's checkerboard ``eval_1`` selects them.

`Texture` is the host-side description; `pack` lays out every texture of a scene in one
device table (`Textures`) and `apply` replaces the gathered material rows of textured
parameters by their lookups.
"""
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import backend

BITMAP, CHECKERBOARD = 0, 1
WRAP_MODES = ("repeat", "mirror", "clamp")
# the material rows a texture can replace, in the order of `Textures.slots`: colours, then
# scalars with the range Mitsuba 3 clamps them to (a roughness's floor, an opacity's [0, 1])
SLOTS = ("reflectance", "transmittance", "diffuse", "alpha", "opacity")
SCALAR_RANGE = {"alpha": (1e-4, np.inf), "opacity": (0.0, 1.0)}
LUMINANCE = (0.212671, 0.715160, 0.072169)


@dataclass(eq=False)
class Texture:
    """A texture on the host: ``to_uv`` as a 2×3 matrix [A | b]; a bitmap's linear ``pixels``
    ``[H, W, C]`` (C = 1 or 3), ``nearest`` filtering and ``wrap`` mode; a checkerboard's
    ``color0`` and ``color1``. ``mean`` is Mitsuba's ``Texture::mean``: a bitmap's mean texel
    luminance, the mean of the checkerboard's two colours' channel means."""
    kind: int
    to_uv: np.ndarray = field(default_factory=lambda: np.eye(2, 3))
    pixels: np.ndarray | None = None
    nearest: bool = False
    wrap: str = "repeat"
    color0: tuple = (0.4, 0.4, 0.4)
    color1: tuple = (0.2, 0.2, 0.2)

    @property
    def mean(self) -> float:
        if self.kind == CHECKERBOARD:
            return 0.5 * (float(np.mean(self.color0)) + float(np.mean(self.color1)))
        rgb = self.pixels if self.pixels.shape[2] == 3 else np.repeat(self.pixels, 3, axis=2)
        return float(np.mean(rgb.astype(np.float64) @ np.array(LUMINANCE)))


class Textures(NamedTuple):
    """All textures of a scene on the device (K textures, M materials)."""
    slots: jnp.ndarray    # int32 [5, M]: texture of each material's `SLOTS` row, −1 for none
    kind: jnp.ndarray     # int32 [K]
    to_uv: jnp.ndarray    # float32 [6, K]: a11 a12 b1 a21 a22 b2
    size: jnp.ndarray     # int32 [2, K]: a bitmap's width and height
    offset: jnp.ndarray   # int32 [K]: its first texel in ``texels``
    nearest: jnp.ndarray  # bool [K]
    wrap: jnp.ndarray     # int32 [K], index into `WRAP_MODES`
    colors: jnp.ndarray   # float32 [6, K]: a checkerboard's color0 and color1
    texels: jnp.ndarray   # float32 [3, P]: every bitmap's texels, row-major


def pack(materials) -> Textures | None:
    """The device table of the textures used by ``materials`` (host `bsdf.Material` objects,
    whose ``textures`` pair slot names with textures), or None when none is textured."""
    textures, slots = [], np.full((len(SLOTS), len(materials)), -1, np.int32)
    for m, material in enumerate(materials):
        for name, texture in material.textures:
            if not any(t is texture for t in textures):
                textures.append(texture)
            slots[SLOTS.index(name), m] = next(i for i, t in enumerate(textures) if t is texture)
    if not textures:
        return None
    bitmaps = [t.pixels if t.kind == BITMAP else np.zeros((1, 1, 3)) for t in textures]
    rgb = [np.broadcast_to(b, b.shape[:2] + (3,)).reshape(-1, 3) for b in bitmaps]
    offsets = np.cumsum([0] + [len(r) for r in rgb[:-1]])
    return Textures(
        slots=jnp.asarray(slots),
        kind=jnp.asarray(np.array([t.kind for t in textures], np.int32)),
        to_uv=jnp.asarray(np.array([t.to_uv.reshape(6) for t in textures], np.float32).T),
        size=jnp.asarray(np.array([b.shape[1::-1] for b in bitmaps], np.int32).T),
        offset=jnp.asarray(offsets.astype(np.int32)),
        nearest=jnp.asarray(np.array([t.nearest for t in textures], bool)),
        wrap=jnp.asarray(np.array([WRAP_MODES.index(t.wrap) for t in textures], np.int32)),
        colors=jnp.asarray(np.array([t.color0 + t.color1 for t in textures], np.float32).T),
        texels=jnp.asarray(np.concatenate(rgb).astype(np.float32).T))


def _wrap(i, n, mode):
    """Texel index ``i`` folded into [0, n) by wrap mode ``mode`` (`WRAP_MODES`)."""
    repeat = jnp.mod(i, n)
    period = jnp.mod(i, 2 * n)
    mirror = jnp.where(period >= n, 2 * n - 1 - period, period)
    return jnp.where(mode == 0, repeat, jnp.where(mode == 1, mirror, jnp.clip(i, 0, n - 1)))


def evaluate(t: Textures, tid, uv):
    """``[3, N]``: textures ``tid [N]`` (≥ 0) at ``uv [2, N]`` (see the module docstring)."""
    first, colors, bitmap, checker = _lookups(t, tid, uv)
    return jnp.where(checker, jnp.where(first, colors[:3], colors[3:]), bitmap)


def evaluate_1(t: Textures, tid, uv):
    """``[N]``: textures ``tid [N]`` at ``uv [2, N]`` as scalars (Mitsuba's ``eval_1``, see
    the module docstring)."""
    first, colors, bitmap, checker = _lookups(t, tid, uv)
    means = jnp.mean(colors.reshape(2, 3, -1), axis=1)
    luminance = sum(w * c for w, c in zip(LUMINANCE, bitmap))
    return jnp.where(checker, jnp.where(first, means[1], means[0]), luminance)


def _lookups(t: Textures, tid, uv):
    """``(first, colors [6, N], bitmap [3, N], checker)``: where a checkerboard's ``color0``
    is seen (as `evaluate` selects), both colours, the bilinear or nearest bitmap lookup, and
    which textures are checkerboards."""
    a = backend.take(t.to_uv, tid)
    u = a[0] * uv[0] + a[1] * uv[1] + a[2]
    v = a[3] * uv[0] + a[4] * uv[1] + a[5]
    above_u, above_v = (u - jnp.floor(u)) > 0.5, (v - jnp.floor(v)) > 0.5
    colors = backend.take(t.colors, tid)

    width, height = backend.take(t.size, tid)
    nearest, wrap, offset = (backend.take(a, tid) for a in (t.nearest, t.wrap, t.offset))
    shift = jnp.where(nearest, 0.0, 0.5)
    x, y = u * width - shift, v * height - shift
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = jnp.where(nearest, 0.0, x - x0), jnp.where(nearest, 0.0, y - y0)
    i0, j0 = x0.astype(jnp.int32), y0.astype(jnp.int32)

    def texel(di, dj):
        i, j = _wrap(i0 + di, width, wrap), _wrap(j0 + dj, height, wrap)
        return backend.take(t.texels, offset + j * width + i)
    bitmap = ((1 - fx) * (1 - fy) * texel(0, 0) + fx * (1 - fy) * texel(1, 0)
              + (1 - fx) * fy * texel(0, 1) + fx * fy * texel(1, 1))
    return above_u == above_v, colors, bitmap, backend.take(t.kind, tid) == CHECKERBOARD


def uv_at(uvs, prim, b1, b2):
    """``[2, N]``: the uv at barycentrics ``(b1, b2)`` of triangles ``prim``, ``uvs`` the
    ``[6, T]`` corner uvs (u0 v0 u1 v1 u2 v2) of every triangle."""
    c = backend.take(uvs, prim)
    b0 = 1.0 - b1 - b2
    return jnp.stack([b0 * c[0] + b1 * c[2] + b2 * c[4], b0 * c[1] + b1 * c[3] + b2 * c[5]])


def apply(t: Textures, g, uv, tint):
    """The gathered materials ``g`` (`bsdf.gather`) with each textured row replaced by its
    lookup at ``uv``; ``tint(g, rho)`` turns a plastic's diffuse reflectance ρ_d into the
    ``diffuse`` row it holds (`bsdf.plastic_tint`); scalar rows are clamped to
    `SCALAR_RANGE`. A row that no lane textures is not looked up (checked at run time)."""
    slots = backend.take(t.slots, g.index)
    rows = {}
    for k, name in enumerate(SLOTS):
        if getattr(g, name) is None:       # no mask in the scene: no opacity row
            continue

        def looked_up(g, uv, tid, name=name):
            tid_ok = jnp.maximum(tid, 0)
            if name in SCALAR_RANGE:
                value = jnp.clip(evaluate_1(t, tid_ok, uv), *SCALAR_RANGE[name])
            else:
                value = evaluate(t, tid_ok, uv)
            value = tint(g, value) if name == "diffuse" else value
            return jnp.where(tid >= 0, value, getattr(g, name))
        rows[name] = jax.lax.cond(jnp.any(slots[k] >= 0), looked_up,
                                  lambda g, *_, name=name: getattr(g, name), g, uv, slots[k])
    return g._replace(**rows)
