"""``load_description``: a Mitsuba 3 scene file → host-side arrays (:class:`SceneDescription`).

The supported subset, with Mitsuba 3's names, defaults and meaning:

- shapes ``rectangle``, ``cube``, ``obj``, ``ply`` (``filename`` found by the scene's file
  resolver, see `document`; ``face_normals``, ``flip_normals``, ``to_world``), a ``<bsdf>``
  or ``<ref id>`` each (default: ``diffuse`` with reflectance 0.5, or a black one on an
  emitting shape, as in Mitsuba 3), optionally ``<emitter type="area">``;
- BSDFs built by ``jaxppg.render.bsdf.make_material``;
- ``<emitter type="constant">`` (``radiance``, default 1);
- sensor ``perspective`` (``fov`` with ``fov_axis``, or ``focal_length``; ``near_clip``,
  ``far_clip``, ``to_world``; ``focus_distance``, ``shutter_open`` and ``shutter_close``,
  which Mitsuba's pinhole camera reads and does not use) with film ``hdrfilm`` (``width``
  768, ``height`` 576, box ``rfilter``) and sampler ``independent`` (``sample_count`` 4);
- integrators ``path`` (``max_depth`` −1, ``rr_depth`` 5, ``hide_emitters`` false) and
  ``guided_path`` (parameters kept as given).

Anything else raises :class:`jaxppg.errors.SceneError` naming ``file:line: <element>``;
harmless substitutions (a non-box pixel filter, another sampler) are warnings, one line per
kind for the whole load. What the renderer cannot hold is refused the same way: a number
beyond float32 (an integer parameter beyond 32 bits), a corrupt mesh file or one without
faces, a vertex or the camera beyond ``shapes.WORLD_LIMIT``, a film beyond 2^31 − 1 pixels,
and, as in Mitsuba 3, a sensor ``to_world`` that scales (it may only rotate, mirror and
translate).
"""
import math
import os
from dataclasses import dataclass

import numpy as np

from ..render.bsdf import make_material
from . import ply, shapes, transform
from .document import read_document
from .xml import PROPERTY_TAGS, Context, Properties, parse_float


@dataclass
class CameraDescription:
    """Perspective camera: ``to_world`` maps camera space (+z forward, +y up, +x to the
    image's left) to world space; ``fov_x_degrees`` is the horizontal field of view."""
    to_world: np.ndarray
    fov_x_degrees: float
    width: int
    height: int


@dataclass
class IntegratorDescription:
    type: str
    params: dict


@dataclass
class SceneDescription:
    """World-space triangles ([T, 3] float32 each), materials, emitters (radiance as given,
    float64: ``area_radiance`` [E, 3], ``env_radiance`` [3] or None), camera and settings.

    The geometric normal of triangle i is ``normalize((p1 − p0) × (p2 − p0))`` (Mitsuba's
    ``si.n``, ``flip_normals`` included); ``n0..n2`` are unit shading normals; an area
    emitter emits along the +shading-normal side only.
    """
    path: str
    p0: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    n0: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    material: np.ndarray
    emitter: np.ndarray
    bsdfs: list
    area_radiance: np.ndarray
    env_radiance: np.ndarray | None
    camera: CameraDescription
    spp: int
    integrator: IntegratorDescription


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


