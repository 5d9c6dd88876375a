"""The Mitsuba 3 XML loader: geometry and camera against Mitsuba 3 itself, transforms against
hand-computed matrices, parameters, defaults, and one test per kind of bad input."""
import math
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from jaxppg.errors import SceneError
from jaxppg.render import analytic as analytic_shapes
from jaxppg.scene import load_description

SENSOR = """<sensor type="perspective" id="cam">
    <float name="fov" value="45"/>
    <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="24"/>
        <rfilter type="box"/></film>
</sensor>"""


def write_scene(tmp_path, body, sensor=SENSOR, name="scene.xml"):
    path = tmp_path / name
    path.write_text(f'<scene version="3.0.0">\n{sensor}\n{body}\n</scene>\n')
    return path


def line_of(path, marker):
    """1-based line of the first line of ``path`` that contains ``marker``."""
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if marker in line:
            return number
    raise AssertionError(marker)


def expect_error(path, marker, *fragments, **defaults):
    """Loading fails with a SceneError naming ``file:line`` of ``marker`` and ``fragments``."""
    with pytest.raises(SceneError) as info:
        load_description(path, **defaults)
    message = str(info.value)
    assert f"{path.name}:{line_of(path, marker)}:" in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


def load_quiet(path, **defaults):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return load_description(path, **defaults)


# --- mesh files written by the tests ----------------------------------------------------

# A bent strip: a quad (two triangles) and a triangle, not coplanar, no normals.
OBJ_PLAIN = """v 0 0 0
v 1 0 0
v 1 1 0.4
v 0 1 0
v 0.5 2 0.9
f 1 2 3 4
f 4 3 5
"""

# The same strip with normals and texture coordinates (a uv seam splits vertex 3).
OBJ_NORMALS = """v 0 0 0
v 1 0 0
v 1 1 0.4
v 0 1 0
v 0.5 2 0.9
vt 0 0
vt 1 0
vt 0.5 1
vn 0 0 1
vn 0.3 -0.2 0.9
vn -0.2 0.1 1
f 1/1/1 2/2/2 3/3/3
f 1/1/1 3/3/3 4/1/1
f 4/1/3 3/2/2 5/3/2
"""


def ply_text(with_normals):
    verts = [(0, 0, 0, 0, 0, 1), (1, 0, 0, 0.2, 0, 1), (1, 1, 0.5, 0, 0.3, 1), (0, 1, 0, 0, 0, 1),
             (0.5, 2, -0.3, -0.3, 0.1, 1)]
    props = "".join(f"property float {c}\n" for c in ("x y z nx ny nz" if with_normals else
                                                         "x y z").split())
    body = "".join(" ".join(str(x) for x in v[:6 if with_normals else 3]) + "\n" for v in verts)
    return (f"ply\nformat ascii 1.0\nelement vertex 5\n{props}element face 3\n"
            f"property list uchar int vertex_indices\nend_header\n{body}3 0 1 2\n3 0 2 3\n3 3 2 4\n")


def write_binary_ply(path, positions, faces):
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(positions)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    data = b"".join(struct.pack("<3f", *p) for p in positions)
    data += b"".join(struct.pack("<B3i", 3, *f) for f in faces)
    path.write_bytes(header.encode() + data)


# --- against Mitsuba 3 ------------------------------------------------------------------

CROSS_SCENE = """
<bsdf type="diffuse" id="grey"/>
<shape type="obj" id="plain">
    <string name="filename" value="plain.obj"/>
    <transform name="to_world">
        <scale x="1.5" y="0.5" z="2"/><rotate x="0.6" y="0" z="0.8" angle="30"/>
        <translate x="-10" y="0" z="0"/>
    </transform>
    <ref id="grey"/>
</shape>
<shape type="obj" id="normals">
    <string name="filename" value="normals.obj"/>
    <transform name="to_world"><scale x="2" y="1" z="0.5"/><translate x="-3"/></transform>
</shape>
<shape type="obj" id="faceted">
    <string name="filename" value="plain.obj"/>
    <boolean name="face_normals" value="true"/>
    <transform name="to_world"><rotate y="1" angle="-40"/><translate y="-4"/></transform>
</shape>
<shape type="ply" id="plynormals">
    <string name="filename" value="normals.ply"/>
    <boolean name="flip_normals" value="true"/>
    <transform name="to_world"><scale value="1 3 1"/><translate x="3" y="0"/></transform>
</shape>
<shape type="ply" id="plysmooth">
    <string name="filename" value="smooth.ply"/>
    <transform name="to_world"><rotate z="1" angle="15"/><translate x="6"/></transform>
</shape>
<shape type="cube" id="box">
    <boolean name="flip_normals" value="true"/>
    <transform name="to_world">
        <scale x="0.5" y="1" z="0.25"/><rotate x="1" angle="20"/><translate y="5"/>
    </transform>
</shape>
<shape type="cube" id="mirrored">
    <transform name="to_world"><scale x="-0.5" y="0.7" z="0.3"/><translate y="-8"/></transform>
</shape>
<shape type="rectangle" id="rect">
    <transform name="to_world">
        <matrix value="0.8 0 0.3 -3  0 1 0 5  0.2 0 -1.2 0  0 0 0 1"/>
    </transform>
    <emitter type="area"><rgb name="radiance" value="1, 2, 3"/></emitter>
</shape>
<shape type="rectangle" id="rectflip">
    <boolean name="flip_normals" value="true"/>
    <transform name="to_world"><lookat origin="-10, 5, 0" target="-9, 6, 1" up="0, 0, 1"/></transform>
</shape>
"""


def write_cross_scene(tmp_path, sensor):
    (tmp_path / "plain.obj").write_text(OBJ_PLAIN)
    (tmp_path / "normals.obj").write_text(OBJ_NORMALS)
    (tmp_path / "normals.ply").write_text(ply_text(True))
    (tmp_path / "smooth.ply").write_text(ply_text(False))
    return write_scene(tmp_path, CROSS_SCENE, sensor=sensor)


@pytest.fixture(scope="module")
def mi():
    mitsuba = pytest.importorskip("mitsuba")
    mitsuba.set_variant("scalar_rgb")
    return mitsuba


def assert_geometry_matches_mitsuba(mi, path):
    """Every triangle lies on Mitsuba's surface with Mitsuba's geometric and shading normal.

    For each triangle a ray is shot at its centroid from a distance δ = 0.01 √area along our
    geometric normal; Mitsuba must hit at t = δ with ``si.n`` = our normal and
    ``si.sh_frame.n`` = our interpolated shading normal (flip_normals, face_normals,
    file normals through the inverse transpose and recomputed smooth normals all included).
    Where another surface is in the way (coincident faces), each Mitsuba shape is tried alone.
    Triangle count and total area must match too.
    """
    d = load_quiet(path)
    scene = mi.load_file(str(path), optimize=False)     # no merging of shapes
    analytic = (int(mi.ShapeType.Sphere), int(mi.ShapeType.Disk))
    meshes = [sh for sh in scene.shapes() if int(sh.shape_type()) not in analytic]
    assert len(d.p0) == sum(sh.face_count() for sh in meshes)
    assert len(d.analytic) == len(scene.shapes()) - len(meshes)
    p0, p1, p2 = (x.astype(np.float64) for x in (d.p0, d.p1, d.p2))
    cross = np.cross(p1 - p0, p2 - p0)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    assert area.sum() == pytest.approx(sum(sh.surface_area() for sh in meshes), rel=1e-5)
    shape_area = sum(analytic_shapes.describe(*shape[:3])[4] for shape in d.analytic)
    assert shape_area == pytest.approx(sum(sh.surface_area() for sh in scene.shapes()
                                           if sh not in meshes), rel=1e-5)
    ng = cross / (2 * area[:, None])
    ns = (d.n0 + d.n1 + d.n2).astype(np.float64)
    ns /= np.linalg.norm(ns, axis=1, keepdims=True)
    centroid = (p0 + p1 + p2) / 3

    def error(si, n, s, delta):
        if not si.is_valid() or abs(si.t - delta) > 1e-2 * delta + 1e-6:
            return np.inf
        return max(np.abs(np.array(si.n) - n).max(), np.abs(np.array(si.sh_frame.n) - s).max())

    alone = [mi.load_dict({"type": "scene", "shape": shape}) for shape in scene.shapes()]
    worst = 0.0
    for c, n, s, delta in zip(centroid, ng, ns, 1e-2 * np.sqrt(area)):
        ray = mi.Ray3f(mi.Point3f(*(c + delta * n)), mi.Vector3f(*(-n)))
        e = error(scene.ray_intersect(ray), n, s, delta)
        if e > 1e-4:
            e = min(error(one.ray_intersect(ray), n, s, delta) for one in alone)
        worst = max(worst, e)
    assert worst < 1e-4
    return d


