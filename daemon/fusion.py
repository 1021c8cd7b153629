"""``--fuse tsdf``: every reconstructed frame with a camera and a pose, in one surface.

A truncated signed distance volume (Open3D's ``VoxelBlockGrid``, on the CPU) takes each
frame at its pose; its mesh is the scene::

    surfpatch receiver --connect E --out rx --fuse tsdf --voxel-mm 8    # rx/scene.ply

* **Poses** (``--fuse-poses``): ``record``, the record's own camera-to-world ``pose``
  (its header's ``pose=``, or the wire header's, where the encoder carries the frame's;
  the identity when it has none: a camera that does not move, unless the sensor's
  earlier frames had poses: then it is ``no_pose``), or a TUM trajectory
  file (``timestamp tx ty tz qx qy qz qw`` a line, seconds and metres, the camera in
  the world, as TUM's benchmark and most SLAM systems write it), each frame taking the
  pose whose stamp is nearest its capture time, within ``--fuse-pose-tolerance-ms``.
  A frame without a pose or a camera is counted (``no_pose``, ``no_camera``), not fused.
* **Lenses.** The volume takes a pinhole depth image; a frame whose camera has
  distortion is first remapped onto the undistorted pinhole image of the same fx, fy,
  cx, cy: each pixel takes the depth where its ray lands through the lens (nearest).
* **Bounded.** At most ``--fuse-max-blocks`` blocks of 16^3 voxels (32 KiB each: tsdf
  and weight, float32) are ever allocated; a frame that would need more is not fused
  (``over_budget``).  Integration runs on a thread of its own, off the receiver's loop:
  the loop leaves the newest frame in a slot of one, and a frame still waiting there
  when the next arrives is skipped (``behind``), so a scanner faster than the fusion
  costs fused frames, never the stream.
* **Output.** ``--fuse-out`` (default ``--out``/scene.ply) is the fused mesh, in
  millimetres in the poses' world frame (the simulator's scene coordinates), with its
  point cloud beside it (``scene_points.ply``); both written every ``--fuse-every``
  fused frames and at a clean stop, each to a temporary beside it and renamed, so a
  reader never sees half a file.  Each time, when another sink shows scenes
  (``--live-view``), the mesh also goes to it as a :class:`~.sinks.Scene` in metres, cut
  to at most :data:`SCENE_TRIANGLES` triangles by Open3D's quadric decimation.

Counts (the receiver's summary, ``fusion``; the metric
``surfpatch_receiver_fusion_frames_total{outcome}``): ``fused`` and each reason a
frame was not.  open3d is the ``mesh`` extra; without it ``--fuse`` is refused at
start in one line.
"""

import bisect
import math
import os
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from surfpatch.codec import Grid, SurfpatchError

from .poses import MM_PER_M, pose_mm, rigid
from .sinks import Frame, Outcomes, Scene, Sink, SinkContext, frame_pose, register_sink

__all__ = ["FUSE_METHODS", "FusionSink", "TsdfVolume", "Trajectory", "pinhole_depth", "scene_of", "SCENE_TRIANGLES"]

FUSE_METHODS = ("tsdf",)
OUTCOMES = ("fused", "no_pose", "no_camera", "behind", "over_budget", "failed")
#: Voxels a block side (Open3D's default); a block holds 16^3 voxels of 8 bytes.
BLOCK_RESOLUTION = 16
BLOCK_BYTES = BLOCK_RESOLUTION ** 3 * 8
#: The largest trajectory file read (a line is about 70 bytes: 3.8 M poses).
MAX_TRAJECTORY_BYTES = 256 << 20
#: The least TSDF weight a voxel needs to be surface: seen by one frame (Open3D's default
#: of 3 drops what only one or two frames saw, the edges of a short scan).
MIN_WEIGHT = 1.0
#: The most triangles a scene handed to the other sinks has (a few MB in Foxglove's
#: SceneUpdate); the written mesh keeps all of its own.
SCENE_TRIANGLES = 100_000


