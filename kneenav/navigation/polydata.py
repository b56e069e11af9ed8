"""OpenIGTLink POLYDATA with the reference library's byte layout, for 3D Slicer.

pyigtl 0.3.4 (its module says 0.3.2) cannot be used as it is: it packs the vertex cells
in the machine's byte order (little-endian here; OpenIGTLink is big-endian), packs no
attributes and cannot unpack a POLYDATA at all (its client thread fails on one).
:class:`PolyDataMessage` follows ``igtl_polydata.c`` of the OpenIGTLink library that
Slicer's OpenIGTLinkIF is built on:

    header      10 x uint32: npoints, nvertices, size_vertices, nlines, size_lines,
                npolygons, size_polygons, ntriangle_strips, size_triangle_strips, nattributes
    points      npoints x 3 float32
    cells       vertices, lines, polygons, strips: uint32 cell arrays (n, i1 .. in, ...)
    attributes  per attribute a uint8 type (0x00: point scalars), uint8 ncomponents and a
                uint32 count; then the names, each NUL-terminated, padded to an even total;
                then the data, count x ncomponents float32 each

everything big-endian. Importing this module makes pyigtl decode POLYDATA with it (for a
pyigtl client such as the tests' "Slicer" or the README's example).
"""

from __future__ import annotations

import struct

import numpy as np
import pyigtl
from pyigtl.messages import MessageBase, message_type_to_class_constructor

__all__ = ["PolyDataMessage", "triangles", "cells", "POINT_SCALARS"]

#: attribute type of per-point scalars (IGTL_POLY_ATTR_TYPE_SCALAR, point data)
POINT_SCALARS = 0x00
_HEAD = struct.Struct("> 10I")
_ATTR = struct.Struct("> B B I")
_KINDS = ("vertices", "lines", "polygons", "triangle_strips")


def cells(groups) -> np.ndarray:
    """A flat OpenIGTLink/VTK cell array ``(n, i1 .. in, ...)`` from a list of index lists."""
    out: list[int] = []
    for g in groups:
        g = [int(i) for i in g]
        out += [len(g), *g]
    return np.asarray(out, dtype=np.uint32)


def triangles(faces) -> np.ndarray:
    """The flat cell array of an M x 3 triangle list (vectorised)."""
    F = np.asarray(faces, dtype=np.uint32).reshape(-1, 3)
    return np.column_stack([np.full(len(F), 3, np.uint32), F]).ravel()


def _count(flat: np.ndarray) -> int:
    """Number of cells in a flat cell array; ValueError when it is not one."""
    flat = np.asarray(flat, dtype=np.int64).ravel()
    k = int(flat[0]) + 1 if len(flat) else 1
    if len(flat) % k == 0 and (flat[::k] == k - 1).all():
        return len(flat) // k  # cells of one size (points, lines, triangles)
    i = n = 0
    while i < len(flat):
        i += int(flat[i]) + 1
        n += 1
    if i != len(flat):
        raise ValueError("a cell array ends part-way through a cell")
    return n


class PolyDataMessage(pyigtl.PolyDataMessage):
    """A POLYDATA message: ``points`` (N x 3, mm), flat cell arrays ``vertices``, ``lines``,
    ``polygons``, ``triangle_strips`` (see :func:`cells`, :func:`triangles`) and
    ``attributes``: name -> per-point float values (N, or N x k with k <= 4)."""

    def __init__(self, points=None, vertices=None, lines=None, polygons=None,
                 triangle_strips=None, attributes=None, timestamp=None, device_name=None):
        MessageBase.__init__(self, timestamp=timestamp, device_name=device_name)
        self._message_type = "POLYDATA"
        self.points = np.zeros((0, 3)) if points is None else np.asarray(points, float)
        self.vertices, self.lines, self.polygons, self.triangle_strips = (
            np.zeros(0, np.uint32) if c is None else np.asarray(c, np.uint32).ravel()
            for c in (vertices, lines, polygons, triangle_strips))
        self.attributes = dict(attributes or {})
        self._valid_message = True

    def content_asstring(self) -> str:
        return (f"{len(self.points)} points, " + ", ".join(
            f"{_count(getattr(self, k))} {k}" for k in _KINDS)
            + f", attributes {sorted(self.attributes)}")

    def _pack_content(self) -> bytes:
        P = np.asarray(self.points, dtype=float).reshape(-1, 3)
        topo = [np.asarray(getattr(self, k), np.uint32).ravel() for k in _KINDS]
        attrs = []
        for name, v in self.attributes.items():
            a = np.asarray(v, dtype=float)
            a = a.reshape(len(a), -1) if a.ndim else a.reshape(1, 1)
            if len(a) != len(P) or not 1 <= a.shape[1] <= 4:
                raise ValueError(f"attribute {name!r} must give 1-4 values per point for "
                                 f"{len(P)} points, got shape {a.shape}")
            attrs.append((str(name).encode("ascii"), a))
        head = [len(P)]
        for t in topo:
            head += [_count(t), 4 * len(t)]
        parts = [_HEAD.pack(*head, len(attrs)), P.astype(">f4").tobytes()]
        parts += [t.astype(">u4").tobytes() for t in topo]
        parts += [_ATTR.pack(POINT_SCALARS, a.shape[1], len(a)) for _, a in attrs]
        names = b"".join(n + b"\0" for n, _ in attrs)
        parts.append(names + (b"\0" if len(names) % 2 else b""))
        parts += [a.astype(">f4").tobytes() for _, a in attrs]
        return b"".join(parts)

    def _unpack_content(self, content: bytes) -> None:
        if len(content) < _HEAD.size:
            raise ValueError(f"a POLYDATA body has a {_HEAD.size}-byte header, this one is "
                             f"{len(content)} bytes")
        h = _HEAD.unpack_from(content)
        npoints, sizes, nattr = h[0], h[2:10:2], h[9]
        pos = _HEAD.size

        def take(nbytes: int, dtype: str) -> np.ndarray:
            nonlocal pos
            if nbytes % 4 or pos + nbytes > len(content):
                raise ValueError("a POLYDATA section is longer than the body")
            a = np.frombuffer(content, dtype=dtype, count=nbytes // 4, offset=pos)
            pos += nbytes
            return a

        self.points = take(12 * npoints, ">f4").reshape(-1, 3).astype(float)
        for k, size in zip(_KINDS, sizes, strict=True):
            setattr(self, k, take(size, ">u4").astype(np.uint32))
        heads = []
        for _ in range(nattr):
            if pos + _ATTR.size > len(content):
                raise ValueError("POLYDATA attribute headers run past the body")
            heads.append(_ATTR.unpack_from(content, pos))
            pos += _ATTR.size
        names, start = [], pos
        for _ in range(nattr):
            end = content.find(b"\0", pos)
            if end < 0:
                raise ValueError("a POLYDATA attribute name is not NUL-terminated")
            names.append(content[pos:end].decode("ascii", "replace"))
            pos = end + 1
        pos += (pos - start) % 2
        self.attributes = {}
        for name, (kind, ncomp, n) in zip(names, heads, strict=True):
            width = ncomp if kind & 0x0F in (0x00, 0x04) else 9 if kind & 0x0F == 0x03 else 3
            a = take(4 * width * n, ">f4").astype(float).reshape(n, width)
            self.attributes[name] = a[:, 0] if width == 1 else a
        self._valid_message = True


message_type_to_class_constructor["POLYDATA"] = PolyDataMessage