def test_geometry_matches_mitsuba(tmp_path, mi):
    d = assert_geometry_matches_mitsuba(mi, write_cross_scene(tmp_path, SENSOR))
    assert d.emitter.max() == 0 and (d.emitter == 0).sum() == 2
    np.testing.assert_allclose(d.area_radiance, [[1, 2, 3]])


BUNDLED = sorted((Path(__file__).parent.parent / "scenes").glob("*.xml"))


@pytest.mark.parametrize("path", BUNDLED, ids=[p.name for p in BUNDLED])
def test_bundled_scene_matches_mitsuba(mi, path):
    d = assert_geometry_matches_mitsuba(mi, path)
    params = mi.traverse(mi.load_file(str(path)))
    sensor = next(k[:-len(".x_fov")] for k in params.keys() if k.endswith(".x_fov"))
    assert d.camera.fov_x_degrees == pytest.approx(params[sensor + ".x_fov"], rel=1e-5)
    np.testing.assert_allclose(d.camera.to_world, np.array(params[sensor + ".to_world"].matrix),
                               atol=1e-6)
    assert [d.camera.width, d.camera.height] == list(params[sensor + ".film.size"])


def test_shading_normals_are_unit(tmp_path):
    d = load_quiet(write_cross_scene(tmp_path, SENSOR))
    for n in (d.n0, d.n1, d.n2):
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)


@pytest.mark.parametrize("axis, width, height", [("x", 40, 30), ("y", 40, 30), ("diagonal", 30, 40),
                                                  ("smaller", 30, 40), ("larger", 40, 30),
                                                  (None, 40, 30)])
def test_camera_matches_mitsuba(tmp_path, mi, axis, width, height):
    fov = "" if axis is None else (f'<float name="fov" value="33"/>'
                                   f'<string name="fov_axis" value="{axis}"/>')
    sensor = f"""<sensor type="perspective" id="cam">{fov}
        <transform name="to_world">
            <lookat origin="1, 2, 3" target="0.5, -1, 0" up="0.1, 1, 0"/>
            <translate x="0.5"/>
        </transform>
        <film type="hdrfilm"><integer name="width" value="{width}"/>
            <integer name="height" value="{height}"/><rfilter type="box"/></film>
    </sensor>"""
    path = write_scene(tmp_path, '<shape type="cube"/>', sensor=sensor)
    d = load_quiet(path)
    params = mi.traverse(mi.load_file(str(path)))
    assert d.camera.fov_x_degrees == pytest.approx(params["cam.x_fov"], rel=1e-5)
    np.testing.assert_allclose(d.camera.to_world, np.array(params["cam.to_world"].matrix), atol=1e-6)
    assert (d.camera.width, d.camera.height) == (width, height)


# --- transforms by hand -----------------------------------------------------------------

def rect_scene(tmp_path, ops, extra=""):
    return write_scene(tmp_path, f'<shape type="rectangle">{extra}<transform name="to_world">'
                                 f'{ops}</transform></shape>')


def corners(d):
    """The rectangle's world corners as a set of rounded tuples."""
    pts = np.concatenate([d.p0, d.p1, d.p2])
    return {tuple(np.round(p, 5) + 0.0) for p in pts}


def test_transforms_compose_in_document_order(tmp_path):
    # translate(1,0,0), then rotate 90° about z ((x, y) -> (-y, x)), then scale 2.
    d = load_quiet(rect_scene(tmp_path, '<translate x="1"/><rotate z="1" angle="90"/>'
                                        '<scale value="2"/>'))
    expected = set()
    for x, y in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        tx, ty = x + 1, y
        expected.add((2.0 * -ty + 0.0, 2.0 * tx, 0.0))
    assert corners(d) == expected
    np.testing.assert_allclose(d.n0, np.tile([0, 0, 1], (2, 1)), atol=1e-7)


def test_rotate_x_and_value_forms(tmp_path):
    # Rx(90°): (x, y, z) -> (x, -z, y); the normal +z becomes -y.
    for op in ('<rotate x="1" angle="90"/>', '<rotate value="1, 0, 0" angle="90"/>'):
        d = load_quiet(rect_scene(tmp_path, op))
        assert corners(d) == {(x, 0.0, y) for x in (-1.0, 1.0) for y in (-1.0, 1.0)}
        np.testing.assert_allclose(d.n1, np.tile([0, -1, 0], (2, 1)), atol=1e-7)


def test_rotate_axis_is_not_normalised(tmp_path):
    # Rodrigues with a = (1, 1, 0), θ = 90°: R = [a]x + a aᵀ = [[1, 1, 1], [1, 1, -1], [-1, 1, 0]],
    # which is what Mitsuba 3 builds too (it does not normalise the axis).
    with pytest.warns(UserWarning, match="not unit length"):
        d = load_description(rect_scene(tmp_path, '<rotate x="1" y="1" angle="90"/>'))
    assert corners(d) == {(x + y, x + y, y - x) for x in (-1.0, 1.0) for y in (-1.0, 1.0)}


def test_matrix_is_row_major_and_scale_forms(tmp_path):
    # rows: x' = z + 5, y' = x, z' = y
    d = load_quiet(rect_scene(tmp_path, '<matrix value="0 0 1 5  1 0 0 0  0 1 0 0  0 0 0 1"/>'))
    assert corners(d) == {(5.0, x, y) for x in (-1.0, 1.0) for y in (-1.0, 1.0)}
    d = load_quiet(rect_scene(tmp_path, '<scale x="3"/><translate value="0 1 2"/>'))
    assert corners(d) == {(3.0 * x, y + 1.0, 2.0) for x in (-1, 1) for y in (-1, 1)}


def test_lookat_by_hand(tmp_path):
    sensor = SENSOR.replace('<film', '<transform name="to_world"><lookat origin="0, 0, 5" '
                                     'target="0, 0, 0" up="0, 1, 0"/></transform><film')
    d = load_quiet(write_scene(tmp_path, "", sensor=sensor))
    # dir = (0,0,-1); left = up × dir = (-1,0,0); up' = dir × left = (0,1,0)
    expected = np.array([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 5], [0, 0, 0, 1]], float)
    np.testing.assert_allclose(d.camera.to_world, expected, atol=1e-12)


def test_normals_use_inverse_transpose(tmp_path):
    (tmp_path / "tilt.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 -1\nvn 0 1 1\nf 1//1 2//1 3//1\n")
    d = load_quiet(write_scene(tmp_path, '<shape type="obj"><string name="filename" '
                                         'value="tilt.obj"/><transform name="to_world">'
                                         '<scale y="2"/></transform></shape>'))
    # M = diag(1, 2, 1): n -> M^-T n = (0, 1/2, 1), normalised.
    np.testing.assert_allclose(d.n0[0], np.array([0, 0.5, 1]) / math.sqrt(1.25), atol=1e-6)


def test_flip_normals_reverses_winding(tmp_path):
    d = load_quiet(rect_scene(tmp_path, "", extra='<boolean name="flip_normals" value="true"/>'))
    ng = np.cross(d.p1 - d.p0, d.p2 - d.p0)
    assert np.all(ng[:, 2] < 0)
    np.testing.assert_allclose(d.n2, np.tile([0, 0, -1], (2, 1)))


def test_cube_is_outward(tmp_path):
    d = load_quiet(write_scene(tmp_path, '<shape type="cube"/>'))
    assert len(d.p0) == 12
    assert np.abs(np.concatenate([d.p0, d.p1, d.p2])).max() == 1
    centroid = (d.p0 + d.p1 + d.p2) / 3
    ng = np.cross(d.p1 - d.p0, d.p2 - d.p0)
    assert np.all(np.einsum("ij,ij->i", ng, centroid) > 0)
    np.testing.assert_allclose(d.n0, ng / np.linalg.norm(ng, axis=1, keepdims=True), atol=1e-7)


