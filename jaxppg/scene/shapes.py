"""Shapes of the Mitsuba 3 subset as triangle meshes, and their world-space triangles.

``rectangle`` is [-1, 1]² at z = 0 with normal +z; ``cube`` is [-1, 1]³ with flat outward
normals; ``obj`` files are read here, ``ply`` files by `ply`. As in Mitsuba 3, a mesh file's
vertex normals become shading normals; when a file has none (and ``face_normals`` is false)
they are recomputed in world space, weighting each face normal by the angle it spans at the
vertex (Thürmer & Wüthrich 1998, Mitsuba's ``Mesh::recompute_vertex_normals``).
"""
from dataclasses import dataclass

import numpy as np

from . import transform
from .xml import FLOAT32_MAX

# World coordinates stay within ±1e18, so that the renderer's float32 squared distances and
# areas (up to 12 · 1e36) do not overflow.
WORLD_LIMIT = 1e18
# Smaller triangles are degenerate: the renderer's float32 intersection data holds 1 / (2 area).
MIN_DOUBLE_AREA = 1e-30


@dataclass
class Mesh:
    """Object-space mesh: ``positions`` [V, 3], ``faces`` [F, 3], optional ``normals`` [V, 3]
    and ``texcoords`` [V, 2]."""
    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    texcoords: np.ndarray | None = None


@dataclass
class Triangles:
    """World-space triangles: vertices ``p0, p1, p2`` and unit shading normals ``n0, n1, n2``
    (each [T, 3] float64), and the uv of each corner, ``uv`` [T, 3, 2]. The geometric normal
    is ``normalize((p1 − p0) × (p2 − p0))``."""
    p0: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    n0: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    uv: np.ndarray

    def __len__(self):
        return len(self.p0)

    def areas(self):
        return 0.5 * np.linalg.norm(np.cross(self.p1 - self.p0, self.p2 - self.p0), axis=1)


def rectangle() -> Mesh:
    """[-1, 1]² at z = 0, normal +z, uv = ((x + 1) / 2, (y + 1) / 2) as Mitsuba's."""
    p = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    return Mesh(p, np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0.0, 0.0, 1.0], (4, 1)),
                0.5 * (p[:, :2] + 1.0))


# Mitsuba 3's cube: each face's outward normal and four corners in its order, which fixes
# the face's uv square (its corners get uv (0, 1), (1, 1), (1, 0), (0, 0)) and its triangles
# (0 1 2) and (3 0 2).
_CUBE_FACES = (((0, -1, 0), ((1, -1, -1), (1, -1, 1), (-1, -1, 1), (-1, -1, -1))),
               ((0, 1, 0), ((1, 1, -1), (-1, 1, -1), (-1, 1, 1), (1, 1, 1))),
               ((1, 0, 0), ((1, -1, -1), (1, 1, -1), (1, 1, 1), (1, -1, 1))),
               ((0, 0, 1), ((1, -1, 1), (1, 1, 1), (-1, 1, 1), (-1, -1, 1))),
               ((-1, 0, 0), ((-1, -1, 1), (-1, 1, 1), (-1, 1, -1), (-1, -1, -1))),
               ((0, 0, -1), ((1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1))))


def cube() -> Mesh:
    """[-1, 1]³ as Mitsuba 3 builds it: six faces of four vertices, counter-clockwise seen
    from outside, with flat outward normals and a uv square per face."""
    positions = np.array([c for _, corners in _CUBE_FACES for c in corners], np.float64)
    normals = np.repeat(np.array([n for n, _ in _CUBE_FACES], np.float64), 4, axis=0)
    faces = np.array([[4 * f + a, 4 * f + b, 4 * f + c] for f in range(6)
                      for a, b, c in ((0, 1, 2), (3, 0, 2))])
    texcoords = np.tile([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]], (6, 1))
    return Mesh(positions, faces, normals, texcoords)


def _fan(polygon):
    """Triangulate a polygon as a fan around its first vertex (as Mitsuba's OBJ loader does)."""
    return [[polygon[0], polygon[i], polygon[i + 1]] for i in range(1, len(polygon) - 1)]


