"""Textures: lookups against Mitsuba 3's own ``bitmap`` and ``checkerboard`` evaluated at the
same uvs (every image format jaxppg reads, both filters, every wrap mode, ``to_uv`` maps),
texture coordinates of every shape kind, and loader errors."""
import numpy as np
import OpenEXR
import pytest
from PIL import Image

import jax
import jax.numpy as jnp

from jaxppg.errors import SceneError
from jaxppg.render import bsdf, texture
from jaxppg.scene import images, load_description, textures

mi = pytest.importorskip("mitsuba")
mi.set_variant("scalar_rgb")

RNG = np.random.default_rng(7)
# uvs inside and well outside [0, 1]², exercising every wrap
UVS = RNG.uniform(-1.7, 2.6, size=(2, 400))


def _write_png(path, pixels, mode):
    Image.fromarray(pixels, mode).save(path)


def _write_exr(path, pixels):
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": pixels.astype(np.float32)}).write(str(path))


def _write_rgbe(path, rgbe, run_length):
    """An RGBE file of bytes ``rgbe [H, W, 4]``, flat or with literal-only run-length scanlines."""
    height, width = rgbe.shape[:2]
    body = bytearray()
    for row in rgbe:
        if not run_length:
            body += row.tobytes()
            continue
        body += bytes([2, 2, width >> 8, width & 255])
        for channel in range(4):
            data = row[:, channel].tobytes()
            for start in range(0, width, 100):
                chunk = data[start:start + 100]
                body += bytes([len(chunk)]) + chunk
    header = f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {height} +X {width}\n".encode()
    path.write_bytes(header + bytes(body))


@pytest.fixture(scope="module")
def image_files(tmp_path_factory):
    """(name, path, raw) of images of odd sizes in every supported format."""
    root = tmp_path_factory.mktemp("images")
    files = []
    rgb8 = RNG.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    _write_png(root / "rgb.png", rgb8, "RGB")
    files += [("png", root / "rgb.png", False), ("png_raw", root / "rgb.png", True)]
    _write_png(root / "grey.png", RNG.integers(0, 256, size=(6, 3), dtype=np.uint8), "L")
    files.append(("grey_png", root / "grey.png", False))
    rgba = RNG.integers(0, 256, size=(4, 9, 4), dtype=np.uint8)
    _write_png(root / "rgba.png", rgba, "RGBA")
    files.append(("rgba_png", root / "rgba.png", False))
    Image.fromarray(rgb8, "RGB").save(root / "rgb.jpg", quality=95)
    files.append(("jpeg", root / "rgb.jpg", False))
    _write_exr(root / "hdr.exr", RNG.uniform(0.0, 4.0, size=(6, 5, 3)))
    files.append(("exr", root / "hdr.exr", False))
    rgbe = RNG.integers(0, 256, size=(3, 11, 4), dtype=np.uint8)
    rgbe[..., 3] = RNG.integers(120, 140, size=(3, 11))
    rgbe[0, 0, :2] = 7      # not the run-length marker, for the flat file
    _write_rgbe(root / "flat.hdr", rgbe, run_length=False)
    _write_rgbe(root / "rle.hdr", rgbe, run_length=True)
    files += [("rgbe_flat", root / "flat.hdr", False), ("rgbe_rle", root / "rle.hdr", False)]
    _write_png(root / "one.png", np.array([[[200, 30, 90]]], np.uint8), "RGB")
    files.append(("one_pixel", root / "one.png", False))
    return files


def _table(textures_list):
    materials = [bsdf.Material("diffuse", textures=(("reflectance", t),)) for t in textures_list]
    return texture.pack(materials)


EVALUATE = jax.jit(texture.evaluate)
EVALUATE_1 = jax.jit(texture.evaluate_1)


def _jaxppg_lookup(tex, uvs, evaluate=EVALUATE):
    table = _table([tex])
    return np.asarray(evaluate(table, jnp.zeros(uvs.shape[1], jnp.int32), jnp.asarray(uvs, jnp.float32)))


def _mitsuba_lookup(plugin, uvs, scalar=False):
    """Mitsuba's ``eval`` (``[3, N]``) or, ``scalar``, ``eval_1`` (``[N]``) at ``uvs``."""
    tex = mi.load_dict(plugin)
    si = mi.SurfaceInteraction3f()
    out = []
    for u, v in uvs.T:
        si.uv = mi.Point2f(float(u), float(v))
        out.append(np.array(tex.eval_1(si) if scalar else tex.eval(si), np.float64).reshape(-1))
    return np.array(out).T


TO_UV = np.array([[2.0, 0.5, 0.0, 0.25], [-0.3, 1.5, 0.0, -0.6], [0.0, 0.0, 1.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0]])


