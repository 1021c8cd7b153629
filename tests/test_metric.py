"""Metric 3-D out: a pinhole frame's camera from the command line to point clouds and
meshes in the scene's own geometry, checked against Open3D."""

import json

import numpy as np
import pytest
from PIL import Image

from support import EXAMPLES, one_error, run, usage_error
from surfpatch.codec import Camera, Grid, load_grid, load_record

KINECT = EXAMPLES / "kinect_capture0001_depth_mm.png"
PCL_KINECT = "525,525,319.5,239.5"          # the PCL / TUM Kinect defaults
ROS_YAML = """image_width: 640
image_height: 480
camera_name: kinect_depth
camera_matrix:
  rows: 3
  cols: 3
  data: [525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [525.0, 0.0, 319.5, 0.0, 0.0, 525.0, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
"""


def open3d_points(depth_mm_uint16, depth_scale=1000.0):
    """Open3D's back-projection of a depth image with the PCL Kinect intrinsics, in metres."""
    o3d = pytest.importorskip("open3d")
    intrinsic = o3d.camera.PinholeCameraIntrinsic(640, 480, 525.0, 525.0, 319.5, 239.5)
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(depth_mm_uint16), intrinsic, depth_scale=depth_scale, depth_trunc=1e9)
    return np.asarray(cloud.points)


def read_pcd(path):
    from pypcd4 import PointCloud
    cloud = PointCloud.from_path(path)
    return cloud.metadata.width, cloud.metadata.height, cloud.numpy()


@pytest.mark.parametrize("max_error", ["0", "1"])
def test_encode_with_intrinsics_then_decode_to_pcd_is_open3ds_cloud_within_the_bound(tmp_path, capsys, max_error):
    record, cloud = tmp_path / "k.spc", tmp_path / "k.pcd"
    assert run(capsys, "encode", KINECT, "-o", record, "--profile", "compact", "--max-error", max_error,
               "--intrinsics", PCL_KINECT)[0] == 0
    assert run(capsys, "decode", record, "-o", cloud)[0] == 0
    width, height, points = read_pcd(cloud)
    assert (width, height, points.shape) == (640, 480, (640 * 480, 3))
    depth = np.asarray(Image.open(KINECT))
    valid = depth.ravel() > 0
    assert np.array_equal(~np.isnan(points[:, 2]), valid)            # the invalid set is exact
    reference = open3d_points(depth)
    # Along each ray the point moves by its depth error times the ray's length (<= 1.2 here).
    ray = np.linalg.norm(reference / reference[:, 2:], axis=1)
    error_m = np.linalg.norm(points[valid] - reference, axis=1)
    assert np.all(error_m <= float(max_error) / 1000 * ray + 1e-6)