def _face_vertex(token: str, counts):
    """The 1-based ``(v, vt, vn)`` indices of a face's ``v/vt/vn`` token (0: not given;
    negative indices count back from the ``counts`` read so far). ``IndexError`` when one is
    out of range or the position is missing."""
    key = []
    for part, count in zip((token.split("/") + ["", ""])[:3], counts):
        i = int(part) if part else 0
        i = count + 1 + i if i < 0 else i
        if part and not 1 <= i <= count:
            raise IndexError(token)
        key.append(i)
    if key[0] == 0:
        raise IndexError(token)
    return tuple(key)


def read_obj(filename) -> Mesh:
    """A Wavefront OBJ with Mitsuba 3's vertex semantics.

    Each distinct ``v/vt/vn`` index triple of the faces becomes one vertex, numbered in order
    of first use; polygons are fans; ``vn`` normals are kept when the faces reference them.
    Raises ``ValueError`` on malformed lines, bad indices and what :func:`validate` refuses.
    """
    v, vn, vt = [], [], []
    keys, faces = {}, []
    with open(filename, "r", encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, 1):
            tokens = line.split()
            if not tokens:
                continue
            try:
                if tokens[0] in ("v", "vn", "vt"):
                    size = 2 if tokens[0] == "vt" else 3
                    values = [float(t) for t in tokens[1:1 + size]]
                    if len(values) != size:
                        raise ValueError
                    {"v": v, "vn": vn, "vt": vt}[tokens[0]].append(values)
                elif tokens[0] == "f":
                    counts = (len(v), len(vt), len(vn))
                    polygon = [keys.setdefault(_face_vertex(token, counts), len(keys)) for token in tokens[1:]]
                    if len(polygon) < 3:
                        raise ValueError
                    faces += _fan(polygon)
            except IndexError as e:
                raise ValueError(f"line {number}: face refers to a missing vertex "
                                 f"(\"{e.args[0]}\")") from None
            except ValueError:
                raise ValueError(f"line {number}: could not parse \"{line.strip()}\"") from None
    positions = np.array(v, np.float64).reshape(-1, 3)
    order = list(keys)
    vertex_positions = positions[[k[0] - 1 for k in order]].reshape(-1, 3)
    normals = texcoords = None
    if vn:
        table = np.vstack([np.zeros((1, 3)), np.array(vn, np.float64)])
        normals = table[[k[2] for k in order]]   # a vertex without vn gets 0 (face normal)
    if any(k[1] for k in order):
        table = np.vstack([np.zeros((1, 2)), np.array(vt, np.float64).reshape(-1, 2)])
        texcoords = table[[k[1] for k in order]]   # a vertex without vt gets (0, 0)
    return validate(Mesh(vertex_positions, np.array(faces, np.int64).reshape(-1, 3), normals,
                         texcoords))


def validate(mesh: Mesh) -> Mesh:
    """``mesh`` once checked: it has faces, its indices name its vertices, and its positions
    are finite in float32. Raises ``ValueError`` saying what is wrong."""
    if not len(mesh.faces):
        raise ValueError("the mesh has no faces")
    faces = mesh.faces
    if not (np.all(faces == np.round(faces)) and faces.min() >= 0
            and faces.max() < len(mesh.positions)):
        raise ValueError(f"a face refers to a vertex that does not exist (the mesh has "
                         f"{len(mesh.positions)} vertices)")
    bad = ~np.all(np.abs(mesh.positions) <= FLOAT32_MAX, axis=1)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} vertex position(s) are NaN, Inf or beyond "
                         "float32's range")
    if mesh.texcoords is not None and not np.all(np.isfinite(mesh.texcoords)):
        raise ValueError("texture coordinates are NaN or infinite")
    return Mesh(mesh.positions, faces.astype(np.int64), mesh.normals, mesh.texcoords)


def _unit_angle(a, b):
    """Angle between unit vectors ``a, b`` [N, 3], accurate near 0 and π (Mitsuba's unit_angle)."""
    d = np.einsum("ij,ij->i", a, b)
    half = 0.5 * np.linalg.norm(np.where((d < 0)[:, None], a + b, a - b), axis=1)
    theta = 2 * np.arcsin(np.clip(half, 0.0, 1.0))
    return np.where(d < 0, np.pi - theta, theta)


def _normalize_rows(v):
    length = np.linalg.norm(v, axis=1, keepdims=True)
    ok = np.isfinite(length) & (length > 0)
    return np.where(ok, v / np.where(ok, length, 1.0), 0.0)


