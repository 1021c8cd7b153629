"""The pinhole camera of a depth frame, and back-projection to metric points.

A :class:`Camera` is what ROS's ``sensor_msgs/CameraInfo`` and Open3D's
``PinholeCameraIntrinsic`` hold for a depth image: focal lengths and principal point
in pixels, the image size, optional lens distortion in one of ROS's three models
(below), the optical ``frame_id``, and the depth scale of the source in units per
metre (Open3D's convention: 1000 for millimetres, 5000 for TUM, 10000 for a RealSense
D405).  Inside the codec z stays in millimetres; the scale says how the source
counted, so a frame can be written back in its own units.

=======================  ==========================  ====================================
``distortion_model``     coefficients                 distortion of (x, y) = (X/Z, Y/Z)
=======================  ==========================  ====================================
``plumb_bob``            k1 k2 p1 p2 k3               Brown-Conrady: radial
                                                      1 + k1 r^2 + k2 r^4 + k3 r^6 and
                                                      tangential p1, p2 (RealSense, most
                                                      ROS drivers)
``rational_polynomial``  k1 k2 p1 p2 k3 k4 k5 k6      the radial term a ratio,
                                                      (1 + k1 r^2 + k2 r^4 + k3 r^6) /
                                                      (1 + k4 r^2 + k5 r^4 + k6 r^6)
                                                      (Azure Kinect, OpenCV's
                                                      ``CALIB_RATIONAL_MODEL``)
``equidistant``          k1 k2 k3 k4                  fisheye: the ray at angle t = atan r
                                                      lands at radius
                                                      t (1 + k1 t^2 + k2 t^4 + k3 t^6 +
                                                      k4 t^8) (OpenCV's ``cv::fisheye``)
=======================  ==========================  ====================================

These are OpenCV's models exactly, coefficients in ROS's ``CameraInfo.d`` order.  A
rational_polynomial lens whose k4, k5 and k6 are 0 is the plumb_bob lens it equals, and
a camera with every coefficient 0 has no distortion, so one lens is one camera however
its driver names it.

Back-projection follows the optical frame (x right, y down, z forward)::

    (x_d, y_d) = ((u - cx) / fx, (v - cy) / fy)          distorted, normalised
    (x, y)     = undistort(x_d, y_d)                     the model inverted (iterated)
    point_m    = (x z, y z, z),  z = z_mm / 1000

With no distortion that is exactly Open3D's ``PointCloud.create_from_depth_image``.
"""

import math
import re
import threading
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .hints import FloatArray

__all__ = ["Camera", "DISTORTION_MODELS", "distort", "undistort", "MM_PER_M"]

#: The distortion models a camera carries (ROS's names) and their coefficient counts.
DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}

MM_PER_M = 1000.0
_FRAME_ID = re.compile(r"[A-Za-z0-9_./-]{1,128}")
_UNDISTORT_ITERATIONS = 50
_UNDISTORT_TOLERANCE = 1e-12          # normalised units: well under 1e-6 px for any real focal length
_UNDISTORT_RESIDUAL = 1e-9            # an unconverged point within this of its pixel keeps its ray
#: What the cameras' rays may hold, together (x and y, 16 bytes a pixel): one camera of
#: the largest frame a receiver takes (16.8 M pixels, 268 MB) fits, and eight such, from
#: eight records, no longer stay resident (they held 2.45 GB).
RAYS_CACHE_BYTES = 384 << 20


def _finite(values: "Iterable[object]") -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


