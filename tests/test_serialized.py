"""``serialized`` meshes: files written here in every layout the format allows (versions 3
and 4, several meshes, float32 and float64, with and without normals, uvs and colours) read
to the vertices, faces, normals and uvs that Mitsuba 3 reads from them, and corrupt files
refused with a message."""
import struct
import zlib

import numpy as np
import pytest

from jaxppg.errors import SceneError
from jaxppg.scene import load_description
from jaxppg.scene.serialized import read_serialized

mi = pytest.importorskip("mitsuba")
mi.set_variant("scalar_rgb")

RNG = np.random.default_rng(3)


def _mesh_stream(version, vertices, faces, normals=None, uvs=None, colors=None, double=False):
    flags = ((1 if normals is not None else 0) | (2 if uvs is not None else 0)
             | (8 if colors is not None else 0) | (0x2000 if double else 0x1000))
    real = "<f8" if double else "<f4"
    body = struct.pack("<I", flags)
    if version == 4:
        body += b"a mesh\0"
    body += struct.pack("<QQ", len(vertices), len(faces))
    for block in (vertices, normals, uvs, colors):
        if block is not None:
            body += np.asarray(block, real).tobytes()
    body += np.asarray(faces, "<u4").tobytes()
    return struct.pack("<HH", 0x041C, version) + zlib.compress(body)


def _write(path, version, meshes):
    data, offsets = b"", []
    for mesh in meshes:
        offsets.append(len(data))
        data += _mesh_stream(version, **mesh)
    data += np.asarray(offsets, "<u8" if version == 4 else "<u4").tobytes()
    data += struct.pack("<I", len(meshes))
    path.write_bytes(data)


def _random_mesh(n_vertices, n_faces, **what):
    mesh = {"vertices": RNG.uniform(-1, 1, (n_vertices, 3)),
            "faces": RNG.integers(0, n_vertices, (n_faces, 3))}
    for key in what:
        width = 2 if key == "uvs" else 3
        mesh[key] = RNG.uniform(-1, 1, (n_vertices, width))
        if key == "normals":
            mesh[key] /= np.linalg.norm(mesh[key], axis=1, keepdims=True)
    return mesh


MESHES = [_random_mesh(7, 5), _random_mesh(9, 6, normals=True, uvs=True),
          _random_mesh(5, 4, uvs=True, colors=True), _random_mesh(6, 3, normals=True, colors=True)]


@pytest.mark.parametrize("version", [3, 4])
@pytest.mark.parametrize("double", [False, True])
def test_serialized_reads_as_mitsuba(tmp_path, version, double):
    path = tmp_path / "meshes.serialized"
    _write(path, version, [dict(m, double=double) for m in MESHES])
    for index in range(len(MESHES)):
        ours = read_serialized(str(path), index)
        theirs = mi.traverse(mi.load_dict({"type": "serialized", "filename": str(path),
                                           "shape_index": index}))
        np.testing.assert_allclose(ours.positions.reshape(-1),
                                   np.array(theirs["vertex_positions"]), rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(ours.faces.reshape(-1), np.array(theirs["faces"]))
        if "uvs" in MESHES[index]:
            np.testing.assert_allclose(ours.texcoords.reshape(-1),
                                       np.array(theirs["vertex_texcoords"]), rtol=1e-6, atol=1e-7)
        else:
            assert ours.texcoords is None
        if "normals" in MESHES[index]:
            np.testing.assert_allclose(ours.normals.reshape(-1),
                                       np.array(theirs["vertex_normals"]), rtol=1e-5, atol=1e-6)
        else:
            assert ours.normals is None   # recomputed later, in world space, as Mitsuba does


def test_serialized_in_a_scene(tmp_path):
    """A scene's ``serialized`` shape picks its ``shape_index`` and transform."""
    _write(tmp_path / "m.serialized", 4, MESHES)
    (tmp_path / "scene.xml").write_text("""<scene version="3.0.0">
  <sensor type="perspective"><film type="hdrfilm"><rfilter type="box"/></film></sensor>
  <shape type="serialized"><string name="filename" value="m.serialized"/>
    <integer name="shape_index" value="1"/>
    <transform name="to_world"><translate x="5"/></transform></shape>
</scene>""")
    with pytest.warns(UserWarning, match="degenerate"):
        d = load_description(str(tmp_path / "scene.xml"))
    mesh = MESHES[1]
    keep = [i for i, f in enumerate(mesh["faces"]) if len(set(f)) == 3]   # the rest degenerate
    expected = np.asarray(mesh["vertices"])[np.asarray(mesh["faces"])[keep, 0]] + [5, 0, 0]
    np.testing.assert_allclose(d.p0, expected, atol=1e-5)


@pytest.mark.parametrize("corruption,message", [
    (lambda d: b"\x00\x00" + d[2:], "not a serialized mesh file"),
    (lambda d: d[:2] + struct.pack("<H", 7) + d[4:], "version 7"),
    (lambda d: d[:40], "corrupt compressed data|truncated|out of range|no valid header"),
    (lambda d: d[:4] + zlib.compress(b"\x01\x10\0\0" + b"a\0" + struct.pack("<QQ", 10 ** 9, 1)),
     "truncated"),
])
def test_corrupt_serialized_files_are_refused(tmp_path, corruption, message):
    good = tmp_path / "good.serialized"
    _write(good, 4, MESHES[:1])
    bad = tmp_path / "bad.serialized"
    bad.write_bytes(corruption(good.read_bytes()))
    with pytest.raises(ValueError, match=message):
        read_serialized(str(bad))


def test_shape_index_out_of_range_names_the_element(tmp_path):
    _write(tmp_path / "m.serialized", 3, MESHES[:2])
    (tmp_path / "scene.xml").write_text("""<scene version="3.0.0">
  <sensor type="perspective"><film type="hdrfilm"><rfilter type="box"/></film></sensor>
  <shape type="serialized"><string name="filename" value="m.serialized"/>
    <integer name="shape_index" value="2"/></shape>
</scene>""")
    with pytest.raises(SceneError, match=r"scene.xml:3.*shape_index 2 is out of range: the file holds 2"):
        load_description(str(tmp_path / "scene.xml"))
