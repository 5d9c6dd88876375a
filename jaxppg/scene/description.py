"""``load_description``: a Mitsuba 3 scene file → host-side arrays (:class:`SceneDescription`).

The supported subset, with Mitsuba 3's names, defaults and meaning:

- shapes ``rectangle``, ``cube``, ``obj``, ``ply``, ``serialized`` (``filename`` found by the
  scene's file resolver, see `document`; ``shape_index``; ``face_normals``, ``flip_normals``,
  ``flip_tex_coords``, ``to_world``), a ``<bsdf>``
  or ``<ref id>`` each (default: ``diffuse`` with reflectance 0.5, or a black one on an
  emitting shape, as in Mitsuba 3), optionally ``<emitter type="area">``;
- BSDFs built by ``jaxppg.render.bsdf.make_material``;
- one environment, ``<emitter type="constant">`` (``radiance``, default 1) or ``envmap``
  (``filename`` of a latitude-longitude image read by `images.read_image`, ``scale`` 1,
  ``to_world`` a rotation, ``mis_compensation`` false), and any number of delta lights:
  ``point`` (``intensity`` 1, ``position`` or ``to_world``), ``spot`` (``intensity`` 1,
  ``to_world``, ``cutoff_angle`` 20°, ``beam_width`` 3/4 of the cutoff) and ``directional``
  (``irradiance`` 1, ``direction`` or ``to_world``, emitting along its +z);
- sensor ``perspective`` (``fov`` with ``fov_axis``, or ``focal_length``; ``near_clip``,
  ``far_clip``, ``to_world``; ``focus_distance``, ``shutter_open`` and ``shutter_close``,
  which Mitsuba's pinhole camera reads and does not use) with film ``hdrfilm`` (``width``
  768, ``height`` 576; ``rfilter`` ``box``, ``tent`` (``radius`` 1) or ``gaussian``
  (``stddev`` 0.5, the default), see `jaxppg.render.camera.PixelFilter`) and sampler
  ``independent`` (``sample_count`` 4);
- integrators ``path`` (``max_depth`` −1, ``rr_depth`` 5, ``hide_emitters`` false),
  ``volpath`` (the same three) and ``guided_path`` (parameters kept as given);
- media ``homogeneous`` that only absorb (``albedo`` 0; ``sigma_t`` 1 and ``scale`` 1, where
  ``sigma_t`` is a float, a uniform spectrum or an rgb in [0, 1], as Mitsuba 3's RGB variants
  require; ``sample_emitters`` and ``has_spectral_extinction`` true), top-level with an ``id``
  or nested, as a shape's ``interior``/``exterior`` (``<ref name=... id=...>`` or
  ``<medium name=...>``) or the sensor's; ``volpath`` renders them (`MediaDescription`).
  The ``path`` and ``guided_path`` integrators ignore media, as Mitsuba 3's ``path`` does
  (with a warning); ``volpath`` refuses scattering media and the BSDFs with a null lobe
  (``thindielectric``, ``mask``), through which its shadow rays pass.

Anything else raises :class:`jaxppg.errors.SceneError` naming ``file:line: <element>``;
harmless substitutions (a pixel filter with negative lobes, another sampler) are warnings,
one line per kind for the whole load. What the renderer cannot hold is refused the same way:
a number beyond float32 (an integer parameter beyond 32 bits), a corrupt mesh file or one
without faces, a vertex or the camera beyond ``shapes.WORLD_LIMIT``, a film beyond 2^31 − 1
pixels, and, as in Mitsuba 3, a sensor ``to_world`` that scales (it may only rotate, mirror
and translate).
"""
import math
import os
from dataclasses import dataclass, field

import numpy as np

from ..render import analytic
from ..render.bsdf import make_material
from ..render.camera import PixelFilter
from . import ply, serialized, shapes, spectra, transform
from .textures import load_texture, read_image_parameter
from .document import read_document
from .xml import PROPERTY_TAGS, Context, Properties, parse_float


ANALYTIC = ("sphere", "disk")
# sRGB of the flat spectrum of value 1: the row sums of the XYZ → linear sRGB matrix
# (IEC 61966-2-1), what Mitsuba 3's RGB variants give a uniform emitter spectrum
UNIFORM_SPECTRUM_RGB = spectra.XYZ_TO_SRGB.sum(axis=1)
# Mitsuba 3's reconstruction filters that jaxppg renders with the box
NEGATIVE_LOBED_FILTERS = ("lanczos", "mitchell", "catmullrom")
# mesh file readers by shape type (``serialized`` also takes a ``shape_index``)
MESH_FILES = {"obj": shapes.read_obj, "ply": ply.read_ply, "serialized": serialized.read_serialized}


@dataclass
class CameraDescription:
    """Perspective camera: ``to_world`` maps camera space (+z forward, +y up, +x to the
    image's left) to world space; ``fov_x_degrees`` is the horizontal field of view;
    ``pixel_filter`` is the film's ``rfilter``."""
    to_world: np.ndarray
    fov_x_degrees: float
    width: int
    height: int
    pixel_filter: PixelFilter


@dataclass
class IntegratorDescription:
    type: str
    params: dict


@dataclass
class DeltaLightDescription:
    """A ``point``, ``spot`` or ``directional`` emitter: ``intensity`` [3] is the radiant
    intensity I (point, spot) or the irradiance E (directional), float64 as given;
    ``to_world`` [4, 4] places a point or spot light at its translation, aims a spot's cone
    along its +z and a directional light's emission along its +z (`jaxppg.render.lights`
    reads them as Mitsuba 3 does); ``cutoff_angle`` and ``beam_width`` in degrees, spot only."""
    kind: str
    intensity: np.ndarray
    to_world: np.ndarray
    cutoff_angle: float | None = None
    beam_width: float | None = None


