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

import numpy as np

__all__ = ["triangles", "round_for_print", "obj_text", "xyz_text", "obj_size", "xyz_size", "ply_bytes"]

_POWERS_OF_TEN = 10 ** np.arange(1, 19, dtype=np.int64)


def triangles(valid):
    """(t, 3) 0-based vertex indices of the mesh of a validity mask."""
    valid = np.asarray(valid, dtype=bool)
    index = np.full(valid.shape, -1, dtype=np.int64)
    index[valid] = np.arange(int(valid.sum()))
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    cell = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    a, b, c, d = a[cell], b[cell], c[cell], d[cell]
    tris = np.empty((2 * a.size, 3), dtype=np.int64)
    tris[0::2] = np.column_stack([a, b, d])
    tris[1::2] = np.column_stack([a, d, c])
    return tris


#: A pinhole frame's triangle is a depth edge, and dropped, when an edge is longer than
#: this many pixel footprints (z / f) at its depth: a surface tilted up to 87 degrees
#: keeps its triangles, the step from an object to the wall behind it does not.
EDGE_FOOTPRINTS = 20.0


def short_triangles(tris, points, max_edge_mm):
    """The triangles whose every edge is at most ``max_edge_mm`` (a number, or one
    per triangle) long."""
    a, b, c = (points[tris[:, k]] for k in range(3))
    longest = np.maximum(np.maximum(np.linalg.norm(a - b, axis=1), np.linalg.norm(b - c, axis=1)),
                         np.linalg.norm(c - a, axis=1))
    return tris[longest <= max_edge_mm]


def round_for_print(values, precision):
    """Values rounded to ``precision`` decimals, ready for ``%.{precision}f``.

    Rounding first and adding 0.0 turns tiny negatives into +0.0, so they print as
    0.000 and never as -0.000; the rounded double prints exactly its decimals.
    """
    return np.round(values, precision) + 0.0


def obj_text(points, tris, precision):
    """Wavefront OBJ text of vertices ``points`` (n, 3) and 0-based ``tris``."""
    vertex = f"v %.{precision}f %.{precision}f %.{precision}f\n"
    parts = [(vertex * len(points)) % tuple(round_for_print(points, precision).ravel().tolist())]
    parts.append(("f %d %d %d\n" * len(tris)) % tuple((tris + 1).ravel().tolist()))
    return "".join(parts)


def xyz_text(points, precision):
    """Plain ``x y z`` lines of ``points`` (n, 3)."""
    line = f"%.{precision}f %.{precision}f %.{precision}f\n"
    return (line * len(points)) % tuple(round_for_print(points, precision).ravel().tolist())


def _int_digits(values):
    """Decimal digits of non-negative integers (0 has one digit)."""
    return 1 + np.searchsorted(_POWERS_OF_TEN, values, side="right")


def _fixed_chars(points, precision):
    """Total characters of all numbers of ``points`` printed as %.{precision}f."""
    values = round_for_print(np.asarray(points, dtype=np.float64), precision)
    whole = np.floor(np.abs(values)).astype(np.int64)
    chars = _int_digits(whole) + (values < 0) + (precision + 1 if precision > 0 else 0)
    return int(chars.sum())


def xyz_size(points, precision):
    """Bytes of :func:`xyz_text` (three numbers, two spaces and a newline a line)."""
    return _fixed_chars(points, precision) + 3 * len(points)


def obj_size(points, tris, precision):
    """Bytes of :func:`obj_text`."""
    face_chars = int(_int_digits(np.asarray(tris, dtype=np.int64) + 1).sum())
    return (_fixed_chars(points, precision) + 5 * len(points)) + (face_chars + 5 * len(tris))


def ply_bytes(points, tris, units="mm"):
    """Binary little-endian PLY: float64 vertices, int32 triangle lists (none: a
    point cloud), the unit in a comment."""
    header = (f"ply\nformat binary_little_endian 1.0\ncomment surfpatch reconstruction ({units})\n"
              f"element vertex {len(points)}\nproperty double x\nproperty double y\nproperty double z\n"
              f"element face {len(tris)}\nproperty list uchar int vertex_indices\nend_header\n")
    faces = np.zeros(len(tris), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = tris
    return header.encode("ascii") + np.asarray(points, dtype="<f8").tobytes() + faces.tobytes()