@pytest.mark.parametrize("filter_type", ["bilinear", "nearest"])
@pytest.mark.parametrize("wrap_mode", ["repeat", "mirror", "clamp"])
def test_bitmap_matches_mitsuba(image_files, filter_type, wrap_mode):
    for name, path, raw in image_files:
        for to_uv in (np.eye(4), TO_UV):
            plugin = {"type": "bitmap", "filename": str(path), "filter_type": filter_type,
                      "wrap_mode": wrap_mode, "raw": raw, "to_uv": mi.ScalarTransform4f(to_uv)}
            tex = texture.Texture(texture.BITMAP, to_uv=textures._uv_map(to_uv),
                                  pixels=images.read_image(str(path), raw=raw),
                                  nearest=filter_type == "nearest", wrap=wrap_mode)
            ours = _jaxppg_lookup(tex, UVS)
            theirs = _mitsuba_lookup(plugin, UVS)
            # float32 texel positions: a lookup within ~1e-6 of a texel edge may take the
            # neighbour (nearest) or weigh it by ~1e-6 (bilinear)
            off = np.abs(ours - theirs).max(axis=0) > 1e-4 * np.maximum(1.0, np.abs(theirs).max(axis=0))
            assert off.mean() <= 0.01, (name, to_uv[0, 0], np.nonzero(off)[0][:5],
                                        ours[:, off][:, :3], theirs[:, off][:, :3])


def test_bitmap_mean_is_mitsubas(image_files):
    """The texture mean that steers a textured plastic's lobe choice is Mitsuba's."""
    for name, path, raw in image_files:
        tex = texture.Texture(texture.BITMAP, pixels=images.read_image(str(path), raw=raw))
        theirs = mi.load_dict({"type": "bitmap", "filename": str(path), "raw": raw}).mean()
        assert tex.mean == pytest.approx(float(theirs), rel=1e-4, abs=1e-6), name


def test_checkerboard_matches_mitsuba():
    for to_uv in (np.eye(4), TO_UV):
        tex = texture.Texture(texture.CHECKERBOARD, to_uv=textures._uv_map(to_uv),
                              color0=(0.9, 0.1, 0.3), color1=(0.05, 0.6, 0.2))
        plugin = {"type": "checkerboard", "to_uv": mi.ScalarTransform4f(to_uv),
                  "color0": {"type": "rgb", "value": [0.9, 0.1, 0.3]},
                  "color1": {"type": "rgb", "value": [0.05, 0.6, 0.2]}}
        np.testing.assert_allclose(_jaxppg_lookup(tex, UVS), _mitsuba_lookup(plugin, UVS),
                                   rtol=1e-5, atol=1e-6)


def test_scalar_lookups_match_mitsuba(image_files):
    """Roughness and opacity read textures as Mitsuba's ``eval_1``: a bitmap's luminance, a
    checkerboard's colour mean with its colours' places traded."""
    for name, path, raw in image_files:
        plugin = {"type": "bitmap", "filename": str(path), "raw": raw,
                  "to_uv": mi.ScalarTransform4f(TO_UV)}
        tex = texture.Texture(texture.BITMAP, to_uv=textures._uv_map(TO_UV),
                              pixels=images.read_image(str(path), raw=raw))
        ours = _jaxppg_lookup(tex, UVS, EVALUATE_1)
        theirs = _mitsuba_lookup(plugin, UVS, scalar=True)[0]
        off = np.abs(ours - theirs) > 1e-4 * max(1.0, np.abs(theirs).max())
        assert off.mean() <= 0.01, (name, ours[off][:3], theirs[off][:3])
    tex = texture.Texture(texture.CHECKERBOARD, to_uv=textures._uv_map(TO_UV),
                          color0=(0.9, 0.1, 0.3), color1=(0.05, 0.6, 0.2))
    plugin = {"type": "checkerboard", "to_uv": mi.ScalarTransform4f(TO_UV),
              "color0": {"type": "rgb", "value": [0.9, 0.1, 0.3]},
              "color1": {"type": "rgb", "value": [0.05, 0.6, 0.2]}}
    np.testing.assert_allclose(_jaxppg_lookup(tex, UVS, EVALUATE_1),
                               _mitsuba_lookup(plugin, UVS, scalar=True)[0], rtol=1e-5, atol=1e-6)


def test_several_textures_in_one_table(image_files):
    """Lookups through a table of several textures read each one's own texels."""
    chosen = [images.read_image(str(p)) for name, p, _ in image_files if name in ("png", "exr", "grey_png")]
    texs = [texture.Texture(texture.BITMAP, pixels=px, wrap="clamp") for px in chosen]
    texs.append(texture.Texture(texture.CHECKERBOARD))
    table = _table(texs)
    tid = RNG.integers(0, len(texs), size=UVS.shape[1])
    together = np.asarray(EVALUATE(table, jnp.asarray(tid, jnp.int32), jnp.asarray(UVS, jnp.float32)))
    for k, tex in enumerate(texs):
        alone = _jaxppg_lookup(tex, UVS)
        np.testing.assert_allclose(together[:, tid == k], alone[:, tid == k], rtol=1e-6, atol=1e-7)