@dataclass(frozen=True)
class Camera:
    """A pinhole depth camera (pixels), its distortion, frame and depth scale."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: "tuple[float, ...]" = ()        # () or the coefficients of distortion_model
    frame_id: str = ""
    depth_scale: float = 1000.0   # source units per metre
    distortion_model: str = "plumb_bob"         # a key of DISTORTION_MODELS

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "depth_scale"):
            object.__setattr__(self, name, _number(getattr(self, name), name))
        if not (self.fx > 0 and self.fy > 0):
            raise InputError(f"camera intrinsics fx={self.fx:g}, fy={self.fy:g}: focal lengths must be positive")
        if not self.depth_scale > 0:
            raise InputError(f"depth scale {self.depth_scale:g}: it is units per metre, and must be positive")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"camera {name} {value!r} must be a positive whole number of pixels")
            object.__setattr__(self, name, int(value))
        model, distortion = _distortion(self.distortion_model, self.distortion)
        object.__setattr__(self, "distortion", distortion)
        object.__setattr__(self, "distortion_model", model)
        if self.frame_id and not _FRAME_ID.fullmatch(self.frame_id):
            raise InputError(f"camera frame_id {self.frame_id[:40]!r} must match [A-Za-z0-9_./-]{{1,128}}")

    # ------------------------------------------------------------- config
    def get_config(self) -> "dict[str, Any]":
        """A plain dict (JSON and msgpack safe) that :meth:`from_config` reads back."""
        config: "dict[str, Any]" = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                  "height": self.height, "depth_scale": self.depth_scale}
        if self.distortion:
            config["distortion"] = list(self.distortion)
        if self.distortion_model != "plumb_bob":
            config["distortion_model"] = self.distortion_model
        if self.frame_id:
            config["frame_id"] = self.frame_id
        return config

    @classmethod
    def from_config(cls, config: object) -> "Camera":
        """The camera of :meth:`get_config`'s dict; InputError names what is wrong."""
        if not isinstance(config, dict):
            raise InputError("a camera is a map of fx, fy, cx, cy, width, height")
        unknown = set(config) - {"fx", "fy", "cx", "cy", "width", "height", "depth_scale", "distortion", "frame_id",
                                 "distortion_model"}
        if unknown:
            raise InputError(f"camera has unknown fields: {', '.join(sorted(map(str, unknown)))}")
        missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in config]
        if missing:
            raise InputError(f"camera needs {', '.join(missing)}")
        distortion = config.get("distortion", ())
        if not isinstance(distortion, (list, tuple)):
            raise InputError("camera distortion is a list of numbers")
        frame_id, model = config.get("frame_id", ""), config.get("distortion_model", "plumb_bob")
        if not isinstance(frame_id, str) or not isinstance(model, str):
            raise InputError("camera frame_id and distortion_model are text")
        return cls(config["fx"], config["fy"], config["cx"], config["cy"], config["width"], config["height"],
                   tuple(distortion), frame_id, config.get("depth_scale", 1000.0), model)

    # ---------------------------------------------------------- geometry
    def check_shape(self, shape: "Sequence[int]") -> None:
        """InputError unless a frame of ``shape`` (rows, cols) is this camera's image."""
        if tuple(shape) != (self.height, self.width):
            raise InputError(f"the camera is {self.width} x {self.height} pixels, the frame "
                             f"{shape[1]} x {shape[0]}")

    def footprint_mm(self, depth_mm: ArrayLike) -> "tuple[float, float]":
        """(row, column) pitch of a frame: one pixel's footprint at its median valid
        depth (NaN and 0 are invalid), or at 1 m when nothing is valid.  The
        summary pitch a pinhole frame carries (the simulator's convention)."""
        depth = np.asarray(depth_mm)
        valid = depth[np.isfinite(depth) & (depth > 0)]
        median_mm = float(np.median(valid)) if valid.size else 1000.0
        return median_mm / self.fy, median_mm / self.fx

    def rows_scaled(self, factor: float, height: int) -> "Camera":
        """The camera of the same image with its rows ``factor`` times as dense and
        ``height`` of them (densification inserts rows between planes): row r'
        looks where row r' / factor did."""
        return Camera(self.fx, self.fy * factor, self.cx, self.cy * factor, self.width, height, self.distortion,
                      self.frame_id, self.depth_scale, self.distortion_model)

    def rays(self) -> "tuple[FloatArray, FloatArray]":
        """(x, y) of every pixel's ray at z = 1, each (height, width), distortion removed
        (read-only: kept for the next frame of the same camera)."""
        return _rays(self)

    def points_m(self, z_mm: ArrayLike, stride: int = 1) -> FloatArray:
        """The organised point cloud of a depth grid: (height, width, 3) in metres in
        the optical frame, NaN where the depth is invalid (NaN); with ``stride``, every
        stride-th pixel each way only (the same values as the whole cloud's)."""
        z_mm = np.asarray(z_mm, dtype=np.float64)
        self.check_shape(z_mm.shape)
        x, y = self.rays()
        x, y, z_mm = x[::stride, ::stride], y[::stride, ::stride], z_mm[::stride, ::stride]
        z_m = z_mm / MM_PER_M
        return np.stack([x * z_m, y * z_m, z_m], axis=-1)

    def project(self, points_m: ArrayLike) -> "tuple[FloatArray, FloatArray]":
        """Pixel (u, v) of points (..., 3) in the optical frame, distortion applied."""
        points_m = np.asarray(points_m, dtype=np.float64)
        x, y = distort(points_m[..., 0] / points_m[..., 2], points_m[..., 1] / points_m[..., 2], self.distortion,
                       self.distortion_model)
        return self.fx * x + self.cx, self.fy * y + self.cy