def test_smooth_normals_are_angle_weighted(tmp_path):
    # Vertex 0 of a corner of a cube: three right-angle faces, normals ±x, ±y, ±z -> (1,1,1)/√3
    # regardless of how many triangles each face is split into (the angle weights sum to π/2).
    obj = """v 0 0 0
v -1 0 0
v 0 -1 0
v 0 0 -1
v -1 -1 0
f 1 5 3
f 1 2 5
f 1 3 4
f 1 4 2
"""
    (tmp_path / "corner.obj").write_text(obj)
    d = load_quiet(write_scene(tmp_path, '<shape type="obj"><string name="filename" '
                                         'value="corner.obj"/></shape>'))
    np.testing.assert_allclose(d.n0, np.tile([1, 1, 1], (4, 1)) / math.sqrt(3), atol=1e-6)


def test_binary_ply(tmp_path):
    write_binary_ply(tmp_path / "t.ply", [(0, 0, 0), (2, 0, 0), (0, 3, 0)], [(0, 1, 2)])
    d = load_quiet(write_scene(tmp_path, '<shape type="ply"><string name="filename" '
                                         'value="t.ply"/></shape>'))
    np.testing.assert_allclose(d.p1, [[2, 0, 0]])
    np.testing.assert_allclose(d.n0, [[0, 0, 1]])


# --- parameters, materials, emitters, settings -------------------------------------------

PARAM_SCENE = """<default name="spp" value="16"/>
<default name="res" value="20"/>
<default name="resolution_x" value="7"/>
<integrator type="path"><integer name="max_depth" value="3"/></integrator>
"""
PARAM_SENSOR = """<sensor type="perspective"><float name="fov" value="45"/>
    <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
    <film type="hdrfilm"><integer name="width" value="$resolution_x"/>
        <integer name="height" value="$res"/><rfilter type="box"/></film></sensor>"""


def test_defaults_and_overrides(tmp_path):
    path = tmp_path / "p.xml"
    path.write_text(f'<scene version="3.0.0">\n{PARAM_SCENE}{PARAM_SENSOR}\n</scene>')
    d = load_quiet(path)
    assert (d.spp, d.camera.width, d.camera.height) == (16, 7, 20)
    d = load_quiet(path, spp=64, res=33)
    assert (d.spp, d.camera.width, d.camera.height) == (64, 7, 33)
    assert d.integrator.type == "path"
    assert d.integrator.params == {"max_depth": 3, "rr_depth": 5, "hide_emitters": False}
    with pytest.raises(SceneError, match="unknown scene parameter.*sppp"):
        load_description(path, sppp=3)


def test_materials_refs_and_default_bsdf(tmp_path):
    from jaxppg.render.bsdf import make_material
    body = """<bsdf type="diffuse" id="red"><rgb name="reflectance" value="0.8, 0.1, 0.1"/></bsdf>
<shape type="rectangle"><ref id="red"/></shape>
<shape type="cube"><ref name="bsdf" id="red"/></shape>
<shape type="rectangle"/>
<shape type="rectangle"><bsdf type="twosided"><bsdf type="diffuse">
    <spectrum name="reflectance" value="0.25"/></bsdf></bsdf></shape>
<emitter type="constant"><rgb name="radiance" value="0.1, 0.2, 0.3"/></emitter>"""
    d = load_quiet(write_scene(tmp_path, body))
    assert len(d.bsdfs) == 3
    assert np.all(d.material[:14] == d.material[0])
    assert d.bsdfs[d.material[0]] == make_material("diffuse", {"reflectance": (0.8, 0.1, 0.1)}, [])
    default = d.bsdfs[d.material[14]]
    assert default.kind == "diffuse" and default.reflectance == (0.5, 0.5, 0.5)
    nested = d.bsdfs[d.material[-1]]
    assert nested.twosided and nested.reflectance == (0.25, 0.25, 0.25)
    np.testing.assert_allclose(d.env_radiance, [0.1, 0.2, 0.3])
    assert np.all(d.emitter == -1) and d.area_radiance.shape == (0, 3)
    assert d.spp == 4                       # Mitsuba's default sample_count
    assert d.integrator.params["max_depth"] == -1


def test_guided_path_params_are_raw(tmp_path):
    body = ('<integrator type="guided_path"><integer name="budget" value="12"/>'
            '<string name="sample_combination" value="inversevar"/>'
            '<boolean name="nee" value="true"/><float name="alpha" value="0.5"/></integrator>')
    d = load_quiet(write_scene(tmp_path, body))
    assert d.integrator == type(d.integrator)("guided_path", {
        "budget": 12, "sample_combination": "inversevar", "nee": True, "alpha": 0.5})


def test_harmless_substitutions_warn(tmp_path):
    mitchell = SENSOR.replace('<rfilter type="box"/>', '<rfilter type="mitchell"/>')
    with pytest.warns(UserWarning, match="mitchell.*box"):
        load_description(write_scene(tmp_path, "", sensor=mitchell))
    stratified = SENSOR.replace("<film", '<sampler type="stratified"><integer '
                                         'name="sample_count" value="9"/></sampler><film')
    with pytest.warns(UserWarning, match="independent"):
        assert load_description(write_scene(tmp_path, "", sensor=stratified)).spp == 9


def test_degenerate_triangles_dropped_with_warning(tmp_path):
    obj = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\nf 1 1 3\n"
    (tmp_path / "d.obj").write_text(obj)
    path = write_scene(tmp_path, '<shape type="obj" id="thin"><string name="filename" '
                                 'value="d.obj"/></shape>')
    with pytest.warns(UserWarning, match=r"scene.xml:\d+: <shape type=\"obj\" id=\"thin\">: "
                                         r"dropped 2 degenerate triangle\(s\) of 3"):
        d = load_description(path)
    assert len(d.p0) == 1


# --- bad input: each a SceneError naming file, line and element --------------------------

def bad(tmp_path, body, marker, *fragments, sensor=SENSOR, **defaults):
    return expect_error(write_scene(tmp_path, body, sensor=sensor), marker, *fragments, **defaults)


def test_malformed_xml(tmp_path):
    path = tmp_path / "broken.xml"
    path.write_text('<scene version="3.0.0">\n<shape type="cube">\n</scene>\n')
    with pytest.raises(SceneError, match=r"broken.xml:3: malformed XML: mismatched tag"):
        load_description(path)


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match="nothere.xml: cannot read the scene file"):
        load_description(tmp_path / "nothere.xml")


def test_missing_version_and_unknown_tags(tmp_path):
    path = tmp_path / "nov.xml"
    path.write_text("<scene>\n</scene>\n")
    with pytest.raises(SceneError, match="nov.xml:1: <scene>: missing version"):
        load_description(path)
    bad(tmp_path, "<phase type=\"isotropic\"/>", "<phase", "<phase type=\"isotropic\">",
        "unsupported element")
    bad(tmp_path, '<shape type="cube"><texture type="bitmap"/></shape>', "<texture",
        "supported only on a BSDF's colour parameters")
    bad(tmp_path, '<shape type="cube"><emitter type="area"><texture type="checkerboard" '
                  'name="radiance"/></emitter></shape>', "<texture",
        "supported only on a BSDF's colour parameters")


@pytest.mark.parametrize("body, marker, fragments", [
    ('<shape type="cylinder"/>', "cylinder", ("<shape type=\"cylinder\">", "unsupported shape type")),
    ('<integrator type="volpathmis"/>', "volpathmis", ("<integrator type=\"volpathmis\">",)),
    ('<shape type="cube"><bsdf type="blendbsdf"/></shape>', "blendbsdf",
     ("<bsdf type=\"blendbsdf\">", "blendbsdf")),
    ('<emitter type="projector"/>', "projector", ("<emitter type=\"projector\">", "point, spot")),
    ('<shape type="rectangle">\n<float name="radius" value="1"/></shape>', "radius",
     ("<float name=\"radius\"", "unsupported parameter 'radius'")),
    ('<shape type="cube"><bsdf type="diffuse">\n<float name="roughness" value="1"/></bsdf></shape>',
     "roughness", ("roughness",)),
])
def test_unknown_plugins_and_parameters(tmp_path, body, marker, fragments):
    bad(tmp_path, body, marker, *fragments)