class Trajectory:
    """Camera-to-world poses by time, from a TUM trajectory file."""

    def __init__(self, stamps_ns: "list[int]", poses_mm: "list[np.ndarray]", tolerance_ns: int) -> None:
        self.stamps_ns, self.poses_mm, self.tolerance_ns = stamps_ns, poses_mm, tolerance_ns

    @classmethod
    def read(cls, path: "str | os.PathLike[str]", tolerance_ms: float = 20.0) -> "Trajectory":
        """The trajectory of a TUM file; SurfpatchError naming the file and line."""
        path = Path(path)
        if not path.is_file():
            raise SurfpatchError(f"--fuse-poses {path}: no such trajectory file")
        if path.stat().st_size > MAX_TRAJECTORY_BYTES:
            raise SurfpatchError(f"--fuse-poses {path}: larger than {MAX_TRAJECTORY_BYTES >> 20} MiB")
        rows = []
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            try:
                values = [float(v) for v in line.split()]
                if len(values) != 8 or not all(math.isfinite(v) for v in values) or values[0] < 0:
                    raise ValueError
                pose = pose_mm(values[1:4], values[4:8])
                if pose is None:
                    raise ValueError
                rows.append((int(round(values[0] * 1e9)), pose))
            except ValueError:
                raise SurfpatchError(f"--fuse-poses {path}: line {number} is not 'timestamp tx ty tz qx qy qz qw' "
                                     "(seconds, metres, a unit quaternion)") from None
        if not rows:
            raise SurfpatchError(f"--fuse-poses {path}: no pose in it")
        rows.sort(key=lambda row: row[0])
        return cls([stamp for stamp, _ in rows], [pose for _, pose in rows], int(tolerance_ms * 1e6))

    def pose_at(self, capture_ns: int) -> "np.ndarray | None":
        """The pose nearest ``capture_ns`` within the tolerance, else None."""
        index = bisect.bisect_left(self.stamps_ns, capture_ns)
        nearest = min((i for i in (index - 1, index) if 0 <= i < len(self.stamps_ns)),
                      key=lambda i: abs(self.stamps_ns[i] - capture_ns))
        return self.poses_mm[nearest] if abs(self.stamps_ns[nearest] - capture_ns) <= self.tolerance_ns else None


def pinhole_depth(grid: Grid) -> np.ndarray:
    """The grid's depth (float32 mm, 0 = none) as the pinhole camera of its fx, fy, cx,
    cy sees it: the grid itself without distortion, else each pinhole pixel takes the
    depth of the pixel its ray lands on through the lens (nearest, so no depth is ever
    blended across an edge: the remap of OpenCV's undistortion, INTER_NEAREST)."""
    camera = grid.camera
    if camera is None:
        raise SurfpatchError("a grid without a camera has no pinhole depth image")
    z_mm = np.where(grid.valid, grid.z_mm, 0.0).astype(np.float32)
    if not camera.distortion:
        return z_mm
    rows, columns = _lens_map(camera)
    inside = rows >= 0
    out = np.zeros(z_mm.shape, np.float32)
    out[inside] = z_mm[rows[inside], columns[inside]]
    return out


_LENS_MAPS: "dict[Any, tuple[np.ndarray, np.ndarray]]" = {}


def _lens_map(camera: Any) -> "tuple[np.ndarray, np.ndarray]":
    """For each pinhole pixel, the (row, column) its ray lands on through the lens (-1
    outside the image); kept for the last few cameras (a stream has one)."""
    if camera not in _LENS_MAPS:
        v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
        rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], axis=-1)
        landed_u, landed_v = camera.project(rays)
        columns, rows = np.rint(landed_u), np.rint(landed_v)
        inside = (columns >= 0) & (columns < camera.width) & (rows >= 0) & (rows < camera.height)
        if len(_LENS_MAPS) >= 4:
            _LENS_MAPS.pop(next(iter(_LENS_MAPS)))
        _LENS_MAPS[camera] = (np.where(inside, rows, -1).astype(np.int64),
                              np.where(inside, columns, 0).astype(np.int64))
    return _LENS_MAPS[camera]