class RaysCache:
    """Each camera's rays, least recently used first out, within ``limit_bytes`` (a
    camera's rays larger than that are worked out and not kept).  Thread-safe: a
    receiver's workers warm it while its main loop reads it."""

    def __init__(self, limit_bytes: int) -> None:
        self.limit_bytes, self.bytes = limit_bytes, 0
        self._rays: "OrderedDict[Camera, tuple[FloatArray, FloatArray]]" = OrderedDict()
        self._lock = threading.Lock()

    def get(self, camera: Camera) -> "tuple[FloatArray, FloatArray]":
        with self._lock:
            if camera in self._rays:
                self._rays.move_to_end(camera)
                return self._rays[camera]
        rays = _work_out_rays(camera)
        size = _held_bytes(rays[0]) + _held_bytes(rays[1])
        with self._lock:
            if size <= self.limit_bytes and camera not in self._rays:
                self._rays[camera] = rays
                self.bytes += size
                while self.bytes > self.limit_bytes:
                    _, (x, y) = self._rays.popitem(last=False)
                    self.bytes -= _held_bytes(x) + _held_bytes(y)
        return rays

    def clear(self) -> None:
        with self._lock:
            self._rays.clear()
            self.bytes = 0


RAYS = RaysCache(RAYS_CACHE_BYTES)


def rays_cache_bytes() -> int:
    """Bytes the rays of recent cameras hold now (at most :data:`RAYS_CACHE_BYTES`)."""
    return RAYS.bytes


def _rays(camera: Camera) -> "tuple[FloatArray, FloatArray]":
    """A stream's frames share a camera: its rays are worked out once (an undistortion
    iterates over every pixel) and kept, within :data:`RAYS_CACHE_BYTES`."""
    return RAYS.get(camera)


def _work_out_rays(camera: Camera) -> "tuple[FloatArray, FloatArray]":
    columns = (np.arange(camera.width, dtype=np.float64) - camera.cx) / camera.fx
    rows = (np.arange(camera.height, dtype=np.float64) - camera.cy) / camera.fy
    if not camera.distortion:           # x depends on the column only, y on the row: no image of rays
        x = np.broadcast_to(columns[None, :], (camera.height, camera.width))
        y = np.broadcast_to(rows[:, None], (camera.height, camera.width))
        return x, y
    from .kernels.rays import undistort_pixels
    x, y = np.empty((camera.height, camera.width)), np.empty((camera.height, camera.width))
    undistort_pixels(camera.fx, camera.fy, camera.cx, camera.cy, *_kernel_lens(camera.distortion,
                     camera.distortion_model), _UNDISTORT_ITERATIONS, _UNDISTORT_TOLERANCE, _UNDISTORT_RESIDUAL, x, y)
    x.flags.writeable = y.flags.writeable = False
    return x, y


