"""--fuse tsdf: simulated orbits of known meshes fused into one surface, poses from the
record and from a TUM trajectory, what is not fused counted by reason, and a receiver
that writes the scene."""

import importlib.util

import numpy as np
import pytest

from support import free_port, in_process_receiver

o3d = pytest.importorskip("open3d")

from surfpatch.codec import Camera, CompactCodec, Grid  # noqa: E402
from surfpatch.daemon.encoding import encode_frame  # noqa: E402
from surfpatch.daemon.fusion import FusionSink, Trajectory, TsdfVolume, pinhole_depth  # noqa: E402
from surfpatch.daemon.sinks import Frame  # noqa: E402
from surfpatch.daemon.wire import pack_frame, unpack  # noqa: E402
from surfpatch.simulators import build_simulator, simulated_wire  # noqa: E402


def orbit(count=10, scene="face", sensor="ideal", speed=60.0):
    simulator = build_simulator(scene, camera="pinhole", sensor=sensor, pose="orbit", speed=speed)
    return simulator, [simulator.render(index) for index in range(count)]


def scene_distances(simulator, points):
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(simulator.scene.vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(simulator.scene.triangles.astype(np.int32))
    raycast = o3d.t.geometry.RaycastingScene()
    raycast.add_triangles(mesh)
    return raycast.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def test_an_orbit_of_a_known_mesh_fuses_onto_it():
    simulator, frames = orbit()
    camera = simulator.camera.codec_camera()
    volume = TsdfVolume(voxel_mm=1.5, max_blocks=4096)
    for frame in frames:
        grid = Grid.of_frame(frame.depth_uint16(), 1.0, 1.0, camera=camera)
        assert volume.integrate(pinhole_depth(grid), camera, np.asarray(frame.meta["pose"]))
    mesh, points = volume.mesh_and_points()
    distances = scene_distances(simulator, np.asarray(mesh.vertices))
    # Ideal depth, exact poses: the surface within half a voxel, nearly everywhere.
    assert len(distances) > 10000 and np.median(distances) < 0.5 and (distances <= 2.0).mean() > 0.99
    assert len(points.points) > 10000


def test_poses_from_the_record_and_from_a_tum_file_give_the_same_surface(tmp_path):
    simulator, frames = orbit(6)
    camera = simulator.camera.codec_camera()
    stamps_ns = [1_700_000_000_000_000_000 + index * 33_333_333 for index in range(len(frames))]
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for stamp, frame in zip(stamps_ns, frames):
        pose = np.asarray(frame.meta["pose"])
        rotation = pose[:3, :3]
        w = np.sqrt(max(0.0, 1 + np.trace(rotation))) / 2
        x = (rotation[2, 1] - rotation[1, 2]) / (4 * w)
        y = (rotation[0, 2] - rotation[2, 0]) / (4 * w)
        z = (rotation[1, 0] - rotation[0, 1]) / (4 * w)
        values = [*(pose[:3, 3] / 1000), x, y, z, w]
        lines.append(f"{stamp / 1e9:.9f} " + " ".join(repr(float(v)) for v in values))
    (tmp_path / "trajectory.txt").write_text("\n".join(lines) + "\n")
    meshes = []
    for trajectory in (None, Trajectory.read(tmp_path / "trajectory.txt")):
        sink = FusionSink(tmp_path / f"scene_{trajectory is None}.ply", 2.0, 4096, trajectory=trajectory)
        for stamp, frame in zip(stamps_ns, frames):
            depth, fields = simulated_wire(frame, simulator.camera)
            message = unpack(pack_frame(depth, sensor="sim0", seq=0, capture_ns=stamp, **fields))
            grid = Grid.of_frame(depth, 1.0, 1.0, camera=camera)
            if trajectory is None:
                grid = grid.replace(pose=np.asarray(frame.meta["pose"]))
            assert sink.write(Frame(message, grid)) == []
            sink.finish()                              # one at a time: none skipped as behind
        assert sink.finish() == [] and sink.counts["fused"] == len(frames) and sink.counts["behind"] == 0
        sink.close()
        meshes.append(o3d.io.read_triangle_mesh(str(sink.out)))
    first, second = (np.asarray(mesh.vertices) for mesh in meshes)
    assert abs(len(first) - len(second)) <= len(first) // 1000
    # The quaternion round trip moves a pose by 1e-13 mm: the surfaces agree far below a voxel.
    assert np.abs(np.sort(first[:, 2])[:len(second)] - np.sort(second[:, 2])[:len(first)]).max() < 1e-3


def test_what_is_not_fused_is_counted_by_reason(tmp_path):
    simulator, frames = orbit(3)
    camera = simulator.camera.codec_camera()
    (tmp_path / "late.txt").write_text("5.0 0 0 0 0 0 0 1\n")          # no pose near any frame
    sink = FusionSink(tmp_path / "scene.ply", 2.0, 1, trajectory=Trajectory.read(tmp_path / "late.txt"))
    message = unpack(pack_frame(frames[0].depth_uint16(), sensor="s", seq=0, capture_ns=1))
    grid = Grid.of_frame(frames[0].depth_uint16(), 1.0, 1.0, camera=camera)
    sink.write(Frame(message, grid))
    sink.write(Frame(message, Grid.of_frame(frames[0].depth_uint16(), 1.0, 1.0)))      # no camera
    sink.trajectory = None
    sink.write(Frame(message, grid))                 # a pose now, but one block is the budget
    for hostile in (np.diag([2.0, 2.0, 2.0, 1.0]), np.full((4, 4), np.nan)):   # no rotation, not finite
        sink.write(Frame(unpack(pack_frame(frames[0].depth_uint16(), sensor="s", seq=1, capture_ns=1, pose=hostile)),
                         grid))
    posed = unpack(pack_frame(frames[0].depth_uint16(), sensor="moving", seq=0, capture_ns=1,
                              pose=np.asarray(frames[1].meta["pose"])))
    sink.write(Frame(posed, grid))                   # over the budget too, but its sensor now has poses,
    sink.write(Frame(unpack(pack_frame(frames[0].depth_uint16(), sensor="moving", seq=1, capture_ns=2)), grid))
    assert sink.finish() == []                       # so its next frame without one has none
    sink.close()
    assert {k: v for k, v in sink.counts.items() if v} == {"no_pose": 4, "no_camera": 1, "over_budget": 2}
    summary = sink.summary()
    assert summary["blocks"] == 0 and summary["block_budget"] == 1


@pytest.mark.parametrize("text, message", [
    ("1.0 0 0 0 0 0 0\n", "line 1 is not 'timestamp tx ty tz qx qy qz qw'"),
    ("1.0 0 0 0 0 0 0 7\n", "line 1 is not"), ("# nothing\n", "no pose in it"),
    ("1.0 nan 0 0 0 0 0 1\n", "line 1 is not")])
def test_a_bad_trajectory_is_one_line_naming_its_line(tmp_path, text, message):
    from surfpatch.base import SurfpatchError
    (tmp_path / "t.txt").write_text(text)
    with pytest.raises(SurfpatchError, match=message):
        Trajectory.read(tmp_path / "t.txt")


def test_a_distorted_camera_is_remapped_onto_its_pinhole_image():
    plain = Camera(500.0, 500.0, 159.5, 119.5, 320, 240)
    wall = np.full((240, 320), 1000, np.uint16)
    assert np.array_equal(pinhole_depth(Grid.of_frame(wall, 1.0, 1.0, camera=plain)), np.full((240, 320), 1000.0))
    # Barrel distortion (k1 < 0) sees wider than its pinhole image: every pixel has a
    # depth, no hole.  Pincushion (k1 > 0) sees narrower: the corners stay empty.
    for k1, corner in ((-0.2, 1000.0), (0.2, 0.0)):
        camera = Camera(500.0, 500.0, 159.5, 119.5, 320, 240, (k1, 0.0, 0.0, 0.0, 0.0))
        depth = pinhole_depth(Grid.of_frame(wall, 1.0, 1.0, camera=camera))
        assert set(np.unique(depth)) <= {0.0, 1000.0}
        assert (depth[40:200, 60:260] == 1000.0).all() and depth[0, 0] == corner
    # A step keeps its two depths: nothing is blended across the edge.
    step = np.where(np.arange(320)[None, :] < 160, 800, 1200).astype(np.uint16).repeat(240, axis=0)
    depth = pinhole_depth(Grid.of_frame(step, 1.0, 1.0, camera=Camera(500.0, 500.0, 159.5, 119.5, 320, 240,
                                                                        (-0.2, 0.0, 0.0, 0.0, 0.0))))
    assert set(np.unique(depth)) == {800.0, 1200.0}


def test_a_receiver_with_fuse_writes_the_scene_and_counts_in_its_summary(tmp_path):
    """The frames' poses travel in the records' wire headers (0.7's first fusion missed
    them, and fused a 40-degree orbit 2 mm off the face)."""
    simulator, frames = orbit(12, speed=40.0)
    receiver = in_process_receiver(tmp_path, fuse="tsdf", **{"voxel-mm": 2.0})
    config = CompactCodec(max_error_mm=1.0).get_config()
    for seq, frame in enumerate(frames):
        depth, fields = simulated_wire(frame, simulator.camera)
        parts, _ = encode_frame(pack_frame(depth, sensor="sim0", seq=seq, capture_ns=seq + 1, **fields), config)
        receiver.handle(parts)
    for sink, failures in receiver.sinks.finish():
        assert failures == []
    summary = receiver.summary()["fusion"]
    receiver.jsonl.close()
    for sink in receiver.sinks:
        sink.close()
    assert sum(summary[k] for k in ("fused", "behind")) == len(frames) and summary["fused"] >= 1
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "scene.ply"))
    distances = scene_distances(simulator, np.asarray(mesh.vertices))
    # The scene, in its own mm coordinates: within a voxel of the face nearly everywhere.
    assert np.median(distances) < 0.6 and (distances <= 2.0).mean() > 0.99
    assert (tmp_path / "scene_points.ply").is_file() and not list(tmp_path.glob(".*partial*"))