def _scene(tmp_path, shapes_xml):
    path = tmp_path / "scene.xml"
    path.write_text(f"""<scene version="3.0.0">
  <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
    <integer name="height" value="4"/><rfilter type="box"/></film></sensor>
  {shapes_xml}
</scene>""")
    return path


def _mitsuba_uvs(path, description):
    """Mitsuba 3's uv at the centroid of each triangle of ``description`` (each traced from
    slightly off the surface along the geometric normal)."""
    scene = mi.load_file(str(path))
    out = []
    for p0, p1, p2 in zip(description.p0, description.p1, description.p2):
        c = (p0.astype(np.float64) + p1 + p2) / 3
        n = np.cross(p1 - p0, p2 - p0)
        n /= np.linalg.norm(n)
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*(c + 1e-3 * n)), mi.Vector3f(*(-n))))
        assert si.is_valid()
        out.append(np.array(si.uv))
    return np.array(out)


def _obj(tmp_path):
    (tmp_path / "quad.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 1 1 0.2\nv 0 1 0\nvt 0.1 0.2\nvt 0.9 0.1\nvt 0.8 0.7\nvt 0.2 0.95\n"
        "f 1/1 2/2 3/3 4/4\nv 2 0 0\nv 3 0 0\nv 2 1 0\nf 5/2 6/4 7/1\n")
    return "quad.obj"


def _bare(tmp_path):
    (tmp_path / "bare.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0.2\nv 0 1 0\nf 1 2 3 4\n")
    return "bare.obj"


def _ply(tmp_path):
    (tmp_path / "tri.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nproperty float s\nproperty float t\nelement face 2\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0 0.1 0.3\n1 0 0 0.7 0.2\n1 1 0 0.6 0.9\n0 1 0.3 0.05 0.8\n3 0 1 2\n3 0 2 3\n")
    return "tri.ply"


FILES = {"obj": _obj, "ply": _ply, "bare": _bare}


@pytest.mark.parametrize("shape", ["rectangle", "cube", "obj", "ply", "bare", "obj_flipped",
                                   "cube_flipped", "bare_flipped"])
def test_texture_coordinates_match_mitsuba(tmp_path, shape):
    """The uv at each triangle's centroid is the one Mitsuba 3 reports for that point: the
    meshes' own texcoords (OBJ v flipped by default), the built-in shapes' maps, barycentrics
    for a mesh without texcoords, under a transform and ``flip_normals``."""
    kind = shape.split("_")[0]
    extra = ""
    if kind in ("obj", "ply", "bare"):
        extra = f'<string name="filename" value="{FILES[kind](tmp_path)}"/>'
    if shape.endswith("flipped"):
        extra += '<boolean name="flip_normals" value="true"/>'
    xml = (f'<shape type="{"obj" if kind == "bare" else kind}">{extra}<transform name="to_world"><rotate x="1" angle="30"/>'
           f'<scale x="2" y="-1" z="0.5"/><translate z="3"/></transform></shape>')
    path = _scene(tmp_path, xml)
    d = load_description(str(path))
    ours = (d.uv.astype(np.float64).sum(axis=1)) / 3
    np.testing.assert_allclose(ours, _mitsuba_uvs(path, d), atol=2e-5)


def test_texture_loader_errors(tmp_path):
    """Bad texture input: one message naming the element, before rendering."""
    bad = (tmp_path / "bad.png")
    bad.write_bytes(b"\x89PNG\r\n\x1a\n not really")
    cases = [
        ('<texture type="bitmap" name="reflectance"><string name="filename" value="missing.png"/></texture>',
         "not found"),
        ('<texture type="bitmap" name="reflectance"><string name="filename" value="bad.png"/></texture>',
         "cannot read image file"),
        ('<texture type="bitmap" name="reflectance"><string name="filename" value="x.gif"/></texture>',
         "not found"),
        ('<texture type="bitmap" name="reflectance"><string name="filename" value="bad.png"/>'
         '<string name="wrap_mode" value="wrap"/></texture>', "wrap_mode"),
        ('<texture type="noise" name="reflectance"/>', "unsupported texture type 'noise'"),
        ('<texture type="checkerboard"/>', "needs a \"name\""),
        ('<texture type="checkerboard" name="alpha"/>', "does not take a texture"),
        ('<rgb name="reflectance" value="0.5"/><texture type="checkerboard" name="reflectance"/>',
         "given twice"),
    ]
    for inner, message in cases:
        path = _scene(tmp_path, f'<shape type="rectangle"><bsdf type="diffuse">{inner}</bsdf></shape>')
        with pytest.raises(SceneError, match=message) as e:
            load_description(str(path))
        assert "scene.xml:" in str(e.value)
    (tmp_path / "x.gif").write_bytes(b"GIF89a")
    path = _scene(tmp_path, '<shape type="rectangle"><bsdf type="diffuse"><texture type="bitmap" '
                            'name="reflectance"><string name="filename" value="x.gif"/></texture>'
                            '</bsdf></shape>')
    with pytest.raises(SceneError, match="unsupported image format"):
        load_description(str(path))
