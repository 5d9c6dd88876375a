"""Random scenes of the supported Mitsuba 3 subset, for differential tests against Mitsuba 3.

``random_scene(seed)`` writes nothing; it returns the XML text and the mesh files it refers to
(`RandomScene.write` puts them in a folder). A scene is drawn from everything the README says
jaxppg supports:

- a room: closed (six inward walls, the camera inside), open (a floor and some walls under a
  ``constant`` environment) or none (objects under the environment);
- one to four objects (``cube``, ``rectangle``, ``obj`` and ``ply`` meshes made with trimesh,
  with vertex normals or ``face_normals``), each under a random chain of ``translate``,
  ``rotate`` about an arbitrary axis, non-uniform and mirroring ``scale``, ``matrix`` and
  ``lookat``, sometimes ``flip_normals``; and, drawn from a second random stream (on which
  the rest of a seed's scene does not depend), zero to two analytic spheres
  (sometimes mirrored) and disks;
- ``checkerboard`` and ``bitmap`` textures (random PNGs, every wrap mode, both filters) on
  some diffuse reflectances (second stream);
- from a third stream, some objects' BSDFs replaced by a ``plastic`` or ``roughplastic``
  (Beckmann or GGX) or a ``principled`` BSDF of random parameters, or wrapped in a ``mask``
  (a constant or checkerboard opacity; a scene with masks has an environment, black in a
  closed room, and no hidden emitters);
- BSDFs ``diffuse``, ``conductor``, ``roughconductor``, ``dielectric``, ``roughdielectric``
  (GGX, various IORs), ``twosided`` and, more rarely, Mitsuba's named conductors
  (``material``) and ``thindielectric`` at random;
- one to three area lights on rectangles, cubes and faceted meshes facing any way (mirrored
  and flipped rectangles; cubes and meshes neither mirrored nor flipped: a closed light that
  faces inwards lights only its inside, where only NEE's shadow-ray epsilon lets a little
  out, which BSDF sampling rightly never sees), or only the environment. Mesh lights
  have ``face_normals``: on smooth ones Mitsuba 3's NEE takes its density from the shading
  normal and is biased against BSDF sampling, by an amount its choice of emitter weights
  (README, "Scene support"), so neither jaxppg without NEE nor, with several emitters,
  jaxppg's NEE (which chooses by power) can agree with it there; `tests/test_lights.py` and
  the regression scene ``random-room-2`` (a smooth light) cover those lights; sometimes an
  analytic sphere or disk light (second stream);
- a camera anywhere (inside a closed room), ``max_depth`` 1–8 or −1, ``rr_depth``,
  ``hide_emitters``; a pixel filter ``box``, ``tent`` or ``gaussian`` (sometimes as
  Mitsuba's default, without ``<rfilter>``), from a stream of its own.

Left out where jaxppg knowingly differs from Mitsuba 3: the pixel filters with negative lobes
(``lanczos``, ``mitchell``, ``catmullrom``: jaxppg uses the box), rotation axes that are not
unit length (Mitsuba 3 turns normals by such a rotation as if it were orthogonal; jaxppg warns
and uses the true inverse transpose), and what the loader refuses (textures on other
parameters, anisotropic roughness, …).
"""
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOM_KINDS = ("closed", "open", "none")
# the two rarer kinds last, with part of twosided's probability: a seed that draws neither
# draws what it would without them
BSDF_KINDS = ("diffuse", "conductor", "roughconductor", "dielectric", "roughdielectric", "twosided",
              "named_conductor", "thindielectric")
BSDF_P = (0.35, 0.1, 0.15, 0.1, 0.15, 0.09, 0.03, 0.03)
NAMED_CONDUCTORS = ("Au", "Ag", "Al", "Cu", "Cr", "W", "TiN", "none")
OBJECT_KINDS = ("cube", "rectangle", "obj", "ply")


