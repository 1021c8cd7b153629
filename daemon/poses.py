"""Rigid camera poses: 4 x 4 camera-to-world matrices in millimetres, from the
translation (metres) and unit quaternion (x y z w) that ROS, TUM trajectories and
most SLAM systems write, and the check that a matrix is one."""

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["pose_mm", "rigid", "quaternion_xyzw", "MM_PER_M"]

MM_PER_M = 1000.0


def pose_mm(translation_m: "Sequence[float]", quaternion_xyzw: "Sequence[float]") -> "np.ndarray | None":
    """The pose of a translation in metres and a quaternion, or None when they are not
    finite or the quaternion is not (to rounding) a unit one."""
    values = [float(v) for v in (*translation_m, *quaternion_xyzw)]
    if len(values) != 7 or not all(math.isfinite(v) for v in values):
        return None
    x, y, z, w = values[3:]
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not 0.9 < norm < 1.1:                 # not a rotation, whatever its rounding
        return None
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    pose = np.eye(4)
    pose[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    pose[:3, 3] = np.asarray(values[:3]) * MM_PER_M
    return pose


def rigid(pose: "np.ndarray | None") -> "np.ndarray | None":
    """``pose`` if it is a rigid transform (finite, a rotation, 0 0 0 1 below), else
    None: a hostile header's pose is no pose, not a smear across a volume."""
    if pose is None or not np.isfinite(pose).all() or not np.allclose(pose[3], (0, 0, 0, 1)):
        return None
    rotation = pose[:3, :3]
    return pose if np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) and np.linalg.det(rotation) > 0 else None


def quaternion_xyzw(rotation: np.ndarray) -> "tuple[float, float, float, float]":
    """The unit quaternion (x y z w, w >= 0) of a rotation matrix, :func:`pose_mm`'s
    inverse (Shepperd's method: the largest of the four terms is the one divided by)."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4)
    elif r[0, 0] >= r[1, 1] and r[0, 0] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = (s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
    elif r[1, 1] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = ((r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s)
    sign = -1.0 if q[3] < 0 else 1.0
    x, y, z, w = (sign * v for v in q)
    return x, y, z, w