def smooth_normals(positions, faces):
    """Angle-weighted vertex normals ``Σ_faces θ_v n_f`` normalised; 0 where undefined."""
    p = [positions[faces[:, k]] for k in range(3)]
    n = np.cross(p[1] - p[0], p[2] - p[0])
    valid = np.linalg.norm(n, axis=1) > 0
    n = _normalize_rows(n)
    acc = np.zeros_like(positions)
    for k in range(3):
        e1 = _normalize_rows(p[(k + 1) % 3] - p[k])
        e2 = _normalize_rows(p[(k + 2) % 3] - p[k])
        weight = np.where(valid, _unit_angle(e1, e2), 0.0)
        np.add.at(acc, faces[:, k], n * weight[:, None])
    return _normalize_rows(acc)


def world_triangles(mesh: Mesh, to_world, *, face_normals=False, flip_normals=False,
                    flip_tex_coords=False):
    """The mesh's triangles in world space, degenerate ones removed.

    Shading normals: the face normal when ``face_normals``; else the mesh's normals through
    the inverse transpose of ``to_world``; else smooth normals of the world-space mesh. A
    missing or zero shading normal falls back to the face normal. As in Mitsuba 3 (the
    ``rectangle`` included), a mirroring ``to_world`` turns the geometric normal but not the
    shading normals. ``flip_normals`` reverses the winding and negates the shading normals
    (Mitsuba flips both ``si.n`` and ``si.sh_frame.n``), its corners' uvs turning with them.
    Corner uvs are the mesh's texcoords, v ↦ 1 − v with ``flip_tex_coords``; without
    texcoords, (0, 0), (1, 0), (0, 1), so that a hit's uv is its barycentrics (b1, b2), as in
    Mitsuba 3. A triangle is degenerate when twice
    its area is ≤ 1e-8 · (longest edge)² or ≤ `MIN_DOUBLE_AREA`, evaluated on the
    float32-rounded vertices.

    Returns ``(Triangles, dropped_count)``; raises ``ValueError`` where ``to_world`` takes
    a vertex to NaN, Inf or beyond `WORLD_LIMIT`.
    """
    positions = transform.transform_points(to_world, mesh.positions)
    if not np.all(np.abs(positions) <= WORLD_LIMIT):
        raise ValueError(f"to_world maps vertex positions to NaN, Inf or beyond ±{WORLD_LIMIT:g} "
                         "(the renderer's float32 squared distances would overflow)")
    positions = positions.astype(np.float32).astype(np.float64)
    faces = mesh.faces
    p = [positions[faces[:, k]] for k in range(3)]
    cross = np.cross(p[1] - p[0], p[2] - p[0])
    ng = _normalize_rows(cross)

    if face_normals:
        vertex_normals = None
    elif mesh.normals is not None:
        finite = np.nan_to_num(mesh.normals, nan=0.0, posinf=0.0, neginf=0.0)
        vertex_normals = transform.transform_normals(to_world, finite)
    else:
        vertex_normals = smooth_normals(positions, faces)
    n = []
    for k in range(3):
        nk = ng if vertex_normals is None else vertex_normals[faces[:, k]]
        ok = np.linalg.norm(nk, axis=1) > 0.5
        n.append(np.where(ok[:, None], nk, ng))

    edge2 = np.max([np.sum((p[(k + 1) % 3] - p[k]) ** 2, axis=1) for k in range(3)], axis=0)
    keep = np.linalg.norm(cross, axis=1) > np.maximum(1e-8 * edge2, MIN_DOUBLE_AREA)
    if mesh.texcoords is None:
        uv = np.broadcast_to([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], (len(faces), 3, 2))
    else:
        texcoords = np.asarray(mesh.texcoords, np.float64).copy()
        if flip_tex_coords:
            texcoords[:, 1] = 1.0 - texcoords[:, 1]
        uv = texcoords[faces]
    if flip_normals:
        p[1], p[2], n[1], n[2] = p[2], p[1], n[2], n[1]
        n = [-x for x in n]
        uv = uv[:, [0, 2, 1]]
    tris = Triangles(*(x[keep] for x in p), *(x[keep] for x in n), uv[keep])
    return tris, int(len(faces) - keep.sum())