def _held_bytes(array: FloatArray) -> int:
    """Memory an array holds (a broadcast view holds only its base)."""
    return array.base.nbytes if array.base is not None and array.strides.count(0) else array.nbytes


def _number(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise InputError(f"camera {name} {value!r} is not a finite number")
    return float(value)


def _distortion(model: object, coefficients: "Iterable[object]") -> "tuple[str, tuple[float, ...]]":
    """(model, coefficients) as a camera keeps them: checked, and the simplest model
    that is the same lens (none at all when every coefficient is 0, whatever the model
    is called; 0s past the model's count dropped, as drivers pad ``d`` to 8)."""
    distortion = tuple(_number(v, "distortion") for v in coefficients)
    if not any(distortion):
        return "plumb_bob", ()
    if model not in DISTORTION_MODELS:
        raise InputError(f"camera distortion model {str(model)[:40]!r}: surfpatch reads "
                         f"{', '.join(DISTORTION_MODELS)}")
    count = DISTORTION_MODELS[str(model)]
    if len(distortion) > count and not any(distortion[count:]):
        distortion = distortion[:count]
    if len(distortion) != count:
        raise InputError(f"camera distortion has {len(distortion)} coefficients; {model} has {count}")
    if model == "rational_polynomial" and not any(distortion[5:]):
        return "plumb_bob", distortion[:5]
    return str(model), distortion


def _kernel_lens(distortion: "Sequence[float]", model: str) -> "tuple[int, FloatArray]":
    """(model code, 8 coefficients) as :mod:`.kernels.rays` takes them: Brown-Conrady
    (plumb_bob is rational_polynomial with k4 = k5 = k6 = 0) is 0, equidistant 1."""
    check, _ = _distortion(model, distortion)
    coefficients = np.zeros(8)
    coefficients[:len(distortion)] = distortion
    return (1 if check == "equidistant" else 0), coefficients


def distort(x: ArrayLike, y: ArrayLike, distortion: "Sequence[float]",
            model: str = "plumb_bob") -> "tuple[FloatArray, FloatArray]":
    """Normalised image coordinates with the lens's distortion applied (OpenCV's
    models: ``projectPoints`` and ``fisheye.projectPoints``)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if not distortion:
        return x, y
    code, k = _kernel_lens(distortion, model)
    r2 = x * x + y * y
    if code == 1:
        r = np.sqrt(r2)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(r > 0, theta_d / r, 1.0)
        return x * scale, y * scale
    k1, k2, p1, p2, k3, k4, k5, k6 = k
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def undistort(x_d: ArrayLike, y_d: ArrayLike, distortion: "Sequence[float]",
              model: str = "plumb_bob") -> "tuple[FloatArray, FloatArray]":
    """Invert :func:`distort` (the normalised coordinates whose distortion gives
    ``x_d, y_d``) as OpenCV's ``undistortPoints`` does (a fixed-point iteration; for
    equidistant, Newton's method on the ray's angle), but to convergence: each point
    to 1e-12 of a normalised unit (OpenCV stops after five rounds), in at most 50
    rounds.  A point that does not converge and does not distort back onto
    ``x_d, y_d`` (to 1e-9) is NaN: beyond the fold of a strongly distorted lens no ray
    maps there.  Any shape; compiled (:mod:`.kernels.rays`)."""
    x_d, y_d = np.broadcast_arrays(np.asarray(x_d, dtype=np.float64), np.asarray(y_d, dtype=np.float64))
    if not distortion:
        return x_d.copy(), y_d.copy()
    from .kernels.rays import undistort_points
    x, y = np.empty(x_d.shape), np.empty(x_d.shape)
    undistort_points(np.ravel(x_d), np.ravel(y_d), *_kernel_lens(distortion, model), _UNDISTORT_ITERATIONS,
                     _UNDISTORT_TOLERANCE, _UNDISTORT_RESIDUAL, x.reshape(-1), y.reshape(-1))
    return x, y
