"""Mitsuba's ``serialized`` mesh files, read as Mitsuba 3 reads them.

A file is a sequence of meshes, each an uncompressed little-endian header (uint16 0x041C,
uint16 version 3 or 4) followed by a zlib stream of: uint32 flags (0x0001 vertex normals,
0x0002 texture coordinates, 0x0008 vertex colours, 0x2000 double precision), in version 4
a NUL-terminated name, uint64 vertex and triangle counts, the positions, the normals, uvs
and colours that the flags announce (float32 or float64), and uint32 vertex triples. The
file ends with each mesh's byte offset (uint64 in version 4, uint32 in version 3) and the
uint32 mesh count. As in Mitsuba 3, vertex colours are skipped and the face-normals flag
0x0010 is not read (the shape's ``face_normals`` parameter decides).
"""
import struct
import zlib

import numpy as np

from .shapes import Mesh, validate

MAGIC = 0x041C
VERSIONS = (3, 4)
HAS_NORMALS, HAS_TEXCOORDS, HAS_COLORS, DOUBLE = 0x0001, 0x0002, 0x0008, 0x2000


def _offset(data, version, shape_index):
    """Byte offset of mesh ``shape_index`` from the end-of-file dictionary."""
    if len(data) < 8:
        raise ValueError("the file is too short for a serialized mesh")
    count = struct.unpack_from("<I", data, len(data) - 4)[0]
    if not 0 <= shape_index < count:
        raise ValueError(f"shape_index {shape_index} is out of range: the file holds {count} "
                         f"mesh(es), 0..{count - 1}")
    size = 8 if version == 4 else 4
    at = len(data) - 4 - size * (count - shape_index)
    if at < 0:
        raise ValueError("the end-of-file mesh dictionary is truncated")
    return struct.unpack_from("<Q" if size == 8 else "<I", data, at)[0]


def read_serialized(filename, shape_index=0) -> Mesh:
    """Mesh ``shape_index`` of a ``.serialized`` file. Raises ``ValueError`` for a file that
    is not one, a version other than 3 or 4, an index out of range, corrupt or truncated
    data, and what `shapes.validate` refuses."""
    with open(filename, "rb") as f:
        data = f.read()
    if len(data) < 4:
        raise ValueError("the file is too short for a serialized mesh")
    magic, version = struct.unpack_from("<HH", data, 0)
    if magic != MAGIC:
        raise ValueError("not a serialized mesh file (bad format identifier)")
    if version not in VERSIONS:
        raise ValueError(f"unsupported serialized file version {version} (supported: 3, 4)")
    start = 0 if shape_index == 0 else _offset(data, version, shape_index)
    if start + 4 > len(data) or struct.unpack_from("<HH", data, start) != (magic, version):
        raise ValueError(f"mesh {shape_index} has no valid header at byte {start}")
    try:
        body = zlib.decompressobj().decompress(data[start + 4:])
    except zlib.error as e:
        raise ValueError(f"mesh {shape_index}: corrupt compressed data ({e})") from None
    return validate(_mesh(body, version))


def _mesh(body, version):
    reader = _Reader(body)
    flags = reader.unpack("<I")
    if version == 4:
        end = body.find(b"\0", reader.at)
        if end < 0:
            raise ValueError("truncated mesh data (the mesh name does not end)")
        reader.at = end + 1
    vertices, triangles = reader.unpack("<Q"), reader.unpack("<Q")
    real = np.float64 if flags & DOUBLE else np.float32
    positions = reader.array(real, (vertices, 3))
    normals = reader.array(real, (vertices, 3)) if flags & HAS_NORMALS else None
    texcoords = reader.array(real, (vertices, 2)) if flags & HAS_TEXCOORDS else None
    if flags & HAS_COLORS:
        reader.array(real, (vertices, 3))
    faces = reader.array(np.uint32, (triangles, 3))
    as64 = lambda a: None if a is None else a.astype(np.float64)
    return Mesh(positions.astype(np.float64), faces.astype(np.int64), as64(normals), as64(texcoords))


class _Reader:
    """Sequential little-endian reads from ``data`` that fail clearly when it runs out."""

    def __init__(self, data):
        self.data, self.at = data, 0

    def _take(self, size):
        if self.at + size > len(self.data):
            raise ValueError("truncated mesh data")
        self.at += size
        return self.at - size

    def unpack(self, fmt):
        return struct.unpack_from(fmt, self.data, self._take(struct.calcsize(fmt)))[0]

    def array(self, dtype, shape):
        count = int(np.prod(shape))
        dtype = np.dtype(dtype).newbyteorder("<")
        if count * dtype.itemsize > len(self.data):
            raise ValueError("truncated mesh data")
        start = self._take(count * dtype.itemsize)
        return np.frombuffer(self.data, dtype, count, start).reshape(shape)
