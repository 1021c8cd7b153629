"""Rigid camera poses: 4 x 4 camera-to-world matrices in millimetres, from the
translation (metres) and unit quaternion (x y z w) that ROS, TUM trajectories and
most SLAM systems write, and the check that a matrix is one."""

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["pose_mm", "rigid"]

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