@dataclass
class RandomScene:
    seed: int
    xml: str
    files: dict = field(default_factory=dict)   # file name -> bytes
    features: dict = field(default_factory=dict)

    def write(self, folder) -> Path:
        """Write ``scene.xml`` and its meshes into ``folder``; returns the XML's path."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in self.files.items():
            (folder / name).write_bytes(data)
        path = folder / "scene.xml"
        path.write_text(self.xml)
        return path


def _v(x):
    return ", ".join(f"{float(c):.4f}" for c in np.atleast_1d(x))


def _rgb(name, value):
    return f'<rgb name="{name}" value="{_v(value)}"/>'


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _transform_ops(rng, size, centre, mirror=True):
    """A random ``to_world`` chain placing an object of about ``size`` at ``centre``; with
    ``mirror`` False its determinant is positive (the same random numbers are drawn)."""
    ops = []
    extent = size * rng.uniform(0.4, 1.0, 3)
    if rng.random() < 0.35:
        extent *= np.where(rng.random(3) < 0.5, -1.0, 1.0)
    if not mirror and np.prod(extent) < 0:
        extent[np.argmax(extent < 0)] *= -1.0
    style = rng.choice(["srt", "matrix", "lookat"], p=[0.6, 0.2, 0.2])
    if style == "srt":
        ops.append(f'<scale x="{extent[0]:.4f}" y="{extent[1]:.4f}" z="{extent[2]:.4f}"/>')
        for _ in range(rng.integers(1, 3)):
            axis = _unit(rng)   # unit: see the module docstring
            ops.append(f'<rotate x="{axis[0]:.7f}" y="{axis[1]:.7f}" z="{axis[2]:.7f}" '
                       f'angle="{rng.uniform(-180, 180):.2f}"/>')
        ops.append(f'<translate x="{centre[0]:.4f}" y="{centre[1]:.4f}" z="{centre[2]:.4f}"/>')
    elif style == "matrix":
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        linear = q @ np.diag(extent) @ (np.eye(3) + 0.3 * rng.normal(size=(3, 3)))
        if not mirror and np.linalg.det(linear) < 0:
            linear[:, 0] *= -1.0
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = linear * (size / np.cbrt(abs(np.linalg.det(linear)) + 1e-9)), centre
        ops.append(f'<matrix value="{" ".join(f"{x:.5f}" for x in m.ravel())}"/>')
    else:
        ops.append(f'<scale x="{extent[0]:.4f}" y="{extent[1]:.4f}" z="{extent[2]:.4f}"/>')
        target = centre + _unit(rng)
        up = _unit(rng)
        ops.append(f'<lookat origin="{_v(centre)}" target="{_v(target)}" up="{_v(up)}"/>')
    return '<transform name="to_world">' + "".join(ops) + "</transform>"


def _analytic(rng, size, centre):
    """``(kind, to_world)`` of a sphere (uniform scale, sometimes mirrored, which turns its
    normals inwards) or a disk (any transform) of about ``size`` at ``centre``."""
    if rng.random() < 0.5:
        return "disk", _transform_ops(rng, size, centre)
    axis = _unit(rng)
    mirror = '<scale x="-1" y="1" z="1"/>' if rng.random() < 0.15 else ""
    return "sphere", (f'<transform name="to_world">{mirror}<scale value="{size:.4f}"/>'
                      f'<rotate x="{axis[0]:.7f}" y="{axis[1]:.7f}" z="{axis[2]:.7f}" '
                      f'angle="{rng.uniform(-180, 180):.2f}"/>'
                      f'<translate x="{centre[0]:.4f}" y="{centre[1]:.4f}" z="{centre[2]:.4f}"/></transform>')


def _bsdf(rng, kind=None):
    kind = kind or rng.choice(BSDF_KINDS, p=BSDF_P)
    if kind == "diffuse":
        return f'<bsdf type="diffuse">{_rgb("reflectance", rng.uniform(0.05, 0.9, 3))}</bsdf>'
    if kind in ("conductor", "roughconductor"):
        body = _rgb("eta", rng.uniform(0.2, 2.5, 3)) + _rgb("k", rng.uniform(0.5, 4.5, 3))
        if kind == "roughconductor":
            body += (f'<string name="distribution" value="ggx"/>'
                     f'<float name="alpha" value="{rng.uniform(0.05, 0.8):.3f}"/>')
        return f'<bsdf type="{kind}">{body}</bsdf>'
    if kind in ("dielectric", "roughdielectric"):
        body = f'<float name="int_ior" value="{rng.uniform(1.1, 2.0):.3f}"/>'
        if rng.random() < 0.2:
            body += f'<float name="ext_ior" value="{rng.uniform(1.0, 1.5):.3f}"/>'
        if kind == "roughdielectric":
            body += (f'<string name="distribution" value="ggx"/>'
                     f'<float name="alpha" value="{rng.uniform(0.05, 0.6):.3f}"/>')
        return f'<bsdf type="{kind}">{body}</bsdf>'
    if kind == "named_conductor":
        body = f'<string name="material" value="{rng.choice(NAMED_CONDUCTORS)}"/>'
        if rng.random() < 0.5:
            return f'<bsdf type="conductor">{body}</bsdf>'
        return (f'<bsdf type="roughconductor">{body}<string name="distribution" value="ggx"/>'
                f'<float name="alpha" value="{rng.uniform(0.05, 0.8):.3f}"/></bsdf>')
    if kind == "thindielectric":
        body = f'<float name="int_ior" value="{rng.uniform(1.1, 2.0):.3f}"/>'
        if rng.random() < 0.3:
            body += _rgb("specular_transmittance", rng.uniform(0.3, 1.0, 3))
        return f'<bsdf type="thindielectric">{body}</bsdf>'
    inner = rng.choice(["diffuse", "roughconductor", "conductor"])
    return f'<bsdf type="twosided">{_bsdf(rng, inner)}</bsdf>'


def _mesh_file(rng, name, kind):
    """An OBJ or PLY mesh made by trimesh (icosphere, capsule, torus-like annulus or box),
    with vertex normals (smooth) or without (Mitsuba then recomputes them)."""
    import trimesh

    shape = rng.choice(["icosphere", "capsule", "box", "cylinder"])
    if shape == "icosphere":
        mesh = trimesh.creation.icosphere(subdivisions=int(rng.integers(1, 3)))
    elif shape == "capsule":
        mesh = trimesh.creation.capsule(height=1.0, radius=0.5, count=[8, 8])
    elif shape == "box":
        mesh = trimesh.creation.box()
    else:
        mesh = trimesh.creation.cylinder(radius=0.7, height=1.4, sections=12)
    with_normals = rng.random() < 0.6
    if kind == "obj":
        lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
        if with_normals:
            lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertex_normals]
            lines += [f"f {a + 1}//{a + 1} {b + 1}//{b + 1} {c + 1}//{c + 1}" for a, b, c in mesh.faces]
        else:
            lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
        data = ("\n".join(lines) + "\n").encode()
    else:
        from trimesh.exchange.ply import export_ply
        data = export_ply(mesh, encoding="binary", vertex_normal=with_normals)
    return name, data, shape, with_normals


def _checkerboard(rng):
    scale = rng.uniform(1.0, 6.0, 2)
    return (f'<texture type="checkerboard" name="reflectance">{_rgb("color0", rng.uniform(0.05, 0.9, 3))}'
            f'{_rgb("color1", rng.uniform(0.05, 0.9, 3))}<transform name="to_uv">'
            f'<scale x="{scale[0]:.3f}" y="{scale[1]:.3f}"/></transform></texture>')


def _png(rng):
    """A small random sRGB PNG (bytes)."""
    import io

    from PIL import Image
    pixels = rng.integers(0, 256, size=(int(rng.integers(2, 9)), int(rng.integers(2, 9)), 3))
    out = io.BytesIO()
    Image.fromarray(pixels.astype(np.uint8), "RGB").save(out, format="PNG")
    return out.getvalue()


class _Builder:
    def __init__(self, rng, extra, more):
        self.rng, self.extra, self.more = rng, extra, more
        self.shapes = []
        self.files = {}
        self.features = {"objects": [], "lights": [], "bsdfs": [], "textures": []}

    def textured(self, bsdf):
        """``bsdf`` with, drawn from the ``extra`` stream, its diffuse reflectance sometimes
        replaced by a checkerboard or a bitmap texture (a random PNG)."""
        plain = bsdf.startswith('<bsdf type="diffuse"><rgb name="reflectance"')
        if not plain or self.extra.random() >= 0.3:
            return bsdf
        if self.extra.random() < 0.5:
            texture = _checkerboard(self.extra)
            self.features["textures"].append("checkerboard")
        else:
            name = f"texture{len(self.files)}.png"
            self.files[name] = _png(self.extra)
            mode = self.extra.choice(["repeat", "mirror", "clamp"])
            nearest = self.extra.random() < 0.3
            texture = (f'<texture type="bitmap" name="reflectance"><string name="filename" value="{name}"/>'
                       f'<string name="wrap_mode" value="{mode}"/>'
                       + ('<string name="filter_type" value="nearest"/>' if nearest else "")
                       + f'<transform name="to_uv"><scale value="{self.extra.uniform(0.5, 3):.3f}"/>'
                       '</transform></texture>')
            self.features["textures"].append(f"bitmap:{mode}")
        return f'<bsdf type="diffuse">{texture}</bsdf>'

    def varied(self, bsdf):
        """``bsdf`` or, drawn from the ``more`` stream, a plastic, a principled BSDF or
        ``bsdf`` under a mask."""
        r, more = self.more.random(), self.more
        if r < 0.08:
            rough = more.random() < 0.6
            body = _rgb("diffuse_reflectance", more.uniform(0.05, 0.9, 3))
            body += f'<float name="int_ior" value="{more.uniform(1.2, 1.9):.3f}"/>'
            if rough:
                body += (f'<string name="distribution" value="{more.choice(["ggx", "beckmann"])}"/>'
                         f'<float name="alpha" value="{more.uniform(0.05, 0.6):.3f}"/>')
            return f'<bsdf type="{"rough" if rough else ""}plastic">{body}</bsdf>'
        if r < 0.16:
            body = _rgb("base_color", more.uniform(0.05, 0.9, 3))
            for name, p in (("metallic", 0.5), ("roughness", 1.0), ("spec_trans", 0.3),
                            ("clearcoat", 0.3), ("sheen", 0.3), ("anisotropic", 0.2)):
                if more.random() < p:
                    body += f'<float name="{name}" value="{more.uniform(0.1, 0.9):.3f}"/>'
            return f'<bsdf type="principled">{body}</bsdf>'
        if r < 0.24:
            if more.random() < 0.5:
                opacity = f'<float name="opacity" value="{more.uniform(0.2, 0.9):.3f}"/>'
            else:
                opacity = (f'<texture type="checkerboard" name="opacity">'
                           f'{_rgb("color0", more.uniform(0, 1, 3))}{_rgb("color1", more.uniform(0, 1, 3))}'
                           f'<transform name="to_uv"><scale value="{more.uniform(1, 4):.3f}"/>'
                           '</transform></texture>')
            return f'<bsdf type="mask">{opacity}{bsdf}</bsdf>'
        return bsdf

    def shape(self, kind, transform, bsdf=None, emitter=None, flip=False, face_normals=False):
        body = transform
        if kind in ("obj", "ply"):
            name = f"mesh{len(self.files)}.{kind}"
            name, data, shape, normals = _mesh_file(self.rng, name, kind)
            self.files[name] = data
            body = f'<string name="filename" value="{name}"/>' + body
            self.features["objects"].append(f"{kind}:{shape}:{'vn' if normals else 'no-vn'}")
        if flip:
            body += '<boolean name="flip_normals" value="true"/>'
        if face_normals and kind in ("obj", "ply"):
            body += '<boolean name="face_normals" value="true"/>'
        if bsdf:
            bsdf = self.varied(self.textured(bsdf))
            body += bsdf
            self.features["bsdfs"].append("/".join(re.findall(r'<bsdf type="(\w+)"', bsdf)))
        if emitter:
            body += emitter
        self.shapes.append(f'<shape type="{kind}">{body}</shape>')


def _rfilter(rng, features):
    """A pixel filter: the box, a tent or a Gaussian (half of them Mitsuba's default, without
    an ``<rfilter>``), with its ``features["rfilter"]``."""
    kind = rng.choice(["box", "tent", "gaussian"])
    if kind == "box":
        features["rfilter"] = "box"
        return '<rfilter type="box"/>'
    if kind == "gaussian" and rng.random() < 0.5:
        features["rfilter"] = "gaussian:default"
        return ""
    name, value = (("radius", rng.uniform(0.6, 2.0)) if kind == "tent"
                   else ("stddev", rng.uniform(0.25, 0.8)))
    features["rfilter"] = f"{kind}:{value:.3f}"
    return f'<rfilter type="{kind}"><float name="{name}" value="{value:.3f}"/></rfilter>'


def random_scene(seed: int, width=32, height=24) -> RandomScene:
    """The random scene of ``seed`` (same seed, same scene), ``width × height`` pixels."""
    rng = np.random.default_rng(seed)
    # analytic shapes and textures come from a stream of their own: the rest of a seed's
    # scene does not depend on them
    extra = np.random.default_rng([seed, 7])
    b = _Builder(rng, extra, np.random.default_rng([seed, 9]))
    room = rng.choice(ROOM_KINDS, p=[0.5, 0.3, 0.2])
    half = rng.uniform(0.8, 2.0, 3)
    env = None
    if room == "closed":
        for axis in range(3):
            for sign in (-1.0, 1.0):
                # the wall at sign · half[axis] facing inwards: rectangle's +z → -sign · e_axis
                normal = np.zeros(3)
                normal[axis] = -sign
                centre = np.zeros(3)
                centre[axis] = sign * half[axis]
                size = [half[(axis + 1) % 3], half[(axis + 2) % 3]]
                up = np.zeros(3)
                up[(axis + 1) % 3] = 1.0
                ops = (f'<scale x="{max(size):.4f}" y="{max(size):.4f}" z="1"/>'
                       f'<lookat origin="{_v(centre)}" target="{_v(centre + normal)}" up="{_v(up)}"/>')
                b.shape("rectangle", f'<transform name="to_world">{ops}</transform>',
                        bsdf=_bsdf(rng, "diffuse" if rng.random() < 0.85 else None))
    else:
        env = rng.uniform(0.05, 1.0, 3) * rng.choice([0.3, 1.0, 2.0])
        if room == "open":
            ops = (f'<scale x="{half[0]:.4f}" y="{half[2]:.4f}" z="1"/><rotate x="1" angle="-90"/>'
                   f'<translate y="{-half[1]:.4f}"/>')
            b.shape("rectangle", f'<transform name="to_world">{ops}</transform>', bsdf=_bsdf(rng, "diffuse"))
            for _ in range(rng.integers(0, 3)):
                b.shape("rectangle", _transform_ops(rng, float(half.mean()), rng.uniform(-1, 1, 3) * half),
                        bsdf=_bsdf(rng))
    b.features["room"] = str(room)

    inner = 0.7 * half
    for _ in range(rng.integers(1, 5)):
        kind = rng.choice(OBJECT_KINDS)
        size = float(rng.uniform(0.15, 0.45) * half.min())
        b.shape(kind, _transform_ops(rng, size, rng.uniform(-1, 1, 3) * inner),
                bsdf=_bsdf(rng), flip=rng.random() < 0.2, face_normals=rng.random() < 0.25)
        if kind in ("cube", "rectangle"):
            b.features["objects"].append(str(kind))

    lights = int(rng.integers(1, 4)) if room == "closed" or rng.random() < 0.7 else 0
    for _ in range(lights):
        kind = rng.choice(["rectangle", "cube", "obj"], p=[0.6, 0.2, 0.2])
        size = float(rng.uniform(0.05, 0.3) * half.min())
        area = (4 if kind == "rectangle" else 24 if kind == "cube" else 12) * size * size
        radiance = rng.uniform(0.2, 1.0, 3) * rng.uniform(0.3, 2.0) / area
        light_bsdf = _bsdf(rng, "diffuse") if rng.random() < 0.5 else None
        # a closed faceted light under a mirroring transform would face inwards (its winding
        # turned): mirrored lights are rectangles, which emit along their transformed +z
        b.shape(kind, _transform_ops(rng, size, rng.uniform(-1, 1, 3) * inner, mirror=kind == "rectangle"),
                bsdf=light_bsdf, emitter=f'<emitter type="area">{_rgb("radiance", radiance)}</emitter>',
                flip=(rng.random() < 0.2) and kind == "rectangle", face_normals=True)   # see above
        b.features["lights"].append(str(kind))
    for _ in range(int(extra.choice([0, 0, 1, 2]))):
        centre = extra.uniform(-1, 1, 3) * inner
        size = float(extra.uniform(0.15, 0.45) * half.min())
        kind, transform = _analytic(extra, size, centre)
        b.shape(kind, transform, bsdf=_bsdf(extra), flip=extra.random() < 0.2)
        b.features["objects"].append(kind)
    if extra.random() < 0.3:
        size = float(extra.uniform(0.05, 0.3) * half.min())
        kind, transform = _analytic(extra, size, extra.uniform(-1, 1, 3) * inner)
        area = (4 * np.pi if kind == "sphere" else np.pi) * size * size
        radiance = extra.uniform(0.2, 1.0, 3) * extra.uniform(0.3, 2.0) / area
        b.shape(kind, transform, emitter=f'<emitter type="area">{_rgb("radiance", radiance)}</emitter>',
                flip=kind == "disk" and extra.random() < 0.3)
        b.features["lights"].append(str(kind))
        lights += 1
    if env is None and lights == 0:
        env = rng.uniform(0.2, 1.0, 3)

    if room == "closed":
        origin = rng.uniform(-0.85, 0.85, 3) * half
    else:
        origin = _unit(rng) * float(np.linalg.norm(half)) * rng.uniform(1.2, 2.5)
    target = rng.uniform(-0.5, 0.5, 3) * half
    up = _unit(rng) if rng.random() < 0.3 else np.array([0.0, 1.0, 0.0])
    if np.linalg.norm(np.cross(up, target - origin)) < 1e-3 * np.linalg.norm(target - origin):
        up = np.array([1.0, 0.0, 0.0])
    fov_axis = rng.choice(["x", "y", "diagonal", "smaller", "larger"])
    max_depth = int(rng.choice([1, 2, 3, 4, 5, 6, 8, -1]))
    rr_depth = int(rng.integers(1, 7))
    hide = bool(rng.random() < 0.2)
    if any("mask" in kinds for kinds in b.features["bsdfs"]):
        # Mitsuba 3 drops the radiance of a camera path that crossed only null lobes and left
        # the scene when there is no visible environment, the light NEE found at the holes
        # included (docs/scenes.md); a black environment and visible emitters keep it
        hide = False
        if env is None:
            env = np.zeros(3)
    b.features.update(max_depth=max_depth, rr_depth=rr_depth, hide_emitters=hide,
                      environment=env is not None)
    environment = (f'<emitter type="constant">{_rgb("radiance", env)}</emitter>' if env is not None else "")
    rfilter = _rfilter(np.random.default_rng([seed, 8]), b.features)
    xml = f"""<scene version="3.0.0">
<default name="spp" value="64"/>
<integrator type="path"><integer name="max_depth" value="{max_depth}"/><integer name="rr_depth" value="{rr_depth}"/><boolean name="hide_emitters" value="{str(hide).lower()}"/></integrator>
<sensor type="perspective">
<float name="fov" value="{rng.uniform(30, 90):.2f}"/><string name="fov_axis" value="{fov_axis}"/>
<transform name="to_world"><lookat origin="{_v(origin)}" target="{_v(target)}" up="{_v(up)}"/></transform>
<sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
<film type="hdrfilm"><integer name="width" value="{width}"/><integer name="height" value="{height}"/>{rfilter}</film>
</sensor>
{environment}
{chr(10).join(b.shapes)}
</scene>
"""
    return RandomScene(seed=seed, xml=xml, files=b.files, features=b.features)
