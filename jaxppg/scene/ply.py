"""PLY meshes (ASCII and binary, either byte order), read strictly: a truncated body, a
fractional index, a face list longer or shorter than its count or trailing content is an
error, not a silently different mesh (lenient readers return one)."""
import numpy as np

from .shapes import Mesh, validate


# PLY scalar types (both spellings of the format's names) as numpy type codes.
_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4",
              "uint": "u4", "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1",
              "int16": "i2", "uint16": "u2", "int32": "i4", "uint32": "u4", "float32": "f4",
              "float64": "f8"}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _ply_header(data: bytes):
    """``(format, elements, body offset)`` of a PLY file; each element is
    ``(name, count, properties)``, a property ``(name, type)`` or ``(name, count type, type)``
    for a list."""
    end = data.find(b"end_header")
    newline = data.find(b"\n", end)
    if not data.startswith(b"ply") or end < 0 or newline < 0 or data[end + 10:newline].strip():
        raise ValueError("not a PLY file (no \"ply\" ... \"end_header\" header)")
    try:
        lines = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise ValueError("the PLY header is not ASCII text") from None
    if lines[0].strip() != "ply":
        raise ValueError("not a PLY file (the first line is not \"ply\")")
    form, elements = None, []
    for line in lines[1:]:
        t = line.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format" and form is None and len(t) == 3 and t[1] in _PLY_FORMATS \
                and t[2] == "1.0":
            form = t[1]
        elif t[0] == "element" and len(t) == 3 and t[2].isdigit():
            elements.append((t[1], int(t[2]), []))
        elif t[0] == "property" and elements and len(t) == 3 and t[1] in _PLY_TYPES:
            elements[-1][2].append((t[2], _PLY_TYPES[t[1]]))
        elif (t[0] == "property" and elements and len(t) == 5 and t[1] == "list"
              and t[2] in _PLY_TYPES and t[3] in _PLY_TYPES):
            elements[-1][2].append((t[4], _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
        else:
            raise ValueError(f"unexpected PLY header line \"{line.strip()}\"")
    if form is None:
        raise ValueError("the PLY header has no \"format ... 1.0\" line")
    for name, _, properties in elements:
        names = [p[0] for p in properties]
        if len(set(names)) != len(names):
            raise ValueError(f"PLY element \"{name}\" names a property twice")
    return form, elements, newline + 1


def _field_size(t, lst, order):
    """Bytes (binary) or numbers (ASCII) of one field of a row; ``lst`` is a list's
    ``(count type, length)``, None for a scalar."""
    if order is None:
        return 1 if lst is None else 1 + lst[1]
    size = np.dtype(t).itemsize
    return size if lst is None else np.dtype(lst[0]).itemsize + lst[1] * size


def _list_length(body, at, order, count_type):
    """The length stored at ``at``: the first row's length of a list property."""
    if order is None:
        if at >= len(body):
            raise ValueError("the PLY file is truncated")
        length = body[at]
    else:
        if at + np.dtype(count_type).itemsize > len(body):
            raise ValueError("the PLY file is truncated")
        length = np.frombuffer(body, order + count_type, 1, at)[0]
    if not 0 <= length < 2 ** 31 or length != int(length):
        raise ValueError(f"a PLY list has the invalid length {length}")
    return int(length)


def _ply_element(body, pos, order, count, properties):
    """One element's rows from ``pos``: ``({property: [count] or [count, length]}, new pos)``.

    ``body`` is the file's bytes (binary, byte ``order`` ``<`` or ``>``) or the numbers of an
    ASCII body (``order`` None). A list property has the length of its first row in every
    row (a mesh of triangles, or of quads, not of both)."""
    if not properties:
        return {}, pos
    layout = []
    for prop in properties:
        lst = None
        if len(prop) == 3:
            at = pos + sum(_field_size(t, n, order) for _, t, n in layout)
            lst = (prop[1], _list_length(body, at, order, prop[1]) if count else 0)
        layout.append((prop[0], prop[-1], lst))
    fields = []
    for i, (_, t, lst) in enumerate(layout):
        if lst is not None:
            fields.append((f"n{i}", lst[0], ()))
        fields.append((f"v{i}", t, () if lst is None else (lst[1],)))
    if order is None:
        width = sum(_field_size(t, n, order) for _, t, n in layout)
        if pos + count * width > len(body):
            raise ValueError("the PLY file is truncated")
        rows, columns, at = body[pos:pos + count * width].reshape(count, width), {}, 0
        for key, t, shape in fields:
            columns[key] = rows[:, at:at + (shape[0] if shape else 1)].reshape((count,) + shape)
            at += shape[0] if shape else 1
            if np.dtype(t).kind in "iu" and np.any(columns[key] != np.round(columns[key])):
                raise ValueError("a PLY integer property holds a fractional number")
        pos += count * width
    else:
        dtype = np.dtype([(key, order + t, shape) for key, t, shape in fields])
        if pos + count * dtype.itemsize > len(body):
            raise ValueError("the PLY file is truncated")
        columns = np.frombuffer(body, dtype, count, pos)
        pos += count * dtype.itemsize
    out = {}
    for i, (name, _, lst) in enumerate(layout):
        if lst is not None and np.any(columns[f"n{i}"] != lst[1]):
            raise ValueError(f"PLY list \"{name}\" has rows of different lengths (a mesh "
                             "of one polygon size is read, such as all triangles)")
        with np.errstate(invalid="ignore"):     # a signalling NaN; `validate` reports it
            out[name] = np.asarray(columns[f"v{i}"], np.float64)
    return out, pos


def read_ply(filename) -> Mesh:
    """A PLY file (ASCII or binary) with Mitsuba 3's vertex semantics, vertices in file order.

    ``x, y, z``, when all three are given ``nx, ny, nz``, and texture coordinates ``u, v``
    (or ``texture_u, texture_v``, or ``s, t``) of element ``vertex``; the
    ``vertex_indices`` (or ``vertex_index``) lists of element ``face``, all of one size,
    polygons split as fans. Other elements are read past. Raises ``ValueError`` for a
    malformed or truncated file, trailing content (as Mitsuba 3 does) and what
    :func:`validate` refuses.
    """
    with open(filename, "rb") as f:
        data = f.read()
    form, elements, pos = _ply_header(data)
    if form == "ascii":
        try:
            body = np.array(data[pos:].split(), dtype=bytes).astype(np.float64)
        except ValueError:
            raise ValueError("the ASCII PLY body holds something that is not a number") from None
        pos = 0
    else:
        body = data
    read = {}
    for name, count, properties in elements:
        read[name], pos = _ply_element(body, pos, _PLY_FORMATS[form], count, properties)
    if pos != len(body):
        raise ValueError("trailing content after the last PLY element")
    vertex, face = read.get("vertex", {}), read.get("face", {})
    if not {"x", "y", "z"} <= set(vertex):
        raise ValueError("the PLY file has no vertex element with x, y, z")
    positions = np.stack([vertex[c] for c in "xyz"], axis=1)
    normals = (np.stack([vertex[c] for c in ("nx", "ny", "nz")], axis=1)
               if {"nx", "ny", "nz"} <= set(vertex) else None)
    texcoords = next((np.stack([vertex[u], vertex[v]], axis=1) for u, v in
                      (("u", "v"), ("texture_u", "texture_v"), ("s", "t"))
                      if {u, v} <= set(vertex)), None)
    polygons = face.get("vertex_indices", face.get("vertex_index"))
    if "face" in read and polygons is None:
        raise ValueError("the PLY face element has no vertex_indices list")
    if polygons is None or not len(polygons):
        return validate(Mesh(positions, np.zeros((0, 3)), normals, texcoords))
    if polygons.ndim != 2 or polygons.shape[1] < 3:
        raise ValueError("PLY faces need lists of at least 3 vertex indices")
    fans = [polygons[:, [0, j, j + 1]] for j in range(1, polygons.shape[1] - 1)]
    return validate(Mesh(positions, np.stack(fans, axis=1).reshape(-1, 3), normals, texcoords))