class TsdfVolume:
    """Open3D's VoxelBlockGrid of ``voxel_mm`` voxels, at most ``max_blocks`` blocks."""

    def __init__(self, voxel_mm: float, max_blocks: int, depth_max_m: float = 5.0) -> None:
        from surfpatch.base import import_extra
        o3d = import_extra("open3d", "mesh", "--fuse", SurfpatchError)
        self.o3d, self.max_blocks, self.depth_max_m = o3d, max_blocks, depth_max_m
        self.device = o3d.core.Device("CPU:0")
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight"), attr_dtypes=(o3d.core.float32, o3d.core.float32),
            attr_channels=((1), (1)), voxel_size=voxel_mm / MM_PER_M, block_resolution=BLOCK_RESOLUTION,
            block_count=min(max_blocks, 1 << 16), device=self.device)

    @property
    def blocks(self) -> int:
        return int(self.grid.hashmap().size())

    def integrate(self, depth_mm: np.ndarray, camera: Any, pose_mm: np.ndarray) -> bool:
        """Fuse one pinhole depth image (float32 mm, 0 = none) seen from ``pose_mm``
        (camera-to-world, mm); False, and nothing fused, when it would pass the budget."""
        o3d = self.o3d
        intrinsic = o3d.core.Tensor(np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]]),
                                    o3d.core.float64)
        pose_m = np.array(pose_mm, dtype=np.float64)
        pose_m[:3, 3] /= MM_PER_M
        extrinsic = o3d.core.Tensor(np.linalg.inv(pose_m), o3d.core.float64)
        depth = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth_mm)))
        coordinates = self.grid.compute_unique_block_coordinates(depth, intrinsic, extrinsic, MM_PER_M,
                                                                 self.depth_max_m)
        _, found = self.grid.hashmap().find(coordinates)
        new = int(coordinates.shape[0]) - int(found.to(o3d.core.int64).sum().item())
        if self.blocks + new > self.max_blocks:
            return False
        self.grid.integrate(coordinates, depth, intrinsic, extrinsic, MM_PER_M, self.depth_max_m)
        return True

    def mesh_and_points(self) -> "tuple[Any, Any]":
        """(TriangleMesh, PointCloud), legacy Open3D, in mm: the surface any frame saw
        (weight 1 and up; empty before one was fused)."""
        o3d = self.o3d
        if not self.blocks:
            return o3d.geometry.TriangleMesh(), o3d.geometry.PointCloud()
        try:
            mesh = self.grid.extract_triangle_mesh(weight_threshold=MIN_WEIGHT).to_legacy()
            points = self.grid.extract_point_cloud(weight_threshold=MIN_WEIGHT).to_legacy()
        except RuntimeError:                 # Open3D's "nothing to extract" (no zero crossing yet)
            return o3d.geometry.TriangleMesh(), o3d.geometry.PointCloud()
        mesh.scale(MM_PER_M, center=(0.0, 0.0, 0.0))
        points.scale(MM_PER_M, center=(0.0, 0.0, 0.0))
        return mesh, points


def scene_of(mesh: Any, stamp_ns: int) -> Scene:
    """A legacy Open3D mesh in mm as a :class:`~.sinks.Scene` in metres, decimated to at
    most :data:`SCENE_TRIANGLES` triangles (the mesh itself is left as it is)."""
    if len(mesh.triangles) > SCENE_TRIANGLES:
        mesh = mesh.simplify_quadric_decimation(SCENE_TRIANGLES)
    vertices = np.asarray(mesh.vertices, dtype=np.float64) / MM_PER_M
    return Scene(vertices.astype(np.float32), np.asarray(mesh.triangles, dtype=np.uint32), stamp_ns)