def test_a_tum_frame_comes_in_at_its_depth_scale(tmp_path, capsys):
    """TUM counts 5000 units per metre: the same scene, five times the numbers."""
    depth = np.asarray(Image.open(KINECT)).astype(np.uint32)
    assert depth.max() * 5 <= 65535
    tum = tmp_path / "tum.png"
    Image.fromarray((depth * 5).astype(np.uint16)).save(tum)
    grid = load_grid(tum, camera={"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5}, depth_scale=5000)
    assert np.array_equal(grid.z_mm, load_grid(KINECT).z_mm, equal_nan=True)
    assert grid.camera.depth_scale == 5000.0
    record, cloud = tmp_path / "tum.spc", tmp_path / "tum.pcd"
    assert run(capsys, "encode", tum, "-o", record, "--profile", "compact", "--max-error", "0.5",
               "--intrinsics", PCL_KINECT, "--depth-scale", "5000")[0] == 0
    assert load_record(record).camera.depth_scale == 5000.0
    assert run(capsys, "decode", record, "-o", cloud)[0] == 0
    points = read_pcd(cloud)[2]
    reference = open3d_points(np.asarray(Image.open(tum)), depth_scale=5000.0)
    assert np.abs(points[~np.isnan(points[:, 2])] - reference).max() <= 0.5e-3 * 1.2 + 1e-6


def test_the_camera_files_of_open3d_and_ros_give_the_same_camera(tmp_path):
    o3d = pytest.importorskip("open3d")
    o3d.io.write_pinhole_camera_intrinsic(str(tmp_path / "kinect.json"),
                                          o3d.camera.PinholeCameraIntrinsic(640, 480, 525.0, 525.0, 319.5, 239.5))
    (tmp_path / "kinect.yaml").write_text(ROS_YAML)
    from surfpatch.camera_files import read_intrinsics
    from_json = load_grid(KINECT, camera=read_intrinsics(str(tmp_path / "kinect.json"))).camera
    from_yaml = load_grid(KINECT, camera=read_intrinsics(str(tmp_path / "kinect.yaml"))).camera
    assert from_json == Camera(525.0, 525.0, 319.5, 239.5, 640, 480)
    assert from_yaml == Camera(525.0, 525.0, 319.5, 239.5, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    # camera_calibration's fisheye model, and a count that is no model's: one line naming the file.
    fisheye = ROS_YAML.replace("plumb_bob", "equidistant").replace("cols: 5", "cols: 4").replace(
        "[0.2624, -0.9531, -0.0054, 0.0026, 1.1633]", "[-0.0111, 0.0512, -0.0484, 0.0095]")
    (tmp_path / "fisheye.yaml").write_text(fisheye)
    from_fisheye = load_grid(KINECT, camera=read_intrinsics(str(tmp_path / "fisheye.yaml"))).camera
    assert (from_fisheye.distortion_model, from_fisheye.distortion) == ("equidistant", (-0.0111, 0.0512, -0.0484, 0.0095))
    (tmp_path / "odd.yaml").write_text(ROS_YAML.replace("plumb_bob", "rational_polynomial"))
    from surfpatch.base import SurfpatchError
    with pytest.raises(SurfpatchError, match="odd.yaml: not a camera file .*distortion model rational_polynomial "
                                             "with 5 coefficients: surfpatch reads plumb_bob \\(5\\)"):
        read_intrinsics(str(tmp_path / "odd.yaml"))


def test_a_paper_record_keeps_its_camera_in_the_sidecar(tmp_path, capsys):
    record = tmp_path / "k.dct"
    assert run(capsys, "encode", KINECT, "-o", record, "--q", "20", "--intrinsics", PCL_KINECT)[0] == 0
    assert json.loads((tmp_path / "k.dct.json").read_text())["camera"]["fx"] == 525.0
    assert load_record(record).camera == Camera(525.0, 525.0, 319.5, 239.5, 640, 480)


def step_frame():
    """A wall at 1200 mm with a box at 700 mm in front of it: one depth edge around the box."""
    depth = np.full((48, 64), 1200, np.uint16)
    depth[10:30, 20:40] = 700
    return depth


def test_a_pinhole_mesh_has_no_triangle_across_a_depth_edge(tmp_path, capsys):
    o3d = pytest.importorskip("open3d")
    frame, record = tmp_path / "step.png", tmp_path / "step.spc"
    Image.fromarray(step_frame()).save(frame)
    assert run(capsys, "encode", frame, "-o", record, "--profile", "compact", "--intrinsics", "52.5,52.5,31.5,23.5")[0] == 0
    for output, args in (("step.ply", ()), ("kept.ply", ("--max-edge-mm", "10000"))):
        assert run(capsys, "decode", record, "-o", tmp_path / output, *args)[0] == 0
    mesh, everything = (o3d.io.read_triangle_mesh(str(tmp_path / name)) for name in ("step.ply", "kept.ply"))
    from surfpatch.codec.meshtext import triangles
    tris = triangles(np.ones((48, 64), bool))
    corner_depths = step_frame().ravel()[tris]
    across = int(np.count_nonzero(corner_depths.min(axis=1) != corner_depths.max(axis=1)))
    assert across == 158                    # the box's outline: 80 cells, 2 of its corners with one flat triangle
    assert len(everything.triangles) == 2 * 47 * 63 and len(mesh.triangles) == 2 * 47 * 63 - across
    vertices = np.asarray(mesh.vertices)
    depths = vertices[np.asarray(mesh.triangles)][:, :, 2]
    assert np.all(depths.max(axis=1) - depths.min(axis=1) == 0)     # every kept triangle is on one surface
    # The vertices are the back-projection, not a relief: the wall's corner is at x = -31.5 * 1200 / 52.5 mm.
    assert vertices[0] == pytest.approx([-31.5 * 1200 / 52.5, -23.5 * 1200 / 52.5, 1200.0])


def test_decode_points_writes_a_point_cloud_in_metres(tmp_path, capsys):
    o3d = pytest.importorskip("open3d")
    record, cloud = tmp_path / "k.spc", tmp_path / "k.ply"
    assert run(capsys, "encode", KINECT, "-o", record, "--profile", "compact", "--intrinsics", PCL_KINECT)[0] == 0
    assert run(capsys, "decode", record, "-o", cloud, "--points")[0] == 0
    points = np.asarray(o3d.io.read_point_cloud(str(cloud)).points)
    reference = open3d_points(np.asarray(Image.open(KINECT)))
    assert points.shape == reference.shape and np.abs(points - reference).max() < 1e-6


def test_a_grid_without_a_camera_keeps_its_relief_in_its_pcd(tmp_path):
    from surfpatch.codec import save_grid
    grid = Grid(np.array([[500.0, np.nan], [502.0, 503.0]]), 2.0, 3.0)
    save_grid(grid, tmp_path / "g.pcd")
    width, height, points = read_pcd(tmp_path / "g.pcd")
    assert (width, height) == (2, 2)
    # An invalid point is NaN in x, y and z, as PCL marks it.
    assert np.allclose(points, [[0, 0, 0.5], [np.nan] * 3, [0, 0.002, 0.502], [0.003, 0.002, 0.503]],
                       equal_nan=True)


@pytest.mark.parametrize("scale", ["0", "-1000", "nan"])
def test_a_depth_scale_that_is_not_positive_is_refused(tmp_path, capsys, scale):
    usage_error(capsys, "encode", KINECT, "-o", tmp_path / "k.spc", "--depth-scale", scale,
                expect=f"a depth scale (units per metre) must be > 0, got {scale}")
    assert not (tmp_path / "k.spc").exists()


@pytest.mark.parametrize("args, expect", [
    (("--intrinsics", "525,525,nan,239.5"), "camera cx nan is not a finite number"),
    (("--intrinsics=-525,525,319.5,239.5",), "focal lengths must be positive"),
    (("--intrinsics", "525,525"), "expected FX,FY,CX,CY"),
    (("--intrinsics", "missing.yaml"), "missing.yaml: no such camera file"),
])
def test_bad_cameras_and_depth_scales_are_one_line(tmp_path, capsys, args, expect):
    one_error(capsys, "encode", KINECT, "-o", tmp_path / "k.spc", "--profile", "compact", *args, expect=expect)
    assert not (tmp_path / "k.spc").exists()


def test_a_camera_file_of_another_size_is_one_line(tmp_path, capsys):
    (tmp_path / "small.yaml").write_text(ROS_YAML.replace("image_width: 640", "image_width: 320"))
    (tmp_path / "broken.json").write_text("{not json")
    one_error(capsys, "encode", KINECT, "-o", tmp_path / "k.spc", "--intrinsics", tmp_path / "small.yaml",
              expect="the camera is 320 x 480 pixels, the frame 640 x 480")
    one_error(capsys, "encode", KINECT, "-o", tmp_path / "k.spc", "--intrinsics", tmp_path / "broken.json",
              expect="broken.json: not a camera file (JSONDecodeError")
    one_error(capsys, "decode", tmp_path / "k.spc", "-o", tmp_path / "k.npy", "--points",
              expect="--points writes a .ply point cloud; the output here is .npy")


def test_a_simulated_frame_file_carries_the_simulators_camera(tmp_path):
    pytest.importorskip("open3d")
    from surfpatch.simulators import build_simulator
    from surfpatch.simulators.output import write_frame
    simulator = build_simulator("terrain", "pinhole", "ideal", size=(64, 48), intrinsics=(52.5, 52.5, 31.5, 23.5))
    path = write_frame(simulator.render(0), simulator.camera, tmp_path)
    grid = load_grid(path)
    assert grid.camera == Camera(52.5, 52.5, 31.5, 23.5, 64, 48, frame_id="sim_optical_frame")
    assert json.loads(path.with_name(path.name + ".json").read_text())["camera"]["type"] == "pinhole"


@pytest.mark.parametrize("profile", ["paper", "compact"])
def test_the_camera_survives_the_daemons_step_in_either_profile(profile):
    """A paper record cannot hold the camera, so the record message's header carries
    it; a compact record carries it itself. The receiver's grid has it either way."""
    from surfpatch.codec import profile_codec
    from surfpatch.daemon.encoding import encode_frame
    from surfpatch.daemon.receiver import reconstruct
    from surfpatch.daemon.wire import pack_frame
    camera = Camera(525.0, 525.0, 319.5, 239.5, 640, 480, (0.1, -0.2, 0.0, 0.001, 0.0), "kinect_optical", 1000.0)
    depth = np.asarray(Image.open(KINECT))
    parts = pack_frame(depth, sensor="cam0", seq=0, capture_ns=1, pitch_mm=(5.0, 5.0), camera=camera)
    record, _ = encode_frame(parts, profile_codec(profile, q=20).get_config())
    _, grid = reconstruct(record)
    assert grid.camera == camera