@pytest.mark.parametrize("prop, fragment", [
    ('<float name="alpha" value="abc"/>', 'could not parse floating point value "abc"'),
    ('<float name="alpha" value="nan"/>', "must be finite"),
    ('<integer name="max_depth" value="1.5"/>', 'could not parse integer value "1.5"'),
    ('<boolean name="hide_emitters" value="1"/>', 'could not parse boolean value "1"'),
    ('<rgb name="radiance" value="1, 2"/>', "1 or 3 numbers"),
    ('<spectrum name="radiance" value="500:1, 400:2"/>', "wavelengths must increase"),
    ('<float name="fov" value="20" foo="1"/>', 'unexpected attribute "foo"'),
])
def test_bad_values(tmp_path, prop, fragment):
    body = f'<integrator type="path">\n{prop}\n</integrator>'
    bad(tmp_path, body, prop, fragment)


def test_wrong_property_type(tmp_path):
    body = '<integrator type="path">\n<float name="max_depth" value="3"/>\n</integrator>'
    bad(tmp_path, body, "max_depth", "wrong type", '<float name="max_depth"')


def test_bad_transforms(tmp_path):
    bad(tmp_path, rect_ops('<rotate axis="0, 0, 1" angle="90"/>'), "rotate",
        'unexpected attribute "axis"', "value=")
    bad(tmp_path, rect_ops('<translate x="abc"/>'), "translate", '"abc"', "<translate>")
    bad(tmp_path, rect_ops('<matrix value="1 2 3"/>'), "matrix", "16")
    bad(tmp_path, rect_ops('<shear value="1"/>'), "shear", "unknown transform operation")


def rect_ops(ops):
    return f'<shape type="rectangle"><transform name="to_world">\n{ops}\n</transform></shape>'


def test_parameter_errors(tmp_path):
    bad(tmp_path, '<shape type="cube">\n<float name="x" value="$size"/></shape>', "$size",
        "undefined parameter $size")
    bad(tmp_path, '<shape type="cube">\n<float name="x" value="$late"/></shape>\n'
                  '<default name="late" value="1"/>', "$late", "undefined parameter $late")


def test_ids_and_refs(tmp_path):
    bad(tmp_path, '<bsdf type="diffuse" id="a"/>\n<bsdf type="conductor" id="a"/>',
        'type="conductor"', 'duplicate id "a"', "first defined at ")
    bad(tmp_path, '<shape type="cube">\n<ref id="nowhere"/></shape>', "nowhere",
        'undefined id "nowhere"')
    bad(tmp_path, '<shape type="cube" id="c"/>\n<shape type="cube"><ref id="c"/></shape>',
        '<ref id="c"', "expected a <bsdf>")


def test_declared_emitter_film_and_sampler_by_reference(tmp_path, mi):
    """An area emitter, a film and a sampler declared at the top level with an id and used
    by ``<ref>`` (as Mitsuba's own example scenes do): the shapes that reference the emitter
    emit, the sensor takes the film and sampler; Mitsuba 3 reads the same scene alike."""
    sensor = """<sensor type="perspective"><float name="fov" value="45"/>
    <ref id="frame"/><ref id="sampler"/></sensor>"""
    body = """<film type="hdrfilm" id="frame"><integer name="width" value="20"/>
    <integer name="height" value="10"/><rfilter type="box"/></film>
<sampler type="independent" id="sampler"><integer name="sample_count" value="7"/></sampler>
<emitter type="area" id="lamp"><rgb name="radiance" value="4, 5, 6"/></emitter>
<shape type="rectangle"><ref id="lamp"/></shape>
<shape type="cube"/>"""
    path = write_scene(tmp_path, body, sensor=sensor)
    d = load_quiet(path)
    assert (d.camera.width, d.camera.height, d.spp) == (20, 10, 7)
    np.testing.assert_allclose(d.area_radiance, [[4, 5, 6]])
    assert (d.emitter == 0).sum() == 2 and (d.emitter == -1).sum() == 12
    scene = mi.load_file(str(path))
    assert len(scene.emitters()) == 1 and list(scene.sensors()[0].film().size()) == [20, 10]
    assert scene.sensors()[0].sampler().sample_count() == 7
    bad(tmp_path, '<emitter type="point" id="p"/>\n<shape type="cube"><ref id="p"/></shape>',
        '<emitter type="point"', "only 'area'")


def test_circular_bsdf_reference(tmp_path):
    bad(tmp_path, '<bsdf type="twosided" id="loop">\n<ref id="loop"/></bsdf>', 'id="loop">',
        "circular BSDF reference")


def test_mesh_file_errors(tmp_path):
    bad(tmp_path, '<shape type="obj">\n<string name="filename" value="missing.obj"/></shape>',
        "missing.obj", 'mesh file "missing.obj" not found')
    (tmp_path / "garbage.obj").write_text("v 1 2 abc\n")
    bad(tmp_path, '<shape type="obj">\n<string name="filename" value="garbage.obj"/></shape>',
        "garbage.obj", "cannot read mesh file", "line 1")
    (tmp_path / "garbage.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\nx\n")
    bad(tmp_path, '<shape type="ply">\n<string name="filename" value="garbage.ply"/></shape>',
        "garbage.ply", "cannot read mesh file")
    (tmp_path / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    bad(tmp_path, '<shape type="obj" id="n">\n<string name="filename" value="nan.obj"/></shape>',
        "nan.obj", 'nan.obj": 1 vertex position(s) are NaN, Inf')
    write_binary_ply(tmp_path / "inf.ply", [(0, 0, 0), (np.inf, 0, 0), (0, 1, 0)], [(0, 1, 2)])
    bad(tmp_path, '<shape type="ply" id="i">\n<string name="filename" value="inf.ply"/></shape>',
        "inf.ply", 'inf.ply": 1 vertex position(s) are NaN, Inf')


def test_emitter_errors(tmp_path):
    body = ('<shape type="rectangle" id="flat">\n<transform name="to_world"><scale x="0"/>'
            '</transform>\n<emitter type="area">\n<rgb name="radiance" value="1"/></emitter>'
            '</shape>')
    with pytest.warns(UserWarning, match="dropped 2"):
        bad(tmp_path, body, '<emitter', "zero area", '<emitter type="area">')
    bad(tmp_path, '<shape type="cube"><emitter type="area">\n<rgb name="radiance" '
                  'value="1, -2, 1"/></emitter></shape>', "radiance", "must not be negative")
    bad(tmp_path, '<emitter type="constant">\n<spectrum name="radiance" value="-1"/></emitter>',
        "radiance", "must not be negative")
    bad(tmp_path, '<emitter type="area"/>', "area", "nested inside a <shape>")
    bad(tmp_path, '<emitter type="constant"/>\n<emitter type="constant" id="second"/>', "second",
        "only one environment")


def test_sensor_errors(tmp_path):
    path = tmp_path / "nosensor.xml"
    path.write_text('<scene version="3.0.0"><shape type="cube"/></scene>')
    with pytest.raises(SceneError, match="nosensor.xml: the scene has no <sensor>"):
        load_description(path)
    bad(tmp_path, "", "orthographic", "only perspective",
        sensor='<sensor type="orthographic"/>')
    bad(tmp_path, "", "fov_axis", "unknown fov_axis",
        sensor=SENSOR.replace("<film", '<string name="fov_axis" value="z"/>\n<film'))
    bad(tmp_path, "", "width", "'width' must be positive",
        sensor=SENSOR.replace('name="width" value="32"', 'name="width" value="0"'))


# --- hostile input: corrupt meshes, numbers float32 cannot hold, degenerate cameras -------

TRIANGLE_PLY = ply_text(False)
PLY_FACES = "3 0 1 2\n3 0 2 3\n3 3 2 4\n"
TRIANGLE_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def binary_ply_bytes(tmp_path, positions, faces):
    write_binary_ply(tmp_path / "b.ply", positions, faces)
    return (tmp_path / "b.ply").read_bytes()


def mesh_error(tmp_path, name, data, *fragments):
    """A shape reading ``name`` (holding ``data``) fails naming the file at its element."""
    (tmp_path / name).write_bytes(data if isinstance(data, bytes) else data.encode())
    body = (f'<shape type="{name.rsplit(".", 1)[1]}">\n<string name="filename" value="{name}"/>'
            '</shape>')
    return bad(tmp_path, body, f'value="{name}"', f'cannot read mesh file "{tmp_path / name}": ',
               *fragments)


@pytest.mark.parametrize("name, data, fragment", [
    ("garbage.obj", np.random.default_rng(1).bytes(2000), "no faces"),
    ("words.obj", "This is not a mesh.\nIt has no vertices or faces.\n", "no faces"),
    ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    ("beyond.obj", TRIANGLE_OBJ.replace("f 1 2 3", "f 1 2 4"), "missing vertex"),
    ("before.obj", TRIANGLE_OBJ.replace("f 1 2 3", "f -1 -2 -4"), "missing vertex"),
    ("huge.obj", TRIANGLE_OBJ.replace("v 1 0 0", "v 1e39 0 0"), "beyond float32's range"),
    ("infinite.obj", TRIANGLE_OBJ.replace("v 1 0 0", "v 1 -inf 0"), "NaN, Inf"),
    ("text.ply", "ply? no, plain text\n", "not a PLY file"),
    ("garbage.ply", b"ply\n" + np.random.default_rng(2).bytes(500), "PLY"),
    ("truncated.ply", TRIANGLE_PLY[:-12], "truncated"),
    ("trailing.ply", TRIANGLE_PLY + "3 0 1 2\n", "trailing content"),
    ("nofaces.ply", TRIANGLE_PLY.replace("face 3", "face 0").replace(PLY_FACES, ""), "no faces"),
    ("beyond.ply", TRIANGLE_PLY.replace("3 3 2 4", "3 3 2 5"), "does not exist"),
    ("negative.ply", TRIANGLE_PLY.replace("3 3 2 4", "3 3 2 -1"), "does not exist"),
    ("fraction.ply", TRIANGLE_PLY.replace("3 3 2 4", "3 3 2 3.5"), "fractional"),
    ("mixed.ply", TRIANGLE_PLY.replace("3 3 2 4", "4 3 2 4 1"), "rows of different lengths"),
    ("huge.ply", TRIANGLE_PLY.replace("0.5 2 -0.3", "0.5 2e39 -0.3"), "beyond float32's range"),
    ("badtype.ply", TRIANGLE_PLY.replace("property float z", "property real z"),
     'unexpected PLY header line "property real z"'),
])
def test_corrupt_mesh_files_are_errors(tmp_path, name, data, fragment):
    mesh_error(tmp_path, name, data, fragment)


def test_corrupt_binary_ply_is_an_error(tmp_path):
    data = binary_ply_bytes(tmp_path, [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)])
    mesh_error(tmp_path, "cut.ply", data[:-5], "truncated")
    mesh_error(tmp_path, "far.ply", binary_ply_bytes(tmp_path, [(0, 0, 0), (1, 0, 0)], [(0, 1, 2)]),
               "does not exist")


