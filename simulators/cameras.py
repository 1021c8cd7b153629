"""Cameras and poses of the simulated scanner.

Camera frame: x right, y down, z forward.  Both cameras give each pixel a ray whose
direction has a z component of exactly 1 in the camera frame, so the ray parameter of a
hit *is* the z-depth in mm (no division, no cosine correction).

* :class:`OrthoCamera`: the paper's "structured plane" camera.  Pixel (r, c) looks along
  +z from x = (c - (W-1)/2) * pitch, y = (r - (H-1)/2) * pitch: the pixel grid is exactly
  a regular x-y grid in mm.
* :class:`PinholeCamera`: intrinsics fx, fy, cx, cy (pixels), width, height; the ray
  of pixel (r, c) is ((c - cx)/fx, (r - cy)/fy, 1).

Poses (camera-to-world 4 x 4 at time t seconds), turning about the scene's centre:
``fixed``; ``orbit`` (the camera circles the centre about the vertical axis,
``speed`` deg/s, default 10); ``scan`` (the camera slides along x, ``speed`` mm/s,
default 50, starting 150 mm to the left); ``rotate`` (the object turns slowly about
its vertical axis, ``speed`` deg/s, default 5: rendered as the opposite orbit of the
camera, reported as the object's yaw).
"""

from dataclasses import asdict, dataclass

import numpy as np

from .names import POSE_SPEEDS

__all__ = ["OrthoCamera", "PinholeCamera", "POSES", "pose_at"]

POSES = POSE_SPEEDS                # name -> default speed (names.py)


@dataclass(frozen=True)
class PinholeCamera:
    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    cx: float = 319.5
    cy: float = 239.5
    kind = "pinhole"

    def codec_camera(self):
        """The codec's :class:`~surfpatch.codec.Camera` of this camera (mm depth)."""
        from surfpatch.codec import Camera
        return Camera(self.fx, self.fy, self.cx, self.cy, self.width, self.height, frame_id="sim_optical_frame")

    def rays(self):
        """(H, W, 3) origins and directions in the camera frame."""
        c, r = np.meshgrid(np.arange(self.width), np.arange(self.height))
        directions = np.stack([(c - self.cx) / self.fx, (r - self.cy) / self.fy, np.ones(c.shape)], axis=-1)
        return np.zeros_like(directions), directions

    def describe(self):
        return {"type": self.kind, **asdict(self)}


@dataclass(frozen=True)
class OrthoCamera:
    width: int = 640
    height: int = 480
    pitch_mm: float = 0.5
    kind = "ortho"

    def rays(self):
        c, r = np.meshgrid(np.arange(self.width), np.arange(self.height))
        origins = np.stack([(c - (self.width - 1) / 2) * self.pitch_mm,
                            (r - (self.height - 1) / 2) * self.pitch_mm, np.zeros(c.shape)], axis=-1)
        directions = np.zeros_like(origins)
        directions[..., 2] = 1.0
        return origins, directions

    def describe(self):
        return {"type": self.kind, **asdict(self)}


def _yaw(angle_rad):
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _about(rotation, centre):
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = centre - rotation @ centre
    return pose


def pose_at(kind, t_s, centre, speed=None):
    """(camera-to-world pose for rendering, object yaw in degrees) at time ``t_s``."""
    speed = POSES[kind] if speed is None else float(speed)
    centre = np.asarray(centre, dtype=float)
    if kind == "fixed":
        return np.eye(4), 0.0
    if kind == "orbit":
        return _about(_yaw(np.radians(speed * t_s)), centre), 0.0
    if kind == "rotate":
        yaw = speed * t_s
        return _about(_yaw(-np.radians(yaw)), centre), yaw
    if kind == "scan":
        pose = np.eye(4)
        pose[0, 3] = -150.0 + speed * t_s
        return pose, 0.0
    raise ValueError(f"unknown pose {kind!r}: choose one of {', '.join(POSES)}")