@pytest.mark.processes
def test_demo_fuse_writes_the_scene_over_the_mesh_it_was_rendered_from(tmp_path):
    """With --live-view too: what the receiver served is counted, and the scene went to the view."""
    from surfpatch.demo import run_demo
    summary = run_demo(progress=False, frames=20, fps=10.0, scene="face", pose="orbit", sensor="ideal",
                       fuse="tsdf", voxel_mm=2.0, out_dir=str(tmp_path / "demo"),
                       live_view=free_port() if importlib.util.find_spec("foxglove") else None)
    if "live_view" in summary:
        view = summary["live_view"]
        assert view["sent"] + view["rate"] == summary["frames_reconstructed"] and view["scenes"] >= 1
    fusion = summary["fusion"]
    # Counted by reason: what the loop handed on was fused, or skipped because fusion was behind.
    assert fusion["fused"] >= 1 and fusion["fused"] + fusion["behind"] == summary["frames_reconstructed"]
    assert fusion["no_pose"] == fusion["no_camera"] == fusion["over_budget"] == fusion["failed"] == 0
    simulator = build_simulator("face", camera="pinhole", sensor="ideal")
    vertices = np.asarray(o3d.io.read_triangle_mesh(str(tmp_path / "demo" / "scene.ply")).vertices)
    distances = scene_distances(simulator, vertices)
    assert len(vertices) > 1000 and np.median(distances) < 1.0 and (distances <= 2.0).mean() > 0.99


@pytest.mark.parametrize("changes, message", [
    ({}, "--fuse needs --fuse-out FILE or --out DIR"),
    ({"out": "OUT", "fuse-poses": "missing.txt"}, "--fuse-poses missing.txt: no such trajectory file"),
    ({"fuse-out": "nowhere/scene.ply"}, "--fuse-out nowhere/scene.ply: its folder does not exist")])
def test_fuse_settings_a_receiver_cannot_start_with_are_one_line(tmp_path, changes, message, monkeypatch):
    from surfpatch.codec import SurfpatchError
    from surfpatch.daemon import config as cfg
    from surfpatch.daemon.receiver import check_settings
    monkeypatch.chdir(tmp_path)
    values = {"connect": ["tcp://127.0.0.1:1"], "fuse": "tsdf", **{k: (str(tmp_path / v) if k == "out" else v)
                                                                 for k, v in changes.items()}}
    settings = cfg.resolve(cfg.RECEIVER_SETTINGS, values, environ={})
    with pytest.raises(SurfpatchError, match=message):
        check_settings(settings)