def test_ply_polygons_are_fans_in_either_byte_order(tmp_path):
    quads = TRIANGLE_PLY.replace("face 3", "face 1").replace(PLY_FACES, "4 0 1 2 3\n")
    (tmp_path / "quad.ply").write_text(quads)
    positions = [(0, 0, 0), (2, 0, 0), (0, 3, 0)]
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\n"
              "property double y\nproperty double z\nelement face 1\n"
              "property list uchar uint vertex_indices\nend_header\n")
    (tmp_path / "be.ply").write_bytes(header.encode() + struct.pack(">9d", *np.ravel(positions))
                                      + struct.pack(">B3I", 3, 0, 1, 2))
    d = load_quiet(write_scene(tmp_path, '<shape type="ply"><string name="filename" '
                               'value="quad.ply"/></shape><shape type="ply"><string '
                               'name="filename" value="be.ply"/></shape>'))
    np.testing.assert_allclose(np.stack([d.p0, d.p1, d.p2], 1)[:2, :, :2],
                               [[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]])
    np.testing.assert_allclose([d.p0[2], d.p1[2], d.p2[2]], positions)


@pytest.mark.parametrize("body, marker, fragment", [
    ('<emitter type="constant">\n<rgb name="radiance" value="1e39, 1, 1"/></emitter>',
     'name="radiance"', 'value "1e39" is beyond'),
    ('<shape type="cube"><emitter type="area">\n<spectrum name="radiance" value="-1e39"/>'
     '</emitter></shape>', 'name="radiance"', 'value "-1e39" is beyond'),
    ('<shape type="cube"><bsdf type="diffuse">\n<rgb name="reflectance" value="1e400"/></bsdf>'
     '</shape>', 'name="reflectance"', 'value "1e400" is beyond'),
    ('<shape type="rectangle"><transform name="to_world">\n<translate x="1" y="4e38"/>'
     '</transform></shape>', "<translate", 'y "4e38" is beyond'),
    ('<shape type="rectangle"><transform name="to_world">\n<lookat origin="1e39, 0, 0" '
     'target="0, 0, 0"/></transform></shape>', "<lookat", 'origin "1e39" is beyond'),
])
def test_numbers_beyond_float32_are_errors(tmp_path, body, marker, fragment):
    bad(tmp_path, body, marker, fragment, "float32's range (±3.4e38)")


@pytest.mark.parametrize("value, fragment", [
    ("inf", "must be finite"), ("-Infinity", "must be finite"), ("nan", "must be finite"),
    ("1_0", "could not parse"), ("\u0661\u0662", "could not parse"), ("0x1p3", "could not parse"),
])
def test_float_spellings_python_accepts_and_mitsuba_does_not(tmp_path, value, fragment):
    bad(tmp_path, '<shape type="cube"><bsdf type="dielectric">\n'
                  f'<float name="int_ior" value="{value}"/></bsdf></shape>', "int_ior", fragment)


@pytest.mark.parametrize("value", ["9223372036854775808", "-9223372036854775809", "9" * 5000])
def test_integers_beyond_64_bits_are_errors(tmp_path, value):
    bad(tmp_path, f'<integrator type="path">\n<integer name="max_depth" value="{value}"/>'
                  '</integrator>', "max_depth", "beyond the 64-bit range")


def test_transforms_that_overflow_float32_are_errors(tmp_path):
    bad(tmp_path, rect_ops('<scale value="1e30"/><scale value="1e30"/>'), "<transform",
        "composed matrix is not finite in float32")
    with pytest.warns(UserWarning, match="not unit length"):
        bad(tmp_path, rect_ops('<rotate x="1e20" angle="30"/>'), "<transform",
            "composed matrix is not finite in float32")


def camera(tmp_path, ops, **film):
    size = {"width": 32, "height": 24, **film}
    sensor = (SENSOR.replace('value="32"', f'value="{size["width"]}"')
              .replace('value="24"', f'value="{size["height"]}"')
              .replace("<film", f'<transform name="to_world">\n{ops}\n</transform><film'))
    return write_scene(tmp_path, '<shape type="cube"/>', sensor=sensor)


@pytest.mark.parametrize("ops", [
    '<scale value="0"/><lookat origin="0, 0, 5" target="0, 0, 0"/>',
    '<lookat origin="0, 0, 5" target="0, 0, 0"/><scale value="2"/>',
    '<scale x="1" y="1" z="1.01"/>',
    '<matrix value="1 0 0 0  0 1 0 0  0 0 0 0  0 0 0 1"/>',
    '<matrix value="1 0.5 0 0  0 1 0 0  0 0 1 0  0 0 0 1"/>',
])
def test_camera_that_scales_or_is_singular_is_an_error(tmp_path, ops):
    path = camera(tmp_path, ops)
    expect_error(path, '<transform name="to_world">', "the sensor's to_world scales, shears "
                                                      "or is singular")


def test_camera_transforms_are_refused_and_accepted_as_in_mitsuba(tmp_path, mi):
    mirrored = camera(tmp_path, '<scale x="-1"/><lookat origin="1, 2, 3" target="0, 0, 0"/>')
    d = load_quiet(mirrored)
    np.testing.assert_allclose(d.camera.to_world, np.array(
        mi.traverse(mi.load_file(str(mirrored)))["cam.to_world"].matrix), atol=1e-6)
    scaled = camera(tmp_path, '<scale value="2"/>')
    with pytest.raises(Exception, match="Scale factors in the camera-to-world"):
        mi.load_file(str(scaled))
    with pytest.raises(SceneError, match="to_world scales"):
        load_description(scaled)


