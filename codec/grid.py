"""The surface patch model: a regular grid of z values in millimetres.

A :class:`Grid` holds ``z_mm`` of shape ``(D1, D2)``: D1 structured planes (rows) of
D2 samples each, NaN where a sample is invalid.  In the patch frame, sample ``[r, c]``
sits at::

    x = origin_mm[0] + c * k2_mm        (along a row: the sample spacing)
    y = origin_mm[1] + r * k1_mm        (across rows: the plane spacing)
    z = z_mm[r, c]

``pose`` is the 4 x 4 rigid transform from the patch frame to the coordinates of the
input it came from (identity for a depth frame; the inverse of the alignment for a
resampled mesh), so decoded output can be put back where it was.

A pinhole depth frame also has a ``camera`` (:class:`.camera.Camera`): then ``[r, c]``
is pixel (u, v) = (c, r), z is its depth, and the scene is the back-projection
(:meth:`Grid.points_mm`), not the relief above; the pitch is only a summary.  Grids
with no camera (meshes resampled by structured planes, range grids, orthographic
frames) keep x and y from the pitch.
"""

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .camera import MM_PER_M, Camera
from .errors import InputError
from .hints import Array, BoolArray, FloatArray, IntArray

__all__ = ["Grid", "row_spans", "fill_row_gaps"]