class FusionSink(Sink):
    """``--fuse tsdf`` (see the module doc)."""

    name = "fusion"

    def __init__(self, out: "str | os.PathLike[str]", voxel_mm: float, max_blocks: int, every: int = 0,
                 trajectory: "Trajectory | None" = None, depth_max_m: float = 5.0,
                 report: Any = None, registry: Any = None) -> None:
        self.out = Path(out)
        self.volume = TsdfVolume(voxel_mm, max_blocks, depth_max_m)
        self.every, self.trajectory, self.report = every, trajectory, report
        self.outcomes = Outcomes("surfpatch_receiver_fusion_frames", "frames offered to --fuse, by outcome", OUTCOMES,
                                 registry)
        self.counts = self.outcomes.counts
        self._slot: "tuple[Grid, np.ndarray, int] | None" = None
        self._newest_ns = 0                      # the capture time of the newest fused frame
        self._wake = threading.Condition()
        self._busy = self._stopping = False
        self._written_at = 0
        self._posed: "set[str]" = set()          # sensors whose frames came with a pose
        self._thread = threading.Thread(target=self._run, name="fusion", daemon=True)
        self._thread.start()

    def _record_pose(self, frame: Frame) -> "np.ndarray | None":
        """A record's camera-to-world pose: its grid's (a compact record's ``pose=``), else
        the wire header's (where the encoder puts the frame's), else the identity (a
        camera that does not move) - unless its sensor's frames had poses before: then a
        frame without one has none."""
        sensor = frame.message.sensor
        pose = frame_pose(frame)
        if pose is None:
            return None if sensor in self._posed else np.eye(4)
        if len(self._posed) < 1024:                # a flood of sensor names keeps at most this many
            self._posed.add(sensor)
        return pose

    def write(self, frame: Frame) -> "list[tuple[str, str]]":
        grid = frame.grid
        if grid.camera is None:
            self.outcomes.add("no_camera")
            return []
        pose = rigid(self._record_pose(frame) if self.trajectory is None
                     else self.trajectory.pose_at(frame.message.capture_ns))
        if pose is None:
            self.outcomes.add("no_pose")
            return []
        item = (grid, np.asarray(pose, dtype=np.float64), frame.message.capture_ns)   # the splat: the thread's work
        with self._wake:
            if self._slot is not None:
                self.outcomes.add("behind")           # the one waiting gives way to the newer frame
            self._slot = item
            self._wake.notify()
        return []

    def _run(self) -> None:
        while True:
            with self._wake:
                while self._slot is None and not self._stopping:
                    self._wake.wait()
                if self._slot is None:
                    return
                item, self._slot, self._busy = self._slot, None, True
            grid, pose, capture_ns = item
            try:
                fused = self.volume.integrate(pinhole_depth(grid), grid.camera, pose)
                self.outcomes.add("fused" if fused else "over_budget")
                if fused:
                    self._newest_ns = max(self._newest_ns, capture_ns)
                if self.every and self.counts["fused"] - self._written_at >= self.every:
                    self._write_outputs()
            except Exception as exc:           # noqa: BLE001 (counted; the stream goes on)
                self.outcomes.add("failed")
                if self.report is not None:
                    self.report(f"--fuse: {type(exc).__name__}: {exc}")
            finally:
                with self._wake:
                    self._busy = False
                    self._wake.notify_all()

    def _write_outputs(self) -> None:
        o3d = self.volume.o3d
        mesh, points = self.volume.mesh_and_points()
        if not len(mesh.vertices):
            return                               # nothing fused yet: no file rather than an empty one
        self.out.parent.mkdir(parents=True, exist_ok=True)
        for geometry, path in ((mesh, self.out), (points, self.out.with_name(f"{self.out.stem}_points.ply"))):
            partial = path.with_name(f".{path.stem}.partial{path.suffix}")
            written = (o3d.io.write_triangle_mesh if geometry is mesh else o3d.io.write_point_cloud)(
                str(partial), geometry, write_ascii=False)
            if not written:
                raise OSError(f"could not write {partial}")
            os.replace(partial, path)
        self._written_at = self.counts["fused"]
        stamp_ns = self._newest_ns
        self.share_scene(lambda: scene_of(mesh, stamp_ns))

    def finish(self) -> "list[tuple[str, str]]":
        """Fuse what is waiting, then write the mesh and the cloud (a clean stop)."""
        with self._wake:
            while self._slot is not None or self._busy:
                self._wake.wait(1.0)
        try:
            self._write_outputs()
        except OSError as exc:
            return [("save_failed", f"--fuse-out {self.out}: {exc}")]
        return []

    def close(self) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        self._thread.join(timeout=10)

    def summary(self) -> "dict[str, Any]":
        return {**self.counts, "blocks": self.volume.blocks, "block_budget": self.volume.max_blocks,
                "out": str(self.out)}


@register_sink
def _fusion(s: "Mapping[str, Any]", context: SinkContext) -> "Sink | None":
    if not s.get("fuse"):
        return None
    out = s["fuse-out"] or Path(s["out"]) / "scene.ply"        # one of them: checked with the outputs
    poses = s["fuse-poses"]
    trajectory = None if poses == "record" else Trajectory.read(poses, s["fuse-pose-tolerance-ms"])
    return FusionSink(out, s["voxel-mm"], s["fuse-max-blocks"], s["fuse-every"], trajectory, s["fuse-depth-max-m"],
                      context.report, context.registry)