@pytest.mark.parametrize("ops, fragment", [
    ('<lookat origin="1, 2, 3" target="1, 2, 3"/>', "origin and target coincide"),
    ('<lookat origin="0, 0, 0" target="0, 0, 5" up="0, 0, 1"/>', "parallel"),
    ('<lookat origin="0, 0, 0" target="0.1, 0.2, 0.3" up="1, 2, 3"/>', "parallel"),
    ('<lookat origin="0, 0, 0" target="0, 0, 5" up="0, 0, 0"/>', "zero or parallel"),
])
def test_degenerate_lookat_is_an_error(tmp_path, ops, fragment):
    expect_error(camera(tmp_path, ops), "<lookat", fragment)


@pytest.mark.parametrize("fov", ["0", "-10", "180", "200"])
def test_fov_outside_0_180_is_an_error(tmp_path, fov):
    path = write_scene(tmp_path, "", sensor=SENSOR.replace('value="45"', f'value="{fov}"'))
    expect_error(path, 'name="fov"', "'fov' must be in (0, 180)")


def test_film_beyond_the_renderers_pixel_count_is_an_error(tmp_path):
    expect_error(camera(tmp_path, "", width=65536, height=65536), "<film",
                 "65536×65536 pixels is beyond")
    expect_error(camera(tmp_path, "", height=0), "height", "'height' must be positive")


# --- hostile input: the renderer's float32 limits, odd XML --------------------------------

def test_world_beyond_float32_squared_distances_is_an_error(tmp_path):
    bad(tmp_path, '<shape type="cube" id="huge">\n<transform name="to_world"><scale value="1e30"/>'
                  '</transform></shape>', 'id="huge"', "beyond ±1e+18", "squared distances")
    bad(tmp_path, '<shape type="cube" id="far">\n<transform name="to_world"><scale value="1e38"/>'
                  '<translate x="3e38"/></transform></shape>', 'id="far"', "NaN, Inf or beyond")
    expect_error(camera(tmp_path, '<translate x="1e19"/>'), "<transform", "beyond ±1e+18")


def test_tiny_triangles_are_degenerate_and_tiny_transforms_turn_normals(tmp_path):
    from jaxppg.render.scene import build_scene
    (tmp_path / "n.obj").write_text(OBJ_NORMALS)
    path = write_scene(tmp_path, '<shape type="cube" id="speck"><transform name="to_world">'
                                 '<scale value="1e-20"/></transform></shape><shape type="obj">'
                                 '<string name="filename" value="n.obj"/><transform '
                                 'name="to_world"><scale value="1e-186"/></transform></shape>'
                                 '<shape type="rectangle"/>')
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warnings.simplefilter("error", RuntimeWarning)
        d = load_description(path)
        build_scene(d)
    assert len(d.p0) == 2
    assert any('id="speck">: dropped 12 degenerate' in str(w.message) for w in caught)


def test_bright_environment_in_a_large_scene_loads_without_numpy_warnings(tmp_path):
    from jaxppg.render.scene import build_scene
    path = write_scene(tmp_path, '<shape type="cube"><transform name="to_world"><scale '
                                 'value="1e17"/></transform></shape><emitter type="constant">'
                                 '<rgb name="radiance" value="1e30"/></emitter>')
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene = build_scene(load_description(path))
    assert np.isfinite(float(scene.arrays.lights.env_pmf))


@pytest.mark.parametrize("encoding", ["foo", "shift_jis", "rot13", "idna"])
def test_unsupported_xml_encoding_is_an_error(tmp_path, encoding):
    path = tmp_path / "enc.xml"
    path.write_text(f'<?xml version="1.0" encoding="{encoding}"?>\n<scene version="3.0.0"/>')
    with pytest.raises(SceneError, match=r"enc.xml:1: unsupported XML encoding"):
        load_description(path)


def test_deep_nesting_is_an_error(tmp_path):
    depth = 1200
    body = ('<shape type="cube">' + '<bsdf type="twosided">' * depth + '<bsdf type="diffuse"/>'
            + "</bsdf>" * depth + "</shape>")
    bad(tmp_path, body, "<shape", "nested more than 100 deep")


def test_signalling_nan_in_a_binary_ply_is_an_error_without_numpy_warnings(tmp_path):
    data = binary_ply_bytes(tmp_path, [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)])
    at = data.index(b"end_header\n") + len(b"end_header\n") + 12     # the second vertex's x
    data = data[:at] + struct.pack("<I", 0x7F800001) + data[at + 4:]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        mesh_error(tmp_path, "snan.ply", data, "1 vertex position(s) are NaN")


@pytest.mark.parametrize("name", ["max_depth", "rr_depth"])
def test_integers_plugins_read_in_32_bits_are_bounded_as_in_mitsuba(tmp_path, name):
    bad(tmp_path, f'<integrator type="path">\n<integer name="{name}" value="2147483648"/>'
                  '</integrator>', name, f"parameter '{name}' is beyond the 32-bit range")


def test_messages_quoting_line_breaks_stay_on_one_line(tmp_path):
    message = bad(tmp_path, '<shape type="cube"><bsdf type="dielectric">\n<float '
                            'name="int_ior" value="1&#10;2&#x2028;"/></bsdf></shape>', "int_ior",
                  r'value "1\n2\u2028"')
    assert len(message.splitlines()) == 1


def test_emitting_shape_without_bsdf_reflects_nothing_as_in_mitsuba(tmp_path):
    """Mitsuba 3 gives an area-emitting shape with no BSDF one that reflects nothing: the
    same scene renders identically there with an explicit black diffuse and differently with
    the default diffuse 0.5 (checked against Mitsuba itself)."""
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    light = ('<shape type="rectangle"><transform name="to_world"><rotate x="1" angle="90"/>'
             '<translate y="1"/></transform><emitter type="area"><rgb name="radiance" value="1"/>'
             '</emitter>{bsdf}</shape>')
    floor = '<shape type="rectangle"><transform name="to_world"><rotate x="1" angle="-90"/></transform></shape>'
    sensor = ('<sensor type="perspective"><transform name="to_world"><lookat origin="0, 0.5, 2" '
              'target="0, 0.2, 0" up="0, 1, 0"/></transform><film type="hdrfilm"><integer name="width" '
              'value="8"/><integer name="height" value="8"/><rfilter type="box"/></film></sensor>')
    means = {}
    for label, bsdf in (("none", ""), ("black", '<bsdf type="diffuse"><float name="reflectance" value="0"/></bsdf>'),
                        ("grey", '<bsdf type="diffuse"/>')):
        path = tmp_path / f"{label}.xml"
        path.write_text(f'<scene version="3.0.0"><integrator type="path"/>{sensor}{light.format(bsdf=bsdf)}{floor}</scene>')
        means[label] = float(np.asarray(mi.render(mi.load_file(str(path)), spp=64, seed=1)).mean())
        if label == "none":
            d = load_description(path)
            light_material = d.bsdfs[d.material[d.emitter >= 0][0]]
            assert light_material.kind == "diffuse" and tuple(light_material.reflectance) == (0.0, 0.0, 0.0)
            floor_material = d.bsdfs[d.material[d.emitter < 0][0]]
            assert tuple(floor_material.reflectance) == (0.5, 0.5, 0.5)
    assert means["none"] == means["black"] and means["grey"] > means["none"]


# --- perspective parameters a pinhole camera reads and does not use -----------------------

@pytest.mark.parametrize("extra", [
    '<float name="fov" value="33"/><float name="focus_distance" value="3"/>',
    '<float name="fov" value="33"/><integer name="focus_distance" value="3"/>',
    '<float name="fov" value="33"/><float name="shutter_open" value="0.1"/>'
    '<float name="shutter_close" value="0.5"/>',
    '<string name="focal_length" value="35mm"/>',
    '<string name="focal_length" value="20"/><float name="focus_distance" value="2"/>',
])
def test_perspective_parameters_mitsuba_reads(tmp_path, mi, extra):
    sensor = SENSOR.replace('<float name="fov" value="45"/>', extra)
    path = write_scene(tmp_path, '<shape type="cube"/>', sensor=sensor)
    params = mi.traverse(mi.load_file(str(path)))
    assert load_quiet(path).camera.fov_x_degrees == pytest.approx(params["cam.x_fov"], rel=1e-5)