class _Loader:
    def __init__(self, ctx, defaults):
        self.path, self.ctx = ctx.path, ctx
        self.root, self.resolver = read_document(self.path, defaults, self.ctx)
        self.ids = {}
        self._collect_ids(self.root)
        self.materials = {}      # id(node) -> Material
        self.building = set()
        self.bsdfs, self.bsdf_index = [], {}   # material list and id(node) -> index
        self.tris, self.material, self.emitter, self.area_radiance = [], [], [], []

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

    def _resolve(self, ref, expected="bsdf"):
        self._check_attrs(ref, ("id", "name"))
        if "id" not in ref.attrs:
            raise self.error(ref, "missing attribute \"id\"")
        target = self.ids.get(ref.attrs["id"])
        if target is None:
            raise self.error(ref, f"reference to an undefined id \"{ref.attrs['id']}\"")
        if target.tag != expected:
            raise self.error(ref, f"id \"{ref.attrs['id']}\" is a {target.describe()} (at "
                                  f"{target.where()}), expected a <{expected}>")
        return target

    def _unsupported_child(self, child):
        if child.tag == "texture":
            return self.error(child, "textures are not supported (use an rgb or float value)")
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
        nested = []
        for child in node.children:
            if child.tag in PROPERTY_TAGS:
                continue
            if child.tag == "bsdf":
                nested.append(self._material(child))
            elif child.tag == "ref":
                nested.append(self._material(self._resolve(child)))
            else:
                raise self._unsupported_child(child)
        try:
            material = make_material(node.attrs["type"], props.raw(), nested)
        except ValueError as e:
            where = next((props.line_of(n) for n in props.values if f"'{n}'" in str(e)), node)
            raise self.error(where, str(e)) from None
        self.building.discard(key)
        self.materials[key] = material
        return material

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
        value = props.get(name, "spectrum", 1.0)
        rgb = np.broadcast_to(np.asarray(value, np.float64), (3,))
        if np.any(rgb < 0):
            raise self.error(props.line_of(name), f"'{name}' must not be negative, got {value}")
        return rgb

    def _shape(self, node):
        self._check_attrs(node)
        kind = node.attrs["type"]
        props = Properties(node, self.ctx)
        bsdf_nodes, emitters = [], []
        for child in node.children:
            if child.tag in PROPERTY_TAGS:
                continue
            if child.tag == "bsdf":
                bsdf_nodes.append(child)
            elif child.tag == "ref":
                bsdf_nodes.append(self._resolve(child))
            elif child.tag == "emitter":
                emitters.append(child)
            else:
                raise self._unsupported_child(child)
        if len(bsdf_nodes) > 1:
            raise self.error(bsdf_nodes[1], "a shape takes at most one BSDF")
        if len(emitters) > 1:
            raise self.error(emitters[1], "a shape takes at most one emitter")

        to_world = props.transform("to_world")
        flip = props.get("flip_normals", "bool", False)
        face_normals = False
        if kind == "rectangle":
            mesh = shapes.rectangle()
        elif kind == "cube":
            mesh = shapes.cube()
            face_normals = props.get("face_normals", "bool", False)
        elif kind in ("obj", "ply"):
            face_normals = props.get("face_normals", "bool", False)
            if kind == "obj":
                props.get("flip_tex_coords", "bool", True)   # no textures: no effect
            filename = props.get("filename", "str")
            if filename is None:
                raise self.error(node, "missing parameter 'filename'")
            file = self.resolver.resolve(filename)
            where = props.line_of("filename")
            if not os.path.isfile(file):
                raise self.error(where, f"mesh file \"{filename}\" not found (looked in "
                                        f"{self.resolver.describe()})")
            try:
                mesh = (shapes.read_obj if kind == "obj" else ply.read_ply)(file)
            except (OSError, ValueError) as e:
                raise self.error(where, f"cannot read mesh file \"{file}\": {e}") from None
        else:
            raise self.error(node, f"unsupported shape type '{kind}' "
                                   "(supported: rectangle, cube, obj, ply)")
        props.check_unused()
        try:
            tris, dropped = shapes.world_triangles(mesh, to_world, face_normals=face_normals,
                                                   flip_normals=flip)
        except ValueError as e:
            raise self.error(node, str(e)) from None
        if dropped:
            self.ctx.warn(node, f"dropped {dropped} degenerate triangle(s) of "
                                f"{len(tris) + dropped}", kind="dropped degenerate triangles")
        if not len(tris) and not emitters:
            self.ctx.warn(node, "the shape has no triangles")

        emitter_index = -1
        if emitters:
            em = emitters[0]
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
            if tris.areas().sum() <= 0:
                raise self.error(em, "the emitting shape has zero area")
            emitter_index = len(self.area_radiance)
            self.area_radiance.append(radiance)

        bsdf = self._index(bsdf_nodes[0] if bsdf_nodes else None, emitting=bool(emitters))
        self.tris.append(tris)
        self.material.append(np.full(len(tris), bsdf, np.int32))
        self.emitter.append(np.full(len(tris), emitter_index, np.int32))

    def _environment(self, node):
        self._check_attrs(node)
        kind = node.attrs["type"]
        if kind == "area":
            raise self.error(node, "an area emitter must be nested inside a <shape>")
        if kind != "constant":
            raise self.error(node, f"unsupported emitter type '{kind}' (supported: area "
                                   "inside a shape, constant)")
        for child in node.children:
            if child.tag not in PROPERTY_TAGS:
                raise self._unsupported_child(child)
        props = Properties(node, self.ctx)
        radiance = self._radiance(node, props)
        props.check_unused()
        return radiance

    # --- sensor, film, sampler, integrator -------------------------------------------------
    def _children(self, node, allowed):
        found = {}
        for child in node.children:
            if child.tag in PROPERTY_TAGS:
                continue
            if child.tag not in allowed:
                raise self._unsupported_child(child)
            if child.tag in found:
                raise self.error(child, f"more than one <{child.tag}>")
            found[child.tag] = child
        return found

    def _film(self, node):
        if node is None:
            self.ctx.warn(self.sensor_node, "no <film>: hdrfilm 768×576 with Mitsuba's default "
                                            "gaussian rfilter, which is replaced by a box filter")
            return 768, 576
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
        rfilter = self._children(node, {"rfilter"}).get("rfilter")
        if rfilter is None:
            self.ctx.warn(node, "no <rfilter>: Mitsuba's default is gaussian; a box filter is used")
        else:
            self._check_attrs(rfilter)
            if rfilter.attrs["type"] == "box":
                Properties(rfilter, self.ctx).check_unused()
            else:
                self.ctx.warn(rfilter, f"rfilter '{rfilter.attrs['type']}' is not supported; "
                                       "a box filter is used")
        return size[0], size[1]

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
        self.sensor_node = node
        self._check_attrs(node)
        if node.attrs["type"] != "perspective":
            raise self.error(node, f"unsupported sensor type '{node.attrs['type']}' "
                                   "(only perspective)")
        children = self._children(node, {"film", "sampler"})
        width, height = self._film(children.get("film"))
        spp = self._sampler(children.get("sampler"))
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
                                   width, height)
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
        if kind != "path":
            raise self.error(node, f"unsupported integrator type '{kind}' "
                                   "(supported: path, guided_path)")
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
        sensors, integrators, env = [], [], None
        for node in self.root.children:
            tag = node.tag
            if tag == "default":
                continue
            if tag == "shape":
                self._shape(node)
            elif tag == "bsdf":
                self._material(node)    # validated even when unused, as Mitsuba does
            elif tag == "emitter":
                radiance = self._environment(node)
                if env is not None:
                    raise self.error(node, "only one environment emitter per scene")
                env = radiance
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

        def cat(name):
            parts = [getattr(t, name) for t in self.tris]
            return (np.concatenate(parts) if parts else np.zeros((0, 3))).astype(np.float32)

        return SceneDescription(
            path=self.path,
            p0=cat("p0"), p1=cat("p1"), p2=cat("p2"), n0=cat("n0"), n1=cat("n1"), n2=cat("n2"),
            material=np.concatenate(self.material) if self.material else np.zeros(0, np.int32),
            emitter=np.concatenate(self.emitter) if self.emitter else np.zeros(0, np.int32),
            bsdfs=self.bsdfs,
            area_radiance=np.array(self.area_radiance, np.float64).reshape(-1, 3),
            env_radiance=None if env is None else np.asarray(env, np.float64),
            camera=camera, spp=spp, integrator=integrator)
