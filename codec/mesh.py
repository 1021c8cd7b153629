"""Structured vertex reduction (section 2.1): a triangle mesh resampled to a grid.

This is the only codec module that uses open3d, and it imports it only when called.

1. Align: rotate the patch so its extents follow the axes with the smallest one on z
   (``align="pca"``: principal axes of the area-weighted triangle centroids; the
   largest extent goes to y, so the structured planes (rows, constant y) are stacked
   along it and cut across the patch, as the paper's horizontal planes cut a face;
   the middle one to x; z is signed so that the area-weighted mean normal points to
   +z, the scanner's view; the frame is right-handed).  ``align="none"`` keeps the mesh as it is.
2. Cut: structured planes y = y_r every ``plane_spacing_mm`` and sample lines
   x = x_c every ``sample_spacing_mm`` across the aligned bounding box.
3. Intersect: one ray per (x_c, y_r) travelling along -z from above the box, through
   open3d's ``RaycastingScene`` (exact ray/triangle intersection); the first hit is the
   visible surface.  No hit = invalid sample.

The returned grid's ``pose`` maps the aligned patch frame back to the mesh's own
coordinates, so decoded output can be written where the mesh was.
"""

from os import PathLike
from typing import Any

import numpy as np

from surfpatch.base import import_extra

from .errors import InputError
from .grid import Grid
from .hints import FloatArray, IntArray
from .names import ALIGNMENTS

__all__ = ["load_mesh", "resample_mesh", "ALIGNMENTS"]


def _open3d() -> Any:
    open3d = import_extra("open3d", "mesh", "reading a mesh")
    # Failures come back to us as values; keep open3d's own console chatter quiet.
    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


def load_mesh(path: "str | PathLike[str]") -> "tuple[FloatArray, IntArray]":
    """(vertices (n, 3) float64, triangles (t, 3) int) of a mesh file, via open3d."""
    o3d = _open3d()
    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    tris = np.asarray(mesh.triangles, dtype=np.int64)
    if len(tris) == 0 or len(vertices) < 3:
        raise InputError(f"{path}: not a triangle mesh open3d can read (no triangles found)")
    if not np.all(np.isfinite(vertices)):
        raise InputError(f"{path}: mesh has non-finite vertex coordinates")
    return vertices, tris


def _alignment(vertices: FloatArray, tris: IntArray) -> "tuple[FloatArray, FloatArray]":
    """Rotation R (rows = new x, y, z axes) and centre c: local = (v - c) @ R.T."""
    corners = vertices[tris]                                   # (t, 3, 3)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = 0.5 * np.linalg.norm(normals, axis=1)
    if area.sum() <= 0:
        raise InputError("mesh has zero surface area")
    centroids = corners.mean(axis=1)
    centre = (area[:, None] * centroids).sum(0) / area.sum()
    spread = centroids - centre
    covariance = (area[:, None, None] * spread[:, :, None] * spread[:, None, :]).sum(0) / area.sum()
    _, vectors = np.linalg.eigh(covariance)                     # ascending eigenvalues
    x_axis, z_axis = vectors[:, 1], vectors[:, 0]
    if normals.sum(0) @ z_axis < 0:                             # face the viewer at +z
        z_axis = -z_axis
    if x_axis[np.argmax(np.abs(x_axis))] < 0:                   # deterministic sign
        x_axis = -x_axis
    y_axis = np.cross(z_axis, x_axis)
    return np.vstack([x_axis, y_axis, z_axis]), centre


def resample_mesh(mesh: "tuple[FloatArray, IntArray]", plane_spacing_mm: float = 3.0, sample_spacing_mm: float = 0.25,
                  align: str = "pca", source: str = "mesh", units: str = "mm") -> Grid:
    """Grid of the visible surface of ``mesh`` = (vertices, triangles), in mm
    (``units``: what the file's lengths were read as, for the error of a mesh too
    small to cut)."""
    vertices, tris = mesh
    for name, value in (("plane spacing", plane_spacing_mm), ("sample spacing", sample_spacing_mm)):
        if not (np.isfinite(value) and value > 0):
            raise InputError(f"{source}: {name} must be a positive number of mm, got {value}")
    if align == "pca":
        rotation, centre = _alignment(vertices, tris)
    elif align == "none":
        rotation, centre = np.eye(3), np.zeros(3)
    else:
        raise InputError(f"unknown alignment {align!r}: choose one of {', '.join(ALIGNMENTS)}")
    local = (vertices - centre) @ rotation.T
    low, high = local.min(axis=0), local.max(axis=0)
    extent = high - low
    if extent[1] < plane_spacing_mm or extent[0] < sample_spacing_mm:
        hint = "; if its lengths are in metres, give --units m" if units == "mm" else ""
        raise InputError(f"{source}: the mesh spans {extent[0]:.3g} x {extent[1]:.3g} x {extent[2]:.3g} mm "
                         f"(read as {units}), less than one plane spacing ({plane_spacing_mm:g} mm) or "
                         f"sample spacing ({sample_spacing_mm:g} mm){hint}")
    cols = int(np.floor((high[0] - low[0]) / sample_spacing_mm)) + 1
    rows = int(np.floor((high[1] - low[1]) / plane_spacing_mm)) + 1
    from .records import MAX_SAMPLES
    if rows * cols > MAX_SAMPLES:
        # A mesh in mm read as metres is 1000 times too large: say so before spacings.
        fits = extent[0] * extent[1] / (MAX_SAMPLES * sample_spacing_mm)     # rows x cols at the limit
        advice = f"use larger spacings (--plane-spacing {fits:.3g} fits)"
        if units == "m":
            advice = f"if its lengths are in millimetres, drop --units m; else {advice}"
        raise InputError(f"{source}: the mesh spans {extent[0]:.4g} x {extent[1]:.4g} mm (read as {units}), "
                         f"{rows} x {cols} samples at these spacings, over the limit of {MAX_SAMPLES}: {advice}")
    x = low[0] + np.arange(cols) * sample_spacing_mm
    y = low[1] + np.arange(rows) * plane_spacing_mm
    start_z = high[2] + 1.0 + 0.01 * (high[2] - low[2])

    o3d = _open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(local.astype(np.float32)),
                        o3d.core.Tensor(tris.astype(np.uint32)))
    grid_x, grid_y = np.meshgrid(x, y)
    rays = np.zeros((rows, cols, 6), dtype=np.float32)
    rays[..., 0], rays[..., 1], rays[..., 2] = grid_x, grid_y, start_z
    rays[..., 5] = -1.0
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    z = np.where(np.isfinite(t_hit), start_z - t_hit, np.nan)

    pose = np.eye(4)
    pose[:3, :3] = rotation.T
    pose[:3, 3] = centre
    return Grid(z, plane_spacing_mm, sample_spacing_mm, (float(low[0]), float(low[1])), pose)