@pytest.mark.parametrize("extra, marker, fragment", [
    ('<float name="aperture_radius" value="0.1"/>', "aperture_radius",
     "unsupported parameter 'aperture_radius'"),
    ('<string name="focus_distance" value="3"/>', "focus_distance", "wrong type"),
    ('<float name="shutter_open" value="0.6"/>', "<sensor", "shutter_open <= shutter_close"),
    ('<string name="focal_length" value="35mm"/><float name="fov" value="30"/>', "focal_length",
     "either 'fov' or 'focal_length'"),
    ('<string name="focal_length" value="0mm"/>', "focal_length", "must be positive"),
    ('<string name="focal_length" value="35cm"/>', "focal_length", "could not parse"),
    ('<string name="focal_length" value="35mm"/><string name="fov_axis" value="y"/>',
     "fov_axis", "unsupported parameter 'fov_axis'"),
])
def test_perspective_parameters_mitsuba_refuses(tmp_path, mi, extra, marker, fragment):
    sensor = SENSOR.replace('<float name="fov" value="45"/>', extra)
    path = write_scene(tmp_path, "", sensor=sensor)
    with pytest.raises(RuntimeError):
        mi.load_file(str(path))
    expect_error(path, marker, fragment)


# --- <include> and <path> ---------------------------------------------------------------

TRIANGLE_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def scene_file(path, body, version="3.0.0"):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f'<scene version="{version}">\n{body}\n</scene>\n')
    return path


def obj_shape(filename, extra=""):
    return f'<shape type="obj"><string name="filename" value="{filename}"/>{extra}</shape>'


def test_include_is_resolved_as_in_mitsuba(tmp_path, mi):
    """An include is found beside the including file; its <scene> children take its place,
    another root element takes it itself; mesh files are found from the main file's folder
    (in an included file too), and defaults are scene-wide."""
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "a.obj").write_text(TRIANGLE_OBJ)
    (tmp_path / "parts" / "deeper").mkdir(parents=True)
    (tmp_path / "parts" / "deeper" / "d.obj").write_text(TRIANGLE_OBJ.replace("0 1 0", "0 2 0"))
    scene_file(tmp_path / "parts" / "shapes.xml",
               '<default name="mesh" value="meshes/a.obj"/>\n<include filename="more.xml"/>')
    scene_file(tmp_path / "parts" / "more.xml", obj_shape("parts/deeper/d.obj",
                                                          '<ref id="red"/>'))
    (tmp_path / "parts" / "red.xml").write_text(
        '<bsdf version="3.0.0" type="diffuse" id="red"><rgb name="reflectance" '
        'value="0.8, 0.1, 0.1"/></bsdf>')
    main = scene_file(tmp_path / "main.xml", SENSOR + '\n<include filename="parts/red.xml"/>\n'
                      '<include filename="parts/shapes.xml"/>\n' + obj_shape("$mesh"))
    d = load_quiet(main)
    scene = mi.load_file(str(main), optimize=False)
    assert len(d.p0) == len(scene.shapes()) == 2
    area = 0.5 * np.linalg.norm(np.cross(d.p1 - d.p0, d.p2 - d.p0), axis=1)
    np.testing.assert_allclose(sorted(area), sorted(sh.surface_area() for sh in scene.shapes()),
                               rtol=1e-6)
    assert d.bsdfs[d.material[0]].reflectance == (0.8, 0.1, 0.1)
    d = load_quiet(main, mesh="parts/deeper/d.obj")       # --set of an included default
    assert len(d.p0) == 2 and np.all(d.p2[:, 1] == 2)


def test_mesh_files_of_an_included_file_are_found_from_the_main_file(tmp_path, mi):
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "m.obj").write_text(TRIANGLE_OBJ)
    scene_file(tmp_path / "parts" / "part.xml", obj_shape("m.obj"))
    main = scene_file(tmp_path / "main.xml", SENSOR + '\n<include filename="parts/part.xml"/>')
    with pytest.raises(RuntimeError, match="m.obj"):
        mi.load_file(str(main))
    with pytest.raises(SceneError, match=r'parts/part.xml:2: <string name="filename" '
                                         r'value="m.obj">: mesh file "m.obj" not found'):
        load_description(main)


def test_path_adds_a_folder_as_in_mitsuba(tmp_path, mi):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "a.obj").write_text(TRIANGLE_OBJ)
    (tmp_path / "parts").mkdir()
    scene_file(tmp_path / "parts" / "part.xml", obj_shape("a.obj"))
    main = scene_file(tmp_path / "main.xml", SENSOR + '\n<path value="meshes"/>\n'
                      + obj_shape("a.obj") + '\n<path value="parts"/>\n'
                      '<include filename="part.xml"/>')
    assert len(mi.load_file(str(main)).shapes()) == 2
    assert len(load_quiet(main).p0) == 2
    bad(tmp_path, '<path value="nowhere"/>', "nowhere", 'folder "nowhere" not found')
    bad(tmp_path, '<shape type="cube"><path value="meshes"/></shape>', "<path",
        "<path> must be a child of <scene>")


def test_include_errors_name_both_files(tmp_path):
    main = scene_file(tmp_path / "main.xml", SENSOR + '\n<include filename="a.xml"/>')
    scene_file(tmp_path / "a.xml", '<shape type="cube"/>\n<include filename="sub/b.xml"/>')
    scene_file(tmp_path / "sub" / "b.xml", '<include filename="../main.xml"/>')
    with pytest.raises(SceneError) as info:
        load_description(main)
    message = str(info.value)
    assert "b.xml:2: <include" in message and "forms a cycle" in message
    assert "main.xml → " in message and message.endswith("main.xml")
    assert len(message.splitlines()) == 1
    scene_file(tmp_path / "a.xml", '<include filename="nothere.xml"/>')
    with pytest.raises(SceneError, match=r'a.xml:2: <include filename="nothere.xml">: included '
                                         r'file "nothere.xml" not found \(looked in'):
        load_description(main)
    scene_file(tmp_path / "a.xml", "<shape type='cube'>")
    with pytest.raises(SceneError, match=r"a.xml:3: malformed XML"):
        load_description(main)
    bad(tmp_path, '<include filename="x.xml" id="y"/>', "<include", 'unexpected attribute "id"')


def test_include_of_itself_is_a_cycle(tmp_path):
    path = scene_file(tmp_path / "self.xml", SENSOR + '\n<include filename="self.xml"/>')
    expect_error(path, "<include", 'including "', "forms a cycle")


def test_defaults_in_included_files(tmp_path):
    """As in Mitsuba 3, a <default> serves what follows it in document order in any file;
    an override of a name no file declares is named as such."""
    scene_file(tmp_path / "params.xml", '<default name="res" value="12"/>')
    sensor = SENSOR.replace('value="32"', 'value="$res"')
    main = scene_file(tmp_path / "main.xml", '<include filename="params.xml"/>\n' + sensor)
    assert load_quiet(main).camera.width == 12
    assert load_quiet(main, res=20).camera.width == 20
    early = scene_file(tmp_path / "early.xml", sensor + '\n<include filename="params.xml"/>')
    expect_error(early, "$res", "undefined parameter $res")
    assert load_quiet(early, res=9).camera.width == 9
    with pytest.raises(SceneError, match=r'unknown scene parameter\(s\) "spp": neither the file '
                                         r"nor a file it includes"):
        load_description(main, spp=4)


# --- files older than version 2.0.0 -----------------------------------------------------

OLD_SCENE = """<integrator type="path"><integer name="{maxDepth}" value="3"/>
    <boolean name="{hideEmitters}" value="true"/></integrator>
<sensor type="perspective" id="cam"><float name="fov" value="30"/>
    <string name="{fovAxis}" value="y"/><float name="{nearClip}" value="0.1"/>
    <transform name="{toWorld}"><lookat origin="0, 1, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <sampler type="independent"><integer name="{sampleCount}" value="9"/></sampler>
    <film type="hdrfilm"><integer name="width" value="20"/><integer name="height" value="10"/>
        <rfilter type="box"/></film></sensor>
<shape type="cube"><boolean name="{faceNormals}" value="true"/>
    <bsdf type="diffuse"><rgb name="{diffuseReflectance}" value="0.2, 0.3, 0.4"/></bsdf></shape>
<shape type="rectangle"><bsdf type="dielectric"><float name="{intIOR}" value="1.3"/>
    <string name="{extIOR}" value="air"/></bsdf></shape>"""