@dataclass
class EnvMapDescription:
    """An ``envmap`` emitter: its image's linear ``pixels`` [H, W, C] float32 (C = 1 or 3, as
    `images.read_image` gives them), ``scale``, ``to_world`` [4, 4] (a rotation, mirrored or
    not) and ``mis_compensation``; `jaxppg.render.envmap` reads them as Mitsuba 3 does."""
    pixels: np.ndarray
    scale: float
    to_world: np.ndarray
    mis_compensation: bool = False


@dataclass
class MediaDescription:
    """The absorbing media that a ``volpath`` scene's shapes and sensor are in:
    ``sigma_t`` [M, 3] the extinction σ_t · scale of each; ``triangles`` [T, 2] and
    ``analytic`` [A, 2] (int32) the indices of the interior and exterior medium of each
    triangle's and analytic shape's shape (−1: none given, vacuum); ``sensor`` the medium
    the camera is in (`jaxppg.render.media` renders them)."""
    sigma_t: np.ndarray
    triangles: np.ndarray
    analytic: np.ndarray
    sensor: int = -1


@dataclass
class SceneDescription:
    """World-space triangles ([T, 3] float32 each), materials, emitters (radiance as given,
    float64: ``area_radiance`` [E, 3], ``delta_lights``, and at most one environment:
    ``env_radiance`` [3] of a constant one or ``env_map``), camera and settings.

    The geometric normal of triangle i is ``normalize((p1 − p0) × (p2 − p0))`` (Mitsuba's
    ``si.n``, ``flip_normals`` included); ``n0..n2`` are unit shading normals; ``uv``
    [T, 3, 2] the corners' texture coordinates; an area emitter emits along the
    +shading-normal side only. ``analytic`` lists the spheres and disks as
    ``(kind, to_world, flip_normals, material, emitter)`` (`render.analytic`). ``media`` is
    None unless ``volpath`` renders media.
    """
    path: str
    p0: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    n0: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    uv: np.ndarray
    material: np.ndarray
    emitter: np.ndarray
    bsdfs: list
    area_radiance: np.ndarray
    env_radiance: np.ndarray | None
    camera: CameraDescription
    spp: int
    integrator: IntegratorDescription
    delta_lights: list = field(default_factory=list)   # [DeltaLightDescription]
    analytic: list = field(default_factory=list)
    env_map: EnvMapDescription | None = None
    media: MediaDescription | None = None


DELTA_LIGHTS = ("point", "spot", "directional")


def load_description(path, **defaults) -> SceneDescription:
    """Load the Mitsuba 3 scene file ``path`` (with the files it includes).

    ``defaults`` override the scene's ``<default name=... value=...>`` parameters, e.g.
    ``load_description("cbox.xml", spp=64)``; a name the scene does not declare is an error.
    """
    ctx = Context(str(path))
    try:
        return _Loader(ctx, defaults).load()
    finally:
        ctx.flush_warnings()


def horizontal_fov(fov, axis, aspect):
    """Mitsuba 3's ``parse_fov``: the x field of view (degrees) for ``fov`` along ``axis``
    (x, y, diagonal, smaller, larger) on a film of ``aspect`` = width / height."""
    if axis == "smaller":
        axis = "y" if aspect > 1 else "x"
    elif axis == "larger":
        axis = "x" if aspect > 1 else "y"
    half = math.tan(math.radians(fov) / 2)
    if axis == "y":
        return math.degrees(2 * math.atan(half * aspect))
    if axis == "diagonal":
        return math.degrees(2 * math.atan(half / math.sqrt(1 + 1 / aspect ** 2)))
    return fov


# Pixels are numbered with int32 on the device.
MAX_PIXELS = 2 ** 31 - 1


def focal_length_fov(millimetres):
    """Mitsuba 3's diagonal field of view (degrees) of a lens on a 36×24 mm film."""
    return math.degrees(2 * math.atan(math.hypot(36, 24) / (2 * millimetres)))


def _declaration(node) -> bool:
    """Whether a top-level ``node`` only declares, by its id, what a ``<ref>`` elsewhere
    uses, as Mitsuba 3 reads it: an area emitter (attached to the shapes that reference it),
    a sensor's film or sampler."""
    if "id" not in node.attrs:
        return False
    return node.tag in ("film", "sampler") or (node.tag == "emitter"
                                               and node.attrs.get("type") == "area")


