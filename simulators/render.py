"""The simulated scanner: a scene, a camera, a pose schedule and a sensor model.

Rendering uses open3d's ``RaycastingScene`` (one ray per pixel, the first hit); the
structured-light model casts a second ray from every hit towards the projector to find
its shadows.  Frame ``i`` is captured at t = i / fps seconds and its noise comes from
``numpy.random.default_rng([seed, i])``, so a frame depends only on (settings, seed, i):
the same seed gives the same frames, in any order.
"""

import time
from dataclasses import dataclass

import numpy as np

from surfpatch.base import import_extra

from .cameras import pose_at

__all__ = ["Render", "Frame", "Simulator"]


@dataclass
class Render:
    depth_mm: np.ndarray        # (H, W) ideal z-depth, NaN = no surface
    incidence_cos: np.ndarray   # (H, W) |cos| between the ray and the surface normal
    shadow: np.ndarray          # (H, W) True where the projector cannot see the hit
    albedo: np.ndarray = None   # (H, W) reflectance of the surface hit (0 where nothing is)

    def signal(self):
        """Relative return signal of an active sensor: albedo * cos(incidence) / (z / 1 m)^2,
        1.0 for a white surface facing the sensor at 1 m."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(np.isnan(self.depth_mm), 0.0,
                            self.albedo * self.incidence_cos / (self.depth_mm / 1000.0) ** 2)


@dataclass
class Frame:
    index: int
    depth_mm: np.ndarray        # (H, W) measured depth, float64, NaN = invalid
    ideal_mm: np.ndarray        # (H, W) ideal depth (ground truth)
    meta: dict                  # what the JSON sidecar and the wire header carry
    render_ms: float

    def depth_uint16(self):
        """uint16 mm with 0 = invalid (depths beyond 65535 mm are invalid too)."""
        z = np.rint(np.nan_to_num(self.depth_mm, nan=0.0))
        return np.where((z >= 1) & (z <= 65535), z, 0).astype(np.uint16)


class Simulator:
    def __init__(self, scene, camera, sensor, pose="fixed", speed=None, fps=30.0, seed=0):
        o3d = import_extra("open3d", "mesh", "the simulator")
        self._o3d = o3d
        self.scene, self.camera, self.sensor = scene, camera, sensor
        self.pose, self.speed, self.fps, self.seed = pose, speed, float(fps), int(seed)
        self._raycaster = o3d.t.geometry.RaycastingScene()
        self._raycaster.add_triangles(o3d.core.Tensor(scene.vertices.astype(np.float32)),
                                      o3d.core.Tensor(scene.triangles.astype(np.uint32)))
        self._albedo = np.append(scene.albedo, 0.0)     # the last entry for rays that miss
        origins, directions = camera.rays()
        # float32 throughout: open3d casts in float32, and at scanner depths its
        # rounding (< 0.001 mm below 8 m) is far below any sensor's noise.
        self._rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
        self._unit = (directions / np.linalg.norm(directions, axis=-1, keepdims=True)).astype(np.float32)

    def _cast(self, rays):
        return self._raycaster.cast_rays(self._o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)))

    def render_ideal(self, pose):
        """Ideal depth, incidence and projector shadow for a camera-to-world ``pose``."""
        rotation = pose[:3, :3].astype(np.float32)
        shift = pose[:3, 3].astype(np.float32)
        rays = self._rays
        unit = self._unit
        if not np.array_equal(pose, np.eye(4)):
            rays = np.empty_like(self._rays)
            rays[..., :3] = self._rays[..., :3] @ rotation.T + shift
            rays[..., 3:] = self._rays[..., 3:] @ rotation.T
            unit = self._unit @ rotation.T
        hit = self._cast(rays)
        t = hit["t_hit"].numpy()
        found = np.isfinite(t)
        depth = np.where(found, t, np.nan).astype(np.float64)    # direction z = 1 in the camera frame
        normals = hit["primitive_normals"].numpy()
        ids = hit["primitive_ids"].numpy().astype(np.int64)
        albedo = self._albedo[np.where(found, ids, len(self._albedo) - 1)]
        incidence = np.where(found, np.abs(np.einsum("hwk,hwk->hw", normals, unit)), 0.0)
        shadow = np.zeros(depth.shape, bool)
        if getattr(self.sensor, "needs_projector", False):
            # A second ray from every hit towards the projector (baseline_mm to the
            # camera's right); anything in between casts a shadow.
            projector = rotation @ np.array([self.sensor.baseline_mm, 0.0, 0.0], np.float32) + shift
            points = rays[..., :3] + rays[..., 3:] * np.where(found, t, 0.0)[..., None]
            towards = projector - points
            # Start a hair off the surface so the ray does not hit its own triangle.
            start = points + 1e-2 * towards / np.linalg.norm(towards, axis=-1, keepdims=True)
            shadow_rays = np.ascontiguousarray(np.concatenate([start, towards], axis=-1))
            # An occlusion test (any hit before the projector, t < 1) is cheaper than a cast.
            blocked = self._raycaster.test_occlusions(self._o3d.core.Tensor.from_numpy(shadow_rays),
                                                      tnear=0.0, tfar=1.0).numpy()
            shadow = found & blocked.astype(bool)
        return Render(depth, incidence, shadow, albedo)

    def why_empty(self, frame):
        """One line saying why ``frame`` holds no valid depth (None when it has some):
        the camera misses the scene, or the scene lies outside the sensor's range (a
        mesh in metres read as millimetres)."""
        if frame.depth_uint16().any():
            return None
        seen = frame.ideal_mm[np.isfinite(frame.ideal_mm)]
        name = f"frame {frame.index} of the scene {self.scene.name}"
        if not seen.size:
            return f"{name} has no valid depth: the camera sees none of the scene"
        near, far = getattr(self.sensor, "near_mm", None), getattr(self.sensor, "far_mm", None)
        reach = f", outside the sensor's {near:g}-{far:g} mm" if near is not None else ""
        hint = ": a mesh in metres? give --units m" if seen.max() < (near or 0) else ""
        return f"{name} has no valid depth: the scene lies {seen.min():.4g}-{seen.max():.4g} mm away{reach}{hint}"

    def render(self, index):
        """Frame ``index``: measured and ideal depth, and its metadata."""
        started = time.perf_counter()
        t_s = index / self.fps
        pose, yaw = pose_at(self.pose, t_s, self.scene.centre, self.speed)
        ideal = self.render_ideal(pose)
        rng = np.random.default_rng([self.seed, index])
        depth = self.sensor.measure(ideal, rng)
        render_ms = 1e3 * (time.perf_counter() - started)
        meta = {"frame": index, "time_s": t_s, "scene": self.scene.name, "camera": self.camera.describe(),
                "pose": pose.tolist(), "pose_kind": self.pose, "object_yaw_deg": yaw,
                "sensor": self.sensor.describe(), "seed": self.seed, "fps": self.fps}
        return Frame(index, depth, ideal.depth_mm, meta, render_ms)