OLD_NAMES = ["maxDepth", "hideEmitters", "fovAxis", "nearClip", "toWorld", "sampleCount",
             "faceNormals", "diffuseReflectance", "intIOR", "extIOR"]
NEW_NAMES = ["max_depth", "hide_emitters", "fov_axis", "near_clip", "to_world", "sample_count",
             "face_normals", "reflectance", "int_ior", "ext_ior"]


@pytest.mark.parametrize("name, expected", [
    ("maxDepth", "max_depth"), ("intIOR", "int_ior"), ("toWorld", "to_world"),
    ("already_snake", "already_snake"), ("HDRFilm", "HDRFilm"), ("fooBARBaz", "foo_barbaz"),
    ("uoffset", "uoffset"), ("a1B", "a1B"), ("éB", "éB")])
def test_snake_case_is_mitsubas(name, expected):
    from jaxppg.scene.upgrade import snake_case
    assert snake_case(name) == expected


def test_files_before_version_2_are_upgraded_as_in_mitsuba(tmp_path, mi):
    old = scene_file(tmp_path / "old.xml", OLD_SCENE.format(**dict(zip(OLD_NAMES, OLD_NAMES))),
                     version="0.6.0")
    new = scene_file(tmp_path / "new.xml", OLD_SCENE.format(**dict(zip(OLD_NAMES, NEW_NAMES))))
    d_old, d_new = load_quiet(old), load_quiet(new)
    for field in ("p0", "p1", "p2", "n0", "material"):
        np.testing.assert_array_equal(getattr(d_old, field), getattr(d_new, field))
    assert d_old.bsdfs == d_new.bsdfs and d_old.integrator == d_new.integrator
    assert (d_old.camera.fov_x_degrees, d_old.spp) == (d_new.camera.fov_x_degrees, d_new.spp) \
        and d_old.integrator.params["max_depth"] == 3
    params = mi.traverse(mi.load_file(str(old)))
    assert d_old.camera.fov_x_degrees == pytest.approx(params["cam.x_fov"], rel=1e-5)
    np.testing.assert_allclose(d_old.camera.to_world, np.array(params["cam.to_world"].matrix),
                               atol=1e-6)


def test_version_2_files_are_read_as_they_are_as_in_mitsuba(tmp_path, mi):
    path = scene_file(tmp_path / "two.xml", OLD_SCENE.format(**dict(zip(OLD_NAMES, OLD_NAMES))),
                      version="2.0.0")
    # Mitsuba 3 builds plugins in parallel: the first old name it reports varies
    with pytest.raises(RuntimeError, match="|".join(OLD_NAMES)):
        mi.load_file(str(path))
    expect_error(path, "faceNormals", "unsupported parameter 'faceNormals'")
    renamed = scene_file(tmp_path / "two.xml",
                         OLD_SCENE.format(**dict(zip(OLD_NAMES, NEW_NAMES))), version="2.1.0")
    assert load_quiet(renamed).spp == 9


def test_an_included_old_file_is_upgraded_alone(tmp_path):
    scene_file(tmp_path / "old.xml", '<bsdf type="dielectric" id="glass"><float name="intIOR" '
                                     'value="1.3"/></bsdf>', version="0.5.0")
    main = scene_file(tmp_path / "main.xml", SENSOR + '\n<include filename="old.xml"/>\n'
                      '<shape type="cube"><ref id="glass"/></shape>')
    assert load_quiet(main).bsdfs[0].eta == pytest.approx(1.3 / 1.000277, rel=1e-6)
    scene_file(tmp_path / "old.xml", '<shape type="cube"><boolean name="faceNormals" '
                                     'value="true"/></shape>', version="3.0.0")
    with pytest.raises(SceneError, match=r"old.xml:2: .*unsupported parameter 'faceNormals'"):
        load_description(main)


@pytest.mark.parametrize("version", ["4.0.0", "abc", "3.0.0.1", ""])
def test_unsupported_versions_are_errors(tmp_path, version):
    path = scene_file(tmp_path / "v.xml", SENSOR, version=version)
    expect_error(path, "<scene", f'unsupported scene version "{version}"')


# --- messages quote long values shortened -----------------------------------------------

LONG = ", ".join(f"{400 + 10 * i}:0.{i % 10}" for i in range(150))    # about 1,500 characters


@pytest.mark.parametrize("body, marker", [
    (f'<shape type="cube"><bsdf type="diffuse"><spectrum name="reflectance" value="{LONG}, x"/>'
     "</bsdf></shape>", "<spectrum"),
    (f'<shape type="cube"><bsdf type="diffuse"><float name="reflectance" value="{LONG}"/>'
     "</bsdf></shape>", "reflectance"),
    (f'<shape type="cube"><bsdf type="{"x" * 1500}"/></shape>', "<bsdf"),
    (f'<shape type="cube"><bsdf type="dielectric"><string name="int_ior" value="{"g" * 900}"/>'
     "</bsdf></shape>", "int_ior"),
    (f'<shape type="obj"><string name="filename" value="{"m" * 900}.obj"/></shape>', "filename"),
    (f'<shape type="cube"><float name="{"n" * 900}" value="1"/></shape>', "nnn"),
    (f'<shape type="cube" id="{"i" * 900}"/><shape type="cube" id="{"i" * 900}"/>', "<shape"),
    (f'<include filename="{"f" * 900}.xml"/>', "<include"),
])
def test_long_values_are_shortened_in_messages(tmp_path, body, marker):
    message = bad(tmp_path, body, marker)
    assert "…" in message and len(message) < 400 + len(str(tmp_path)) * 4, message


def test_long_values_are_shortened_in_mesh_errors(tmp_path):
    (tmp_path / "long.obj").write_text("v 0 0 0\nv 1 0 0\nv " + "9" * 2000 + "x 0 0\n")
    message = bad(tmp_path, obj_shape("long.obj"), "long.obj", "could not parse")
    assert "…" in message and len(message) < 400 + len(str(tmp_path)) * 2, message


# --- repeated warnings ------------------------------------------------------------------

def test_repeated_warnings_are_summarised_once_per_kind(tmp_path):
    (tmp_path / "d.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nf 1 2 3\nf 1 2 4\n")
    shapes = "\n".join(obj_shape("d.obj").replace('type="obj"', f'type="obj" id="m{i}"')
                       for i in range(5))
    scene_file(tmp_path / "more.xml", shapes.replace('id="m', 'id="more'))
    rotate = '<shape type="rectangle"><transform name="to_world"><rotate x="2" angle="5"/>' \
             '</transform></shape>'
    path = write_scene(tmp_path, f'{shapes}\n<include filename="more.xml"/>\n{rotate}\n{rotate}')
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        d = load_description(path)
    assert len(d.p0) == 10 + 4
    messages = [str(w.message) for w in caught]
    assert len(messages) == 2, messages
    degenerate = next(m for m in messages if "degenerate" in m)
    assert degenerate.startswith("dropped degenerate triangles, 10 times: ")
    assert f'scene.xml:{line_of(path, "m0")}: <shape type="obj" id="m0">: dropped 1 ' \
           "degenerate triangle(s) of 2; " in degenerate
    assert degenerate.count("dropped 1 degenerate") == 3 and degenerate.endswith("and 7 more")
    rotation = next(m for m in messages if "rotation" in m)
    assert rotation.startswith("rotation axes that are not unit length, 2 times: ")
    assert all(len(m.splitlines()) == 1 for m in messages)


@pytest.mark.parametrize("element", ['<spectrum name="radiance" value="4"/>',
                                     '<float name="radiance" value="4"/>',
                                     '<rgb name="radiance" value="4, 2, 1"/>'])
def test_emitter_colours_are_read_as_mitsuba_reads_them(tmp_path, element):
    """A uniform ``<spectrum>`` on an emitter is not grey in Mitsuba 3's RGB variants (a flat
    spectrum under sRGB's D65 white point); ``<float>`` and ``<rgb>`` are taken as given."""
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    path = write_scene(tmp_path, f'<emitter type="constant">{element}</emitter>')
    ours = load_description(path).env_radiance
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(0, 0, 1)
    theirs = np.array(mi.load_file(str(path)).emitters()[0].eval(si))
    np.testing.assert_allclose(ours, theirs, rtol=1e-5)