class _Loader:
    def __init__(self, ctx, defaults):
        self.path, self.ctx = ctx.path, ctx
        self.root, self.resolver = read_document(self.path, defaults, self.ctx)
        self.ids = {}
        self._collect_ids(self.root)
        self.materials = {}      # id(node) -> Material
        self.textures = {}       # id(node) -> Texture
        self.building = set()
        self.bsdfs, self.bsdf_index = [], {}   # material list and id(node) -> index
        self.tris, self.material, self.emitter, self.area_radiance = [], [], [], []
        self.analytic = []       # (kind, to_world, flip_normals, material, emitter)
        self.parsed_media = {}   # id(node) -> (sigma_t [3], SceneError refusing it or None)
        self.media, self.medium_index = [], {}   # used media (node, sigma_t, refusal), id -> index
        self.shape_media, self.analytic_media = [], []   # (interior, exterior) per triangle / shape
        self.sensor_medium, self.sensor_near = -1, None   # medium index; (near_clip, element)

    def error(self, node, message):
        return self.ctx.error(node, message)

    def _collect_ids(self, node):
        for child in node.children:
            if "id" in child.attrs and child.tag not in PROPERTY_TAGS and child.tag != "ref":
                name = child.attrs["id"]
                if name in self.ids:
                    raise self.error(child, f"duplicate id \"{name}\" (first defined at "
                                            f"{self.ids[name].where()})")
                self.ids[name] = child
            self._collect_ids(child)

    def _check_attrs(self, node, allowed=("type", "id", "name")):
        for k in node.attrs:
            if k not in allowed:
                raise self.error(node, f"unexpected attribute \"{k}\"")
        if "type" in allowed and "type" not in node.attrs:
            raise self.error(node, "missing attribute \"type\"")

    def _resolve(self, ref, expected=("bsdf",)):
        self._check_attrs(ref, ("id", "name"))
        if "id" not in ref.attrs:
            raise self.error(ref, "missing attribute \"id\"")
        target = self.ids.get(ref.attrs["id"])
        if target is None:
            raise self.error(ref, f"reference to an undefined id \"{ref.attrs['id']}\"")
        if target.tag not in expected:
            raise self.error(ref, f"id \"{ref.attrs['id']}\" is a {target.describe()} (at "
                                  f"{target.where()}), expected a "
                                  f"{' or '.join(f'<{e}>' for e in expected)}")
        return target

    def _unsupported_child(self, child):
        if child.tag == "texture":
            return self.error(child, "a texture is supported only on a BSDF's colour parameters "
                                     "(use an rgb or float value here)")
        return self.error(child, f"unsupported element <{child.tag}> here")

    # --- BSDFs --------------------------------------------------------------------------
    def _material(self, node):
        key = id(node)
        if key in self.materials:
            return self.materials[key]
        if key in self.building:
            raise self.error(node, "circular BSDF reference")
        self.building.add(key)
        self._check_attrs(node)
        props = Properties(node, self.ctx)
        nested, textures = [], {}
        for child in node.children:
            if child.tag in PROPERTY_TAGS:
                continue
            target = self._resolve(child, ("bsdf", "texture")) if child.tag == "ref" else child
            if target.tag == "bsdf":
                nested.append(self._material(target))
            elif target.tag == "texture":
                name = child.attrs.get("name")
                if not name:
                    raise self.error(child, "a texture parameter needs a \"name\" attribute")
                if name in props or name in textures:
                    raise self.error(child, f"parameter '{name}' is given twice")
                textures[name] = (self._texture(target), child)
            else:
                raise self._unsupported_child(child)
        try:
            material = make_material(node.attrs["type"],
                                     {**props.raw(), **{k: t for k, (t, _) in textures.items()}},
                                     nested)
        except ValueError as e:
            places = {**{n: props.line_of(n) for n in props.values},
                      **{n: child for n, (_, child) in textures.items()}}
            where = next((at for n, at in places.items() if f"'{n}'" in str(e)), node)
            raise self.error(where, str(e)) from None
        self.building.discard(key)
        self.materials[key] = material
        return material

    def _texture(self, node):
        key = id(node)
        if key not in self.textures:
            self._check_attrs(node)
            self.textures[key] = load_texture(node, self.ctx, self.resolver)
        return self.textures[key]

    def _index(self, node, emitting=False):
        """Index into ``bsdfs`` of the material of ``node``. ``None`` is Mitsuba 3's default:
        diffuse 0.5, except that an emitting shape without a BSDF reflects nothing."""
        key = ("default", emitting) if node is None else id(node)
        if key not in self.bsdf_index:
            if node is None:
                material = make_material("diffuse", {"reflectance": 0.0} if emitting else {}, [])
            else:
                material = self._material(node)
            self.bsdf_index[key] = len(self.bsdfs)
            self.bsdfs.append(material)
        return self.bsdf_index[key]

    # --- shapes and emitters ------------------------------------------------------------
    def _radiance(self, node, props, name="radiance"):
        """An emitter's colour: an ``<rgb>`` or ``<float>`` as given; a ``<spectrum>`` as
        Mitsuba 3's RGB variants read it for an emitter: one value v as v · M_XYZ→sRGB (1, 1, 1)
        (a flat spectrum is not white in sRGB, whose white point is D65), wavelength:value
        samples by `spectra.SampledSpectrum.emitted` (no D65, negative channels clamped)."""
        value = props.get(name, "spectrum", 1.0)
        rgb = np.broadcast_to(np.asarray(value, np.float64), (3,))
        if name in props and props.line_of(name).tag == "spectrum":
            rgb = value.emitted() if isinstance(value, tuple) else rgb * UNIFORM_SPECTRUM_RGB
        if np.any(rgb < 0):
            raise self.error(props.line_of(name), f"'{name}' must not be negative, got {value}")
        return rgb

    def _shape(self, node):
        self._check_attrs(node)
        kind = node.attrs["type"]
        props = Properties(node, self.ctx)
        bsdf_nodes, emitters, media = [], [], []
        for child in node.children:
            if child.tag in PROPERTY_TAGS:
                continue
            target = (self._resolve(child, ("bsdf", "medium", "emitter")) if child.tag == "ref"
                      else child)
            if target.tag == "bsdf":
                bsdf_nodes.append(target)
            elif target.tag == "medium":
                media.append((child, target))
            elif target.tag == "emitter":
                emitters.append(target)
            else:
                raise self._unsupported_child(child)
        if len(bsdf_nodes) > 1:
            raise self.error(bsdf_nodes[1], "a shape takes at most one BSDF")
        if len(emitters) > 1:
            raise self.error(emitters[1], "a shape takes at most one emitter")
        if kind in ANALYTIC:
            shape = self._analytic(node, kind, props)
            area = analytic.describe(*shape)[4]
        else:
            tris = self._triangles(node, kind, props)
            area = tris.areas().sum()
            if not len(tris) and not emitters:
                self.ctx.warn(node, "the shape has no triangles")
        emitter_index = -1
        if emitters:
            emitter_index = self._area_emitter(emitters[0], area)
        bsdf = self._index(bsdf_nodes[0] if bsdf_nodes else None, emitting=bool(emitters))
        sides = self._shape_media(media)
        if kind in ANALYTIC:
            self.analytic.append(shape + (bsdf, emitter_index))
            self.analytic_media.append(sides)
            return
        self.tris.append(tris)
        self.shape_media.append(np.tile(np.array(sides, np.int32), (len(tris), 1)))
        self.material.append(np.full(len(tris), bsdf, np.int32))
        self.emitter.append(np.full(len(tris), emitter_index, np.int32))

    # --- media ----------------------------------------------------------------------------
    def _shape_media(self, children):
        """``(interior, exterior)`` medium indices (−1: none) of a shape's medium ``children``,
        each ``(element, <medium>)``: a nested medium or a ``<ref>``, named by its side."""
        sides = {}
        for child, target in children:
            name = child.attrs.get("name")
            if name not in ("interior", "exterior"):
                raise self.error(child, "a shape's medium needs name=\"interior\" or "
                                        "name=\"exterior\"")
            if name in sides:
                raise self.error(child, f"a shape takes at most one {name} medium")
            sides[name] = self._medium_index(target)
        return sides.get("interior", -1), sides.get("exterior", -1)

    def _medium_index(self, node):
        """The index of the ``<medium>`` ``node`` among the media in use."""
        key = id(node)
        if key not in self.medium_index:
            self.medium_index[key] = len(self.media)
            self.media.append((node, *self._medium(node)))
        return self.medium_index[key]

    def _medium(self, node):
        """``(sigma_t [3], refusal)`` of a ``<medium>``: a ``homogeneous`` one's σ_t · scale,
        with Mitsuba 3's parameters and defaults, and the `SceneError` that ``volpath`` raises
        for a medium it cannot render (one that scatters, another type, a phase function or a
        volume), else None. The other integrators ignore media, so that error waits."""
        key = id(node)
        if key in self.parsed_media:
            return self.parsed_media[key]
        self._check_attrs(node)
        kind = node.attrs["type"]
        refusal = None
        if kind != "homogeneous":
            refusal = self.error(node, f"unsupported medium type '{kind}' (only 'homogeneous' "
                                       "media that absorb, albedo 0)")
            self.parsed_media[key] = None, refusal
            return None, refusal
        for child in node.children:
            if child.tag == "phase":
                refusal = refusal or self.error(child, "a phase function belongs to a scattering "
                                                       "medium; jaxppg renders absorbing media "
                                                       "only (albedo 0), without one")
            elif child.tag == "volume":
                refusal = refusal or self.error(child, "a volume (spatially varying sigma_t or "
                                                       "albedo) is not supported: give a float, "
                                                       "spectrum or rgb")
            elif child.tag not in PROPERTY_TAGS:
                raise self._unsupported_child(child)
        props = Properties(node, self.ctx)
        sigma_t = self._medium_colour(props, "sigma_t", 1.0)
        albedo = self._medium_colour(props, "albedo", 0.75)
        scale = props.get("scale", "float", 1.0)
        if scale < 0:
            raise self.error(props.line_of("scale"), f"'scale' must not be negative, got {scale}")
        props.get("sample_emitters", "bool", True)   # NEE at scattering events: none here
        spectral = props.get("has_spectral_extinction", "bool", True)
        props.check_unused()
        extinction = sigma_t * scale
        if refusal is None and np.any(albedo != 0):
            given = "albedo" in props
            refusal = self.error(props.line_of("albedo"), "the medium scatters (albedo "
                                 f"{tuple(albedo) if given else '0.75, the default'}); jaxppg "
                                 "renders absorbing media only: give albedo 0")
        if refusal is None and not spectral and np.ptp(extinction) > 0:
            refusal = self.error(props.line_of("has_spectral_extinction"),
                                 "has_spectral_extinction false with a coloured sigma_t: "
                                 "Mitsuba 3's volpath then averages the channels' "
                                 "transmittances along each path, which jaxppg does not "
                                 "render (give a grey sigma_t, or leave it true)")
        self.parsed_media[key] = extinction, refusal
        return extinction, refusal

    def _medium_colour(self, props, name, default):
        """A medium's ``sigma_t`` or ``albedo`` [3]: a float or uniform spectrum (every channel,
        not negative) or an rgb in [0, 1] (Mitsuba 3's RGB variants refuse others)."""
        value = props.get(name, "spectrum", default)
        rgb = np.broadcast_to(np.asarray(value, np.float64), (3,))
        where = props.line_of(name)
        if name in props and where.tag == "rgb" and not np.all((rgb >= 0) & (rgb <= 1)):
            raise self.error(where, f"'{name}' as an rgb must lie in [0, 1], as in Mitsuba 3's "
                                    f"RGB variants, got {value} (use 'scale' for denser media)")
        if np.any(rgb < 0):
            raise self.error(where, f"'{name}' must not be negative, got {value}")
        return rgb

    def _media(self, integrator, node):
        """The `MediaDescription` of the media in use under ``volpath`` (None without any);
        the integrator element ``node`` is named where ``volpath`` meets what it cannot render."""
        if integrator.type == "volpath":
            null = next((m for m in self.bsdfs if m.kind == "thindielectric" or m.masked), None)
            if null is not None:
                name = "mask" if null.masked else null.kind
                raise self.error(node, f"volpath with a '{name}' BSDF is not supported: Mitsuba "
                                       "3's volpath passes shadow rays through its null lobe and "
                                       "does not count that lobe's events as path depth (use "
                                       "the path integrator)")
        if not self.media:
            return None
        if integrator.type != "volpath":
            self.ctx.warn(self.media[0][0], f"the '{integrator.type}' integrator ignores media, "
                                            "as Mitsuba 3's 'path' does: the scene renders "
                                            "without them (integrator 'volpath' renders them)")
            return None
        for medium, sigma_t, refusal in self.media:
            if refusal is not None:
                raise refusal
            if np.any(sigma_t == 0):
                self.ctx.warn(medium, "sigma_t is 0 in a channel: a path that escapes from this "
                                      "medium to the environment keeps that channel, where "
                                      "Mitsuba 3's volpath gives NaN (0 · ∞)",
                              kind="media with a channel of sigma_t 0")
        if integrator.params["hide_emitters"] and self.sensor_medium >= 0:
            raise self.error(node, "hide_emitters with the sensor inside a medium is not "
                                   "supported (Mitsuba 3's volpath attenuates a camera ray only "
                                   "up to the first emitter it hides)")
        if self.sensor_medium >= 0:
            near, where = self.sensor_near
            depth = float(np.max(self.media[self.sensor_medium][1])) * near
            if depth > 1e-4:
                self.ctx.warn(where, "the sensor is inside a medium: jaxppg attenuates camera "
                                     "rays from the camera, Mitsuba 3 from its near_clip plane "
                                     f"({near:g} away), which makes Mitsuba's image up to "
                                     f"{math.expm1(depth):.2%} brighter")
        return MediaDescription(
            sigma_t=np.array([m[1] for m in self.media], np.float64),
            triangles=np.concatenate(self.shape_media or [np.zeros((0, 2), np.int32)]),
            analytic=np.array(self.analytic_media, np.int32).reshape(-1, 2),
            sensor=self.sensor_medium)

    def _area_emitter(self, em, area):
        """The index into ``area_radiance`` of the area emitter ``em`` of a shape of ``area``."""
        self._check_attrs(em)
        if em.attrs["type"] != "area":
            raise self.error(em, f"unsupported emitter type '{em.attrs['type']}' inside a "
                                 "shape (only 'area')")
        for child in em.children:
            if child.tag not in PROPERTY_TAGS:
                raise self._unsupported_child(child)
        em_props = Properties(em, self.ctx)
        radiance = self._radiance(em, em_props)
        em_props.check_unused()
        if not area > 0:
            raise self.error(em, "the emitting shape has zero area")
        self.area_radiance.append(radiance)
        return len(self.area_radiance) - 1

    def _analytic(self, node, kind, props):
        """``(kind, to_world, flip_normals)`` of a ``sphere`` (``center``, ``radius``) or ``disk``."""
        to_world = props.transform("to_world")
        flip = props.get("flip_normals", "bool", False)
        if kind == "sphere":
            radius = props.get("radius", "float", 1.0)
            center = props.get("center", "vector", (0.0, 0.0, 0.0))
            to_world = to_world @ transform.translate(center) @ transform.scale((radius,) * 3)
            stretch = np.linalg.svd(to_world[:3, :3], compute_uv=False)
            if stretch.max() - stretch.min() > 1e-5 * stretch.max():
                self.ctx.warn(node, "a sphere's to_world should not shear or scale non-uniformly; "
                                    "its radius is that of its x axis, as in Mitsuba 3")
        props.check_unused()
        kind = analytic.SPHERE if kind == "sphere" else analytic.DISK
        center, radius, normal, _, area = analytic.describe(kind, to_world, flip)
        if not (np.all(np.abs(center) + radius <= shapes.WORLD_LIMIT) and area > 0
                and np.all(np.isfinite(normal))):
            raise self.error(node, "the shape's to_world makes it degenerate, non-finite or "
                                   f"larger than ±{shapes.WORLD_LIMIT:g}")
        return kind, to_world, flip

    def _triangles(self, node, kind, props):
        """The world-space `shapes.Triangles` of a mesh shape."""
        to_world = props.transform("to_world")
        flip = props.get("flip_normals", "bool", False)
        face_normals = flip_uv = False
        if kind == "rectangle":
            mesh = shapes.rectangle()
        elif kind == "cube":
            mesh = shapes.cube()
            face_normals = props.get("face_normals", "bool", False)
        elif kind in MESH_FILES:
            face_normals = props.get("face_normals", "bool", False)
            if kind != "serialized":
                flip_uv = props.get("flip_tex_coords", "bool", kind == "obj")
            index = (props.get("shape_index", "int", 0),) if kind == "serialized" else ()
            filename = props.get("filename", "str")
            if filename is None:
                raise self.error(node, "missing parameter 'filename'")
            file = self.resolver.resolve(filename)
            where = props.line_of("filename")
            if not os.path.isfile(file):
                raise self.error(where, f"mesh file \"{filename}\" not found (looked in "
                                        f"{self.resolver.describe()})")
            try:
                mesh = MESH_FILES[kind](file, *index)
            except (OSError, ValueError) as e:
                raise self.error(where, f"cannot read mesh file \"{file}\": {e}") from None
        else:
            raise self.error(node, f"unsupported shape type '{kind}' (supported: rectangle, "
                                   "cube, sphere, disk, obj, ply, serialized)")
        props.check_unused()
        try:
            tris, dropped = shapes.world_triangles(mesh, to_world, face_normals=face_normals,
                                                   flip_tex_coords=flip_uv, flip_normals=flip)
        except ValueError as e:
            raise self.error(node, str(e)) from None
        if dropped:
            self.ctx.warn(node, f"dropped {dropped} degenerate triangle(s) of "
                                f"{len(tris) + dropped}", kind="dropped degenerate triangles")
        return tris

    def _environment(self, node):
        """``(radiance [3], None)`` of a ``constant`` emitter, ``(None, EnvMapDescription)`` of
        an ``envmap``."""
        self._check_attrs(node)
        kind = node.attrs["type"]
        if kind == "area":
            raise self.error(node, "an area emitter must be nested inside a <shape>")
        if kind not in ("constant", "envmap"):
            raise self.error(node, f"unsupported emitter type '{kind}' (supported: area "
                                   "inside a shape, constant, envmap, point, spot, directional)")
        for child in node.children:
            if child.tag not in PROPERTY_TAGS:
                raise self._unsupported_child(child)
        props = Properties(node, self.ctx)
        if kind == "constant":
            env = self._radiance(node, props), None
        else:
            env = None, self._envmap(props)
        props.check_unused()
        return env

    def _envmap(self, props):
        """An ``envmap``'s parameters, with Mitsuba 3's defaults. Its ``to_world`` may only
        rotate and mirror (Mitsuba 3 would look scaled directions up unnormalised), and
        ``scale`` and the image's values must not be negative."""
        scale = props.get("scale", "float", 1.0)
        if scale < 0:
            raise self.error(props.line_of("scale"), f"'scale' must not be negative, got {scale}")
        to_world = props.transform("to_world")
        if not transform.orthonormality_error(to_world) <= 1e-3:
            raise self.error(props.line_of("to_world"), "the envmap's to_world scales, shears or "
                                                        "is singular; it may only rotate and mirror")
        mis_compensation = props.get("mis_compensation", "bool", False)
        pixels = read_image_parameter(props, self.ctx, self.resolver)
        if np.any(pixels < 0):
            raise self.error(props.line_of("filename"), "the envmap's image holds negative values")
        return EnvMapDescription(pixels, scale, to_world, mis_compensation)

    def _delta_light(self, node):
        """A top-level ``point``, ``spot`` or ``directional`` emitter, with Mitsuba 3's
        parameters, defaults and checks (``position``/``direction`` exclude ``to_world``)."""
        self._check_attrs(node)
        kind = node.attrs["type"]
        props = Properties(node, self.ctx)
        for child in node.children:
            if kind == "spot" and child.attrs.get("name") == "texture":
                raise self.error(child, "a spot light's projected 'texture' is not supported "
                                        "(give its colour by 'intensity')")
            if child.tag not in PROPERTY_TAGS:
                raise self._unsupported_child(child)
        intensity = self._radiance(node, props, "irradiance" if kind == "directional" else "intensity")
        placement = {"point": "position", "directional": "direction"}.get(kind)
        if placement in props and "to_world" in props:
            raise self.error(props.line_of(placement), f"give either '{placement}' or "
                                                       "'to_world', not both")
        to_world = props.transform("to_world")
        cutoff = beam = None
        if placement in props:
            where = props.line_of(placement)
            value = np.asarray(props.get(placement, "vector"), np.float64)
            if kind == "point":
                to_world = transform.translate(value)
            elif not np.any(value):
                raise self.error(where, "'direction' must not be zero")
            else:
                to_world = transform.look_at((0.0, 0.0, 0.0), value)
        if kind == "directional":
            length = float(np.linalg.norm(to_world[:3, 2]))
            if not length > 0:
                raise self.error(props.line_of("to_world"), "the directional emitter's to_world "
                                                            "maps its direction +z to zero")
            if abs(length - 1) > 1e-4:
                self.ctx.warn(props.line_of("to_world"), f"the directional emitter's to_world "
                              f"scales its direction +z to length {length:.6g}; jaxppg uses the "
                              "unit direction, Mitsuba 3 the scaled vector (which scales the "
                              "light some BSDFs reflect)", kind="directional emitters scaled")
        elif not np.all(np.abs(to_world[:3, 3]) <= shapes.WORLD_LIMIT):
            raise self.error(props.line_of(placement if placement in props else "to_world"),
                             f"the {kind} light lies beyond ±{shapes.WORLD_LIMIT:g}")
        if kind == "spot":
            cutoff = props.get("cutoff_angle", "float", 20.0)
            if not 0 < cutoff <= 180:
                raise self.error(props.line_of("cutoff_angle"), "'cutoff_angle' must be in "
                                                                f"(0, 180] degrees, got {cutoff}")
            beam = props.get("beam_width", "float", cutoff * 3 / 4)
            if not 0 <= beam <= cutoff:
                raise self.error(props.line_of("beam_width"), "'beam_width' must be in [0, "
                                 f"cutoff_angle = {cutoff}] degrees, got {beam}")
            linear = to_world[:3, :3] / max(np.abs(to_world[:3, :3]).max(), np.finfo(np.float64).tiny)
            if not abs(np.linalg.det(linear)) > 1e-9:
                raise self.error(props.line_of("to_world"), "the spot light's to_world is "
                                                            "singular: its cone has no direction")
        props.check_unused()
        return DeltaLightDescription(kind, intensity, to_world, cutoff, beam)

    # --- sensor, film, sampler, integrator -------------------------------------------------
    def _children(self, node, allowed):
        """The plugin children of ``node`` by tag, at most one each; a ``<ref>`` stands for
        the element it names, which must be of an ``allowed`` tag."""
        found = {}
        for child in node.children:
            if child.tag in PROPERTY_TAGS:
                continue
            if child.tag == "ref" and allowed:
                child = self._resolve(child, tuple(sorted(allowed)))
            if child.tag not in allowed:
                raise self._unsupported_child(child)
            if child.tag in found:
                raise self.error(child, f"more than one <{child.tag}>")
            found[child.tag] = child
        return found

    def _film(self, node):
        """``(width, height, PixelFilter)`` of the sensor's film."""
        if node is None:
            return 768, 576, self._rfilter(None)
        self._check_attrs(node)
        if node.attrs["type"] != "hdrfilm":
            raise self.error(node, f"unsupported film type '{node.attrs['type']}' (only hdrfilm)")
        props = Properties(node, self.ctx)
        size = []
        for name, default in (("width", 768), ("height", 576)):
            value = props.get(name, "int", default)
            if value <= 0:
                raise self.error(props.line_of(name), f"'{name}' must be positive")
            size.append(value)
        if size[0] * size[1] > MAX_PIXELS:
            raise self.error(node, f"a film of {size[0]}×{size[1]} pixels is beyond the "
                                   f"renderer's {MAX_PIXELS} (2^31 − 1) pixels")
        for name in ("pixel_format", "component_format", "file_format"):
            props.get(name, "str")   # output is always RGB float32 EXR
        props.check_unused()
        return size[0], size[1], self._rfilter(self._children(node, {"rfilter"}).get("rfilter"))

    def _rfilter(self, node):
        """The `PixelFilter` of an ``<rfilter>``; without one Mitsuba's default, the gaussian
        of stddev 0.5. As in Mitsuba 3, a filter of radius ½ is the box."""
        if node is None:
            return PixelFilter("gaussian", 4 * 0.5)
        self._check_attrs(node)
        kind = node.attrs["type"]
        if kind in NEGATIVE_LOBED_FILTERS:
            self.ctx.warn(node, f"rfilter '{kind}' has negative lobes, which jaxppg's pixel "
                                "filter sampling cannot draw; a box filter is used")
            return PixelFilter()
        if kind not in ("box", "tent", "gaussian"):
            raise self.error(node, f"unsupported rfilter type '{kind}' (box, tent, gaussian; "
                                   f"{', '.join(NEGATIVE_LOBED_FILTERS)} become a box)")
        self._children(node, set())
        props = Properties(node, self.ctx)
        radius = 0.5
        if kind != "box":
            name, default = ("radius", 1.0) if kind == "tent" else ("stddev", 0.5)
            value = props.get(name, "float", default)
            if not value > 0:
                raise self.error(props.line_of(name), f"'{name}' must be positive")
            radius = value if kind == "tent" else 4 * value
        props.check_unused()
        return PixelFilter() if radius == 0.5 else PixelFilter(kind, radius)

    def _sampler(self, node):
        if node is None:
            return 4
        self._check_attrs(node)
        props = Properties(node, self.ctx)
        spp = props.get("sample_count", "int", 4)
        if spp <= 0:
            raise self.error(props.line_of("sample_count"), "'sample_count' must be positive")
        if node.attrs["type"] == "independent":
            props.get("seed", "int")
            props.check_unused()
        else:
            self.ctx.warn(node, f"sampler '{node.attrs['type']}' is not supported; the "
                                "independent sampler is used with its sample_count")
        return spp

    def _sensor(self, node):
        self._check_attrs(node)
        if node.attrs["type"] != "perspective":
            raise self.error(node, f"unsupported sensor type '{node.attrs['type']}' "
                                   "(only perspective)")
        children = self._children(node, {"film", "sampler", "medium"})
        width, height, pixel_filter = self._film(children.get("film"))
        spp = self._sampler(children.get("sampler"))
        medium = children.get("medium")
        if medium is not None:
            self.sensor_medium = self._medium_index(medium)
        props = Properties(node, self.ctx)
        to_world = props.transform("to_world")
        if not transform.orthonormality_error(to_world) <= 1e-3:
            raise self.error(props.line_of("to_world"), "the sensor's to_world scales, shears or "
                             "is singular; as in Mitsuba 3, a camera transform may only rotate, "
                             "mirror and translate (lookat, rotate, translate)")
        if not np.all(np.abs(to_world[:3, 3]) <= shapes.WORLD_LIMIT):
            raise self.error(props.line_of("to_world"), "the sensor's to_world places it beyond "
                             f"±{shapes.WORLD_LIMIT:g}")
        fov, axis = self._field_of_view(props)
        near = props.get("near_clip", "float", 0.01)
        self.sensor_near = near, props.line_of("near_clip")
        far = props.get("far_clip", "float", 1e4)
        if not 0 < near < far:
            raise self.error(node, f"need 0 < near_clip < far_clip, got {near}, {far}")
        props.get("focus_distance", "float")     # a pinhole camera has no focal plane
        shutter = [props.get(name, "float", 0.0) for name in ("shutter_open", "shutter_close")]
        if shutter[0] > shutter[1]:
            raise self.error(node, "need shutter_open <= shutter_close, got "
                                   f"{shutter[0]}, {shutter[1]}")
        props.check_unused()
        camera = CameraDescription(to_world, horizontal_fov(fov, axis, width / height),
                                   width, height, pixel_filter)
        return camera, spp

    def _field_of_view(self, props):
        """``(fov, fov_axis)`` from ``fov`` and ``fov_axis``, or from ``focal_length`` (default
        "50mm") along the diagonal, as Mitsuba 3's ``parse_fov`` reads them."""
        if "fov" in props and "focal_length" in props:
            raise self.error(props.line_of("focal_length"), "give either 'fov' or "
                                                            "'focal_length', not both")
        fov = props.get("fov", "float")
        if fov is not None:
            axis = props.get("fov_axis", "str", "x").lower()
            if axis not in ("x", "y", "diagonal", "smaller", "larger"):
                raise self.error(props.line_of("fov_axis"), f"unknown fov_axis \"{axis}\" (x, "
                                                           "y, diagonal, smaller or larger)")
            if not 0 < fov < 180:
                raise self.error(props.line_of("fov"), f"'fov' must be in (0, 180), got {fov}")
            return fov, axis
        text = props.get("focal_length", "str", "50mm")
        where = props.line_of("focal_length")
        length = parse_float(text[:-2] if text.endswith("mm") else text, where, self.ctx,
                             "focal_length")
        if not length > 0:
            raise self.error(where, f"'focal_length' must be positive, got \"{text}\"")
        return focal_length_fov(length), "diagonal"

    def _integrator(self, node):
        if node is None:
            return IntegratorDescription("path", {"max_depth": -1, "rr_depth": 5,
                                                  "hide_emitters": False})
        self._check_attrs(node)
        self._children(node, set())
        props = Properties(node, self.ctx)
        kind = node.attrs["type"]
        if kind == "guided_path":
            return IntegratorDescription(kind, props.raw())
        if kind not in ("path", "volpath"):
            raise self.error(node, f"unsupported integrator type '{kind}' "
                                   "(supported: path, volpath, guided_path)")
        params = {"max_depth": props.get("max_depth", "int", -1),
                  "rr_depth": props.get("rr_depth", "int", 5),
                  "hide_emitters": props.get("hide_emitters", "bool", False)}
        props.check_unused()
        if params["max_depth"] < -1:
            raise self.error(props.line_of("max_depth"), "'max_depth' must be -1 (infinite) "
                                                         "or >= 0")
        if params["rr_depth"] <= 0:
            raise self.error(props.line_of("rr_depth"), "'rr_depth' must be > 0")
        return IntegratorDescription(kind, params)

    # --- the scene ----------------------------------------------------------------------
    def load(self):
        sensors, integrators, env, delta_lights = [], [], None, []
        for node in self.root.children:
            tag = node.tag
            if tag == "default":
                continue
            if tag == "shape":
                self._shape(node)
            elif tag == "bsdf":
                self._material(node)    # validated even when unused, as Mitsuba does
            elif tag == "texture":
                self._texture(node)
            elif tag == "medium":
                self._medium(node)      # its parameters checked even when unused
            elif _declaration(node):
                continue                # read where a <ref> uses it, as Mitsuba 3 does
            elif tag == "emitter" and node.attrs.get("type") in DELTA_LIGHTS:
                delta_lights.append(self._delta_light(node))
            elif tag == "emitter":
                found = self._environment(node)
                if env is not None:
                    raise self.error(node, "only one environment emitter per scene")
                env = found
            elif tag == "sensor":
                sensors.append(node)
            elif tag == "integrator":
                integrators.append(node)
            elif tag in PROPERTY_TAGS or tag == "ref":
                raise self.error(node, f"<{tag}> is not allowed directly inside <scene>")
            else:
                raise self._unsupported_child(node)
        if not sensors:
            raise self.error(None, "the scene has no <sensor>")
        if len(sensors) > 1:
            self.ctx.warn(sensors[1], "more than one sensor; the first one is used")
        if len(integrators) > 1:
            raise self.error(integrators[1], "more than one <integrator>")
        camera, spp = self._sensor(sensors[0])
        integrator = self._integrator(integrators[0] if integrators else None)
        media = self._media(integrator, integrators[0] if integrators else None)

        env_radiance, env_map = env or (None, None)

        def cat(name):
            parts = [getattr(t, name) for t in self.tris]
            return (np.concatenate(parts) if parts else np.zeros((0, 3))).astype(np.float32)

        return SceneDescription(
            path=self.path,
            p0=cat("p0"), p1=cat("p1"), p2=cat("p2"), n0=cat("n0"), n1=cat("n1"), n2=cat("n2"),
            uv=np.concatenate([t.uv for t in self.tris] or [np.zeros((0, 3, 2))]).astype(np.float32),
            material=np.concatenate(self.material) if self.material else np.zeros(0, np.int32),
            emitter=np.concatenate(self.emitter) if self.emitter else np.zeros(0, np.int32),
            bsdfs=self.bsdfs,
            area_radiance=np.array(self.area_radiance, np.float64).reshape(-1, 3),
            env_radiance=env_radiance, camera=camera, spp=spp, integrator=integrator,
            delta_lights=delta_lights, analytic=self.analytic, env_map=env_map, media=media)
