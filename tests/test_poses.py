"""Where the camera was: a recording's /tf (a moving camera_link, a static optical
frame below it) gives each frame its pose, as the simulator rendered it, and fusing by
those poses gives the surface the record's own poses give."""

import numpy as np
import pytest

from support import EXAMPLES, one_error, write_depth_bag
from surfpatch.bags import DepthRecording
from surfpatch.tf_tree import TransformTree

pytest.importorskip("rosbags")

#: ROS's optical frame below camera_link: z forward, x right, y down.
OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
START_NS, PERIOD_NS = 1_700_000_000_000_000_000, 33_333_333


def orbit_recording(tmp_path, kind, count=8):
    """A recording of a simulated orbit of the face with its poses on /tf: (path, the
    simulator's poses, the frames)."""
    from surfpatch.simulators import build_simulator
    simulator = build_simulator("face", camera="pinhole", sensor="ideal", pose="orbit", speed=60.0)
    rendered = [simulator.render(index) for index in range(count)]
    poses = [np.asarray(frame.meta["pose"]) for frame in rendered]
    transforms = [(START_NS, "camera_link", "camera_depth_optical_frame", OPTICAL, True)]
    # camera_link in map, so that map <- camera_link <- optical is the rendered pose.
    transforms += [(START_NS + index * PERIOD_NS, "map", "camera_link", pose @ np.linalg.inv(OPTICAL), False)
                   for index, pose in enumerate(poses)]
    path = write_depth_bag(tmp_path / ("orbit.bag" if kind == "ros1" else f"orbit_{kind}"), kind,
                           [frame.depth_uint16() for frame in rendered], transforms=transforms)
    return path, poses, rendered


@pytest.mark.parametrize("kind", ["ros1", "mcap", "sqlite3"])
def test_a_recording_s_tf_gives_each_frame_the_pose_it_was_rendered_from(tmp_path, kind):
    path, poses, _ = orbit_recording(tmp_path, kind)
    with DepthRecording(path) as recording:
        read = list(recording.frames())
        assert recording.tf_topics == ["/tf", "/tf_static"] and recording.unposed == 0
    assert len(read) == len(poses)
    for frame, pose in zip(read, poses):
        assert np.abs(frame.pose_mm - pose).max() < 1e-6              # mm; the rotation to 1e-9
        assert np.array_equal(frame.wire_fields()["pose"], frame.pose_mm)
        assert np.array_equal(frame.grid().pose, frame.pose_mm)
    with DepthRecording(path, world_frame="camera_link") as recording:   # a frame of the tree as the world
        assert np.abs(next(recording.frames()).pose_mm - OPTICAL).max() < 1e-9
    with DepthRecording(path, world_frame="base_link") as recording:     # not above the camera: no pose
        assert next(recording.frames()).pose_mm is None and recording.unposed == 1


def test_the_transform_tree_refuses_what_is_no_transform_and_loops():
    tree = TransformTree()
    tree.add("map", "a", 0, (0, 0, 0), (0, 0, 0, 2.0), False)             # not a unit quaternion
    tree.add("map", "a", 0, (float("nan"), 0, 0), (0, 0, 0, 1), False)
    tree.add("a", "a", 0, (0, 0, 0), (0, 0, 0, 1), True)                   # its own parent
    assert tree.refused == 3 and tree.pose_mm("a", 0) is None
    tree.add("b", "c", 0, (0, 0, 0), (0, 0, 0, 1), True)
    tree.add("c", "b", 0, (0, 0, 0), (0, 0, 0, 1), True)                   # a loop
    assert tree.pose_mm("b", 0) is None
    tree.add("map", "d", 10, (1, 0, 0), (0, 0, 0, 1), False)
    tree.add("map", "d", 20, (2, 0, 0), (0, 0, 0, 1), False)
    assert [tree.pose_mm("d", t)[0, 3] for t in (0, 15, 20, 99)] == [1000.0, 1000.0, 2000.0, 2000.0]


def test_fusing_by_the_recording_s_tf_gives_the_surface_the_rendered_poses_give(tmp_path):
    pytest.importorskip("open3d")
    from surfpatch.daemon.fusion import TsdfVolume, pinhole_depth
    path, poses, rendered = orbit_recording(tmp_path, "mcap", 6)
    with DepthRecording(path) as recording:
        read = list(recording.frames())
    meshes = []
    for source in ("tf", "rendered"):
        volume = TsdfVolume(2.0, 4096)
        for frame, pose in zip(read, poses):
            grid = frame.grid()
            volume.integrate(pinhole_depth(grid), grid.camera, frame.pose_mm if source == "tf" else pose)
        meshes.append(np.asarray(volume.mesh_and_points()[0].vertices))
    assert len(meshes[0]) == len(meshes[1]) > 5000
    assert np.abs(np.sort(meshes[0], axis=0) - np.sort(meshes[1], axis=0)).max() < 1e-3


def test_world_frame_without_a_recording_is_refused_in_one_line(tmp_path, capsys):
    one_error(capsys, "encode", EXAMPLES / "kinect_capture0001_depth_mm.png", "--world-frame", "map", "-o",
              tmp_path / "k.spc", expect="--world-frame are for a recording")


def test_a_rotation_s_quaternion_gives_the_rotation_back_on_every_branch():
    """quaternion_xyzw inverts pose_mm: large trace, and each axis's largest diagonal
    (Shepperd's four branches), w kept >= 0."""
    from scipy.spatial.transform import Rotation
    from surfpatch.daemon.poses import pose_mm, quaternion_xyzw
    rotations = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    rotations += list(Rotation.random(200, random_state=5).as_matrix())
    for rotation in rotations:
        q = quaternion_xyzw(rotation)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(pose_mm((0, 0, 0), q)[:3, :3], rotation, atol=1e-12)