@dataclass(eq=False)
class Grid:
    z_mm: FloatArray
    k1_mm: float = 1.0
    k2_mm: float = 1.0
    origin_mm: "tuple[float, float]" = (0.0, 0.0)
    pose: FloatArray = field(default_factory=lambda: np.eye(4))
    camera: "Camera | None" = None

    def __post_init__(self) -> None:
        z = np.asarray(self.z_mm, dtype=np.float64)
        if z.ndim != 2:
            raise InputError(f"a grid needs a 2-D array of z values, got shape {z.shape}")
        # Infinite values are as invalid as missing ones.
        z = np.where(np.isfinite(z), z, np.nan)
        self.z_mm = z
        self.k1_mm, self.k2_mm = _pitch(self.k1_mm, "k1_mm"), _pitch(self.k2_mm, "k2_mm")
        origin = tuple(float(v) for v in self.origin_mm)
        if len(origin) != 2 or not all(np.isfinite(origin)):
            raise InputError(f"origin_mm must be two finite numbers, got {self.origin_mm}")
        self.origin_mm = origin
        pose = np.asarray(self.pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise InputError("pose must be a finite 4 x 4 matrix")
        self.pose = pose
        _check_camera(self.camera, z.shape)

    @classmethod
    def decoded(cls, z_mm: FloatArray, k1_mm: float, k2_mm: float, origin_mm: "Sequence[float]", pose: ArrayLike,
                camera: "Camera | None" = None) -> "Grid":
        """A grid of a decoder's fresh float64 array (NaN = invalid, no infinities)
        and a placement its record's parser has checked: no copy, no second pass
        over the samples (which cost a decoder a tenth of its time)."""
        grid = cls.__new__(cls)
        grid.z_mm, grid.k1_mm, grid.k2_mm = z_mm, float(k1_mm), float(k2_mm)
        grid.origin_mm, grid.pose = _origin(origin_mm), np.asarray(pose, dtype=np.float64)
        _check_camera(camera, z_mm.shape)
        grid.camera = camera
        return grid

    @classmethod
    def of_depth(cls, depth_mm: Array, k1_mm: float, k2_mm: float, origin_mm: "Sequence[float]" = (0.0, 0.0),
                 pose: "ArrayLike | None" = None, camera: "Camera | None" = None) -> "Grid":
        """A grid of a depth camera's frame as it came: uint16 mm, 0 = invalid.

        The codecs that can take the integers as they are (compact) read
        ``depth_mm``; ``z_mm`` is made on first use, so a frame that never needs it
        costs no float64 copy (a tenth of a compact encode, profiled)."""
        depth = np.asarray(depth_mm)
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise InputError(f"a depth frame is a 2-D uint16 array, got {depth.dtype} of shape {depth.shape}")
        grid = _DepthGrid.__new__(_DepthGrid)
        grid.depth_mm, grid._z = depth, None
        grid.k1_mm, grid.k2_mm = _pitch(k1_mm, "k1_mm"), _pitch(k2_mm, "k2_mm")
        grid.origin_mm = _origin(origin_mm)
        grid.pose = np.eye(4) if pose is None else np.asarray(pose, dtype=np.float64)
        _check_camera(camera, depth.shape)
        grid.camera = camera
        return grid

    @classmethod
    def of_frame(cls, depth_mm: Array, k1_mm: float, k2_mm: float, camera: "Camera | None" = None) -> "Grid":
        """A grid of a depth frame as a camera or a recording gives it: uint16 mm with
        0 invalid (kept as integers, :meth:`of_depth`), or float mm with NaN or an
        infinity invalid (float64 in one pass, no second copy)."""
        depth = np.asarray(depth_mm)
        if depth.dtype == np.uint16:
            return cls.of_depth(depth, k1_mm, k2_mm, camera=camera)
        if depth.dtype.kind != "f" or depth.ndim != 2:
            raise InputError("a depth frame is a 2-D array of uint16 mm (0 = invalid) or float mm (NaN = invalid), "
                             f"got {depth.dtype} of shape {depth.shape}")
        z = depth.astype(np.float64)
        z[~np.isfinite(z)] = np.nan                         # infinities are as invalid as NaN
        return cls.decoded(z, _pitch(k1_mm, "k1_mm"), _pitch(k2_mm, "k2_mm"), (0.0, 0.0), np.eye(4), camera)

    depth_mm: "Array | None" = None      # uint16 mm, 0 = invalid, for a grid made by of_depth

    @property
    def shape(self) -> "tuple[int, int]":
        rows, cols = self.z_mm.shape
        return rows, cols

    @property
    def valid(self) -> BoolArray:
        """Boolean mask of valid samples."""
        return ~np.isnan(self.z_mm)

    def replace(self, z_mm: "FloatArray | None" = None, **changes: Any) -> "Grid":
        """A grid with the same placement and some fields changed."""
        fields: "dict[str, Any]" = dict(z_mm=self.z_mm if z_mm is None else z_mm, k1_mm=self.k1_mm,
                                        k2_mm=self.k2_mm, origin_mm=self.origin_mm, pose=self.pose,
                                        camera=self.camera)
        fields.update(changes)
        return Grid(**fields)

    def xy_mm(self) -> "tuple[FloatArray, FloatArray]":
        """Column x positions (D2,) and row y positions (D1,) in the patch frame."""
        rows, cols = self.shape
        x = self.origin_mm[0] + np.arange(cols) * self.k2_mm
        y = self.origin_mm[1] + np.arange(rows) * self.k1_mm
        return x, y

    def points_mm(self) -> FloatArray:
        """The valid samples as an (n, 3) array in the input's own coordinates,
        in row-major order: back-projected through the camera when there is one
        (the optical frame, in mm), else x and y from the pitch."""
        if self.camera is not None:
            # Only the valid samples, one axis at a time: the same arithmetic as
            # camera.points_m (so the same bits) without its (rows, cols, 3) image.
            self.camera.check_shape(self.z_mm.shape)
            valid = self.valid
            z_m = self.z_mm[valid].astype(np.float64) / MM_PER_M
            local: FloatArray = np.empty((z_m.size, 3))
            for axis, ray in enumerate(self.camera.rays()):
                local[:, axis] = ray[valid] * z_m * MM_PER_M
            local[:, 2] = z_m * MM_PER_M
        else:
            x, y = self.xy_mm()
            rows, cols = np.nonzero(self.valid)
            local = np.column_stack([x[cols], y[rows], self.z_mm[rows, cols]])
        if np.array_equal(self.pose, np.eye(4)):
            return local
        return local @ self.pose[:3, :3].T + self.pose[:3, 3]

    def organised_points_m(self) -> FloatArray:
        """(rows, cols, 3) points in metres, NaN where invalid: a PCD's organised
        cloud.  Back-projected through the camera, or from the pitch without one."""
        if self.camera is not None:
            points = self.camera.points_m(self.z_mm)
        else:
            x, y = self.xy_mm()
            cols, rows = np.meshgrid(x, y)
            points = np.stack([cols, rows, self.z_mm], axis=-1) / MM_PER_M
            points[~self.valid] = np.nan
        if not np.array_equal(self.pose, np.eye(4)):
            points = points @ self.pose[:3, :3].T + self.pose[:3, 3] / MM_PER_M
        return points


def _origin(values: "Sequence[float]") -> "tuple[float, float]":
    x, y = (float(v) for v in values)
    return x, y


def _pitch(value: float, name: str) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a positive number of millimetres, got {value}")
    return value


def _check_camera(camera: "Camera | None", shape: "tuple[int, ...]") -> None:
    if camera is None:
        return
    if not isinstance(camera, Camera):
        raise InputError(f"a grid's camera is a Camera, got {type(camera).__name__}")
    camera.check_shape(shape)


class _DepthGrid(Grid):
    """A :meth:`Grid.of_depth` grid: ``z_mm`` comes from ``depth_mm`` when first read."""

    depth_mm: Array
    _z: "FloatArray | None"

    @property
    def z_mm(self) -> FloatArray:  # type: ignore[override]  # Grid's field, made here on first read
        if self._z is None:
            self._z = np.where(self.depth_mm == 0, np.nan, self.depth_mm)      # uint16 -> float64, 0 -> NaN
        return self._z

    @property
    def shape(self) -> "tuple[int, int]":
        rows, cols = self.depth_mm.shape
        return rows, cols

    @property
    def valid(self) -> BoolArray:
        return self.depth_mm != 0


def row_spans(valid: ArrayLike) -> "tuple[IntArray, IntArray]":
    """First and last valid column of each row, 0-based, as two int arrays.

    Rows with no valid sample get ``(-1, -1)``.  Vectorised over rows.
    """
    valid = np.asarray(valid, dtype=bool)
    any_valid = valid.any(axis=1)
    first = np.argmax(valid, axis=1)
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    first = np.where(any_valid, first, -1)
    last = np.where(any_valid, last, -1)
    return first, last


def fill_row_gaps(z: ArrayLike) -> FloatArray:
    """Fill invalid samples strictly inside each row's valid span by linear
    interpolation along the row; samples outside the span stay NaN.

    This is the paper profile's reading for holes inside [v1, v2] (paper notes).
    Vectorised: the nearest valid column on each side comes from running
    maximum / minimum accumulations, not a loop.
    """
    z = np.asarray(z, dtype=np.float64)
    valid = ~np.isnan(z)
    if valid.all():
        return z.copy()
    cols = np.arange(z.shape[1])
    left = np.where(valid, cols, -1)
    np.maximum.accumulate(left, axis=1, out=left)
    right = np.where(valid, cols, z.shape[1])
    right = np.minimum.accumulate(right[:, ::-1], axis=1)[:, ::-1]
    inside = ~valid & (left >= 0) & (right < z.shape[1])
    filled = z.copy()
    r, c = np.nonzero(inside)
    lo, hi = left[r, c], right[r, c]
    t = (c - lo) / (hi - lo)
    filled[r, c] = (1 - t) * z[r, lo] + t * z[r, hi]
    return filled
