"""Meshes of a grid: two triangles per valid cell, and their text forms.

The reconstructed mesh of a grid has one vertex per valid sample (row-major order) and
two triangles per grid cell whose four corners are valid, wound counter-clockwise seen
from +z in the patch frame::

    (r, c) ---- (r, c+1)          triangles (r,c) (r,c+1) (r+1,c+1)
      |      /     |                    and (r,c) (r+1,c+1) (r+1,c)
    (r+1, c) -- (r+1, c+1)

The compression-rate references of the paper notes are texts of that mesh: a Wavefront
OBJ (``v x y z`` per vertex, ``f a b c`` per triangle, 1-based) and a plain ``x y z``
list, numbers in fixed point with the record's decimal places.  :func:`obj_size` and
:func:`xyz_size` count their bytes arithmetically, without building the text, so a
daemon can report rates per frame; the tests check them against the texts.
"""

from collections.abc import Callable, Iterator

import numpy as np

from .hints import BoolArray, FloatArray, IntArray

__all__ = ["triangles", "grid_triangles", "round_for_print", "obj_text", "obj_chunks", "xyz_text", "xyz_chunks",
           "obj_size", "xyz_size",
           "ply_chunks"]

_POWERS_OF_TEN = 10 ** np.arange(1, 19, dtype=np.int64)


def triangles(valid: BoolArray) -> IntArray:
    """(t, 3) 0-based vertex indices of the mesh of a validity mask."""
    valid = np.asarray(valid, dtype=bool)
    count = int(valid.sum())
    index = np.full(valid.shape, -1, dtype=np.int32 if count < 2 ** 31 - 1 else np.int64)   # half the bytes
    index[valid] = np.arange(count)
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    cell = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    tris = np.empty((2 * int(cell.sum()), 3), dtype=index.dtype)
    for column, corner in ((0, a), (1, b), (2, d)):         # (a, b, d) then (a, d, c), a corner at a time
        tris[0::2, column] = corner[cell]
    for column, corner in ((0, a), (1, d), (2, c)):
        tris[1::2, column] = corner[cell]
    return tris


#: A pinhole frame's triangle is a depth edge, and dropped, when an edge is longer than
#: this many pixel footprints (z / f) at its depth: a surface tilted up to 87 degrees
#: keeps its triangles, the step from an object to the wall behind it does not.
EDGE_FOOTPRINTS = 20.0


#: Triangles (or points) worked on, or written, at a time: the temporaries of a mesh
#: stay a few tens of MB whatever its size (one array pass over 33 M triangles of a
#: 4096 x 4096 frame peaked at 6.5 GB).
BLOCK = 1 << 16


#: The name :mod:`surfpatch.codec` exports it under (the simulator's scenes use it).
grid_triangles = triangles


def short_triangles(tris: IntArray, points: FloatArray,
                    max_edge_mm: "float | Callable[[IntArray], FloatArray]") -> IntArray:
    """The triangles whose every edge is at most ``max_edge_mm`` long: a number, or a
    function of a block of triangles giving one limit per triangle."""
    keep = np.empty(len(tris), dtype=bool)
    for start in range(0, len(tris), BLOCK):
        block = tris[start:start + BLOCK]
        a, b, c = (points[block[:, k]] for k in range(3))
        longest = np.maximum(np.maximum(np.linalg.norm(a - b, axis=1), np.linalg.norm(b - c, axis=1)),
                             np.linalg.norm(c - a, axis=1))
        limit = max_edge_mm(block) if callable(max_edge_mm) else max_edge_mm
        keep[start:start + BLOCK] = longest <= limit
    return tris[keep]


def round_for_print(values: FloatArray, precision: int) -> FloatArray:
    """Values rounded to ``precision`` decimals, ready for ``%.{precision}f``.

    Rounding first and adding 0.0 turns tiny negatives into +0.0, so they print as
    0.000 and never as -0.000; the rounded double prints exactly its decimals.
    """
    return np.round(values, precision) + 0.0


def obj_text(points: FloatArray, tris: IntArray, precision: int) -> str:
    """Wavefront OBJ text of vertices ``points`` (n, 3) and 0-based ``tris``."""
    return "".join(obj_chunks(points, tris, precision))


def obj_chunks(points: FloatArray, tris: IntArray, precision: int) -> Iterator[str]:
    """:func:`obj_text` in pieces of :data:`BLOCK` lines (for a file: the text of a
    large mesh is never held whole)."""
    yield from xyz_chunks(points, precision, prefix="v ")
    for start in range(0, len(tris), BLOCK):
        block = tris[start:start + BLOCK]
        yield ("f %d %d %d\n" * len(block)) % tuple((block + 1).ravel().tolist())


def xyz_text(points: FloatArray, precision: int) -> str:
    """Plain ``x y z`` lines of ``points`` (n, 3)."""
    return "".join(xyz_chunks(points, precision))


def xyz_chunks(points: FloatArray, precision: int, prefix: str = "") -> Iterator[str]:
    """:func:`xyz_text` (each line after ``prefix``) in pieces of :data:`BLOCK` lines."""
    line = f"{prefix}%.{precision}f %.{precision}f %.{precision}f\n"
    for start in range(0, len(points), BLOCK):
        block = points[start:start + BLOCK]
        yield (line * len(block)) % tuple(round_for_print(block, precision).ravel().tolist())


def _int_digits(values: IntArray) -> IntArray:
    """Decimal digits of non-negative integers (0 has one digit)."""
    return 1 + np.searchsorted(_POWERS_OF_TEN, values, side="right")


def _fixed_chars(points: FloatArray, precision: int) -> int:
    """Total characters of all numbers of ``points`` printed as %.{precision}f."""
    values = round_for_print(np.asarray(points, dtype=np.float64), precision)
    whole = np.floor(np.abs(values)).astype(np.int64)
    chars = _int_digits(whole) + (values < 0) + (precision + 1 if precision > 0 else 0)
    return int(chars.sum())


def xyz_size(points: FloatArray, precision: int) -> int:
    """Bytes of :func:`xyz_text` (three numbers, two spaces and a newline a line)."""
    return _fixed_chars(points, precision) + 3 * len(points)


def obj_size(points: FloatArray, tris: IntArray, precision: int) -> int:
    """Bytes of :func:`obj_text`."""
    face_chars = int(_int_digits(np.asarray(tris, dtype=np.int64) + 1).sum())
    return (_fixed_chars(points, precision) + 5 * len(points)) + (face_chars + 5 * len(tris))


def ply_chunks(points: FloatArray, tris: IntArray, units: str = "mm") -> Iterator[bytes]:
    """Binary little-endian PLY (float64 vertices, int32 triangle lists, none for a
    point cloud, the unit in a comment) in pieces of :data:`BLOCK` vertices or faces."""
    yield (f"ply\nformat binary_little_endian 1.0\ncomment surfpatch reconstruction ({units})\n"
           f"element vertex {len(points)}\nproperty double x\nproperty double y\nproperty double z\n"
           f"element face {len(tris)}\nproperty list uchar int vertex_indices\nend_header\n").encode("ascii")
    for start in range(0, len(points), BLOCK):
        yield np.asarray(points[start:start + BLOCK], dtype="<f8").tobytes()
    for start in range(0, len(tris), BLOCK):
        block = tris[start:start + BLOCK]
        faces = np.zeros(len(block), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        faces["n"] = 3
        faces["v"] = block
        yield faces.tobytes()
