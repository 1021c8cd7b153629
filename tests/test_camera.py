"""The pinhole camera model: back-projection against Open3D, distortion, refusals."""

import numpy as np
import pytest

from support import EXAMPLES
from surfpatch.codec import InputError, load_grid
from surfpatch.codec.camera import Camera, distort, undistort

# The PCL / TUM Kinect defaults, and the TUM freiburg1 RGB calibration's distortion.
KINECT = dict(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
FREIBURG1_DISTORTION = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)


def kinect_depth_mm():
    return load_grid(EXAMPLES / "kinect_capture0001_depth_mm.png").z_mm


def test_back_projection_is_open3ds_on_a_real_frame():
    o3d = pytest.importorskip("open3d")
    z_mm = kinect_depth_mm()
    depth = o3d.geometry.Image(np.where(np.isnan(z_mm), 0, z_mm).astype(np.uint16))
    intrinsic = o3d.camera.PinholeCameraIntrinsic(640, 480, 525.0, 525.0, 319.5, 239.5)
    reference = np.asarray(o3d.geometry.PointCloud.create_from_depth_image(
        depth, intrinsic, depth_scale=1000.0, depth_trunc=1e9, project_valid_depth_only=True).points)
    points = Camera(**KINECT).points_m(z_mm)
    assert points.shape == (480, 640, 3)
    valid = ~np.isnan(z_mm)
    assert np.array_equal(np.isnan(points[..., 2]), ~valid)
    ours = points[valid]                                     # row-major, as Open3D lists them
    # Open3D computes in float32: 1e-7 m apart at 3 m, within the 1e-6 m.
    assert ours.shape == reference.shape and np.abs(ours - reference).max() < 1e-6


def test_distortion_round_trips_within_a_millionth_of_a_pixel_over_the_image():
    camera = Camera(**KINECT, distortion=FREIBURG1_DISTORTION)
    v, u = np.mgrid[0:480, 0:640].astype(float)
    x_d, y_d = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    x, y = undistort(x_d, y_d, camera.distortion)
    u_back, v_back = distort(x, y, camera.distortion)
    assert np.abs(camera.fx * u_back + camera.cx - u).max() < 1e-6
    assert np.abs(camera.fy * v_back + camera.cy - v).max() < 1e-6
    assert np.abs(x - x_d).max() > 0.01                     # the distortion is not negligible here


def test_a_distorted_camera_projects_its_points_back_to_their_pixels():
    camera = Camera(**KINECT, distortion=FREIBURG1_DISTORTION)
    z_mm = kinect_depth_mm()
    points = camera.points_m(z_mm)
    valid = ~np.isnan(z_mm)
    u, v = camera.project(points[valid])
    rows, cols = np.nonzero(valid)
    assert np.abs(u - cols).max() < 1e-6 and np.abs(v - rows).max() < 1e-6


# Lenses of the other two models, with coefficients of the size their cameras report:
# an Azure Kinect's depth camera (rational_polynomial, 640 x 576 NFOV) and a RealSense
# T265's fisheye (equidistant, 848 x 800: Kannala-Brandt k1..k4).
AZURE = dict(fx=504.2, fy=504.3, cx=322.8, cy=334.5, width=640, height=576, distortion_model="rational_polynomial",
             distortion=(6.51, 4.62, -1.2e-05, -4.3e-05, 0.24, 6.83, 6.81, 1.29))
T265 = dict(fx=286.2, fy=287.2, cx=421.8, cy=399.4, width=848, height=800, distortion_model="equidistant",
            distortion=(-0.0111, 0.0512, -0.0484, 0.0095))


def _opencv_lens(camera):
    matrix = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]])
    return matrix, np.array(camera.distortion)


@pytest.mark.parametrize("lens", [AZURE, T265, {**KINECT, "distortion": FREIBURG1_DISTORTION}],
                         ids=["rational_polynomial", "equidistant", "plumb_bob"])
def test_each_distortion_model_projects_as_opencv_does(lens):
    cv2 = pytest.importorskip("cv2")
    camera = Camera(**lens)
    rng = np.random.default_rng(7)
    # Points within 60 degrees of the axis, 0.3-5 m away: inside every one of these lenses.
    angle, azimuth = rng.uniform(0, np.radians(60), 2000), rng.uniform(0, 2 * np.pi, 2000)
    rays = np.stack([np.sin(angle) * np.cos(azimuth), np.sin(angle) * np.sin(azimuth), np.cos(angle)], axis=-1)
    points = rays * rng.uniform(0.3, 5.0, (2000, 1))
    u, v = camera.project(points)
    matrix, coefficients = _opencv_lens(camera)
    if camera.distortion_model == "equidistant":
        reference, _ = cv2.fisheye.projectPoints(points[:, None, :], np.zeros(3), np.zeros(3), matrix, coefficients)
    else:
        reference, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), matrix, coefficients)
    reference = reference.reshape(-1, 2)
    assert np.abs(u - reference[:, 0]).max() < 1e-6 and np.abs(v - reference[:, 1]).max() < 1e-6
    assert np.abs(u - (camera.fx * points[:, 0] / points[:, 2] + camera.cx)).max() > 5   # the lens matters


@pytest.mark.parametrize("lens", [AZURE, T265], ids=["rational_polynomial", "equidistant"])
def test_each_distortion_model_undistorts_as_opencv_does_and_every_pixel_round_trips(lens):
    cv2 = pytest.importorskip("cv2")
    camera = Camera(**lens)
    x, y = camera.rays()
    valid = np.isfinite(x)
    if camera.distortion_model == "equidistant":
        # A ray for every pixel inside the image of the 90-degree cone (z > 0), none outside.
        v, u = np.mgrid[0:camera.height, 0:camera.width]
        radius = np.hypot((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy)
        edge = distort(np.array([1e12]), np.array([0.0]), camera.distortion, "equidistant")[0][0]
        assert valid[radius < 0.999 * edge].all() and not valid[radius > edge].any() and valid.mean() > 0.7
    else:
        assert valid.all()
    v, u = np.nonzero(valid)
    u_back, v_back = camera.project(np.stack([x[valid], y[valid], np.ones(valid.sum())], axis=-1))
    assert np.abs(u_back - u).max() < 1e-6 and np.abs(v_back - v).max() < 1e-6
    # OpenCV's own inverse, iterated to convergence, agrees to 1e-7 of a normalised unit.
    matrix, coefficients = _opencv_lens(camera)
    pixels = np.stack([u, v], axis=-1).astype(np.float64)[::97, None, :]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    if camera.distortion_model == "equidistant":
        reference = cv2.fisheye.undistortPoints(pixels, matrix, coefficients, criteria=criteria)
    else:
        iterated = getattr(cv2, "undistortPointsIter", None)           # OpenCV 4's name; 5 folds it in
        reference = iterated(pixels, matrix, coefficients, None, None, criteria) if iterated else \
            cv2.undistortPoints(pixels, matrix, coefficients, None, None, None, criteria)
    reference = reference.reshape(-1, 2)
    # OpenCV marks a point it cannot invert -1e6 (the fisheye's last pixels before 90
    # degrees, where tan is steep); elsewhere the two agree to 1e-7, relative far off axis.
    kept = (reference > -1e5).all(axis=1)
    assert kept.mean() > 0.99
    scale = np.maximum(1.0, np.abs(reference[kept]))
    assert (np.abs(x[valid][::97][kept] - reference[kept, 0]) / scale[:, 0]).max() < 1e-7
    assert (np.abs(y[valid][::97][kept] - reference[kept, 1]) / scale[:, 1]).max() < 1e-7


def test_a_lens_has_one_spelling_and_unknown_models_are_refused():
    plumb = Camera(**{**AZURE, "distortion_model": "plumb_bob", "distortion": AZURE["distortion"][:5]})
    assert Camera(**{**AZURE, "distortion": AZURE["distortion"][:5] + (0.0, 0.0, 0.0)}) == plumb
    assert Camera(**{**T265, "distortion": (0.0,) * 4}).distortion_model == "plumb_bob"      # no lens at all
    for camera in (Camera(**AZURE), Camera(**T265), plumb):
        assert Camera.from_config(camera.get_config()) == camera
    assert "distortion_model" not in plumb.get_config()
    with pytest.raises(InputError, match="distortion model 'kannala_brandt': surfpatch reads plumb_bob, "
                                         "rational_polynomial, equidistant"):
        Camera(**{**T265, "distortion_model": "kannala_brandt"})
    with pytest.raises(InputError, match="has 5 coefficients; equidistant has 4"):
        Camera(**{**T265, "distortion": FREIBURG1_DISTORTION})


def test_the_config_round_trips_exactly():
    camera = Camera(**KINECT, distortion=FREIBURG1_DISTORTION, frame_id="camera_depth_optical_frame",
                    depth_scale=5000.0)
    assert Camera.from_config(camera.get_config()) == camera
    assert Camera(**KINECT).get_config() == {**KINECT, "depth_scale": 1000.0}
    assert Camera(**KINECT, distortion=(0, 0, 0, 0, 0)).distortion == ()   # all zero: none


@pytest.mark.parametrize("change, message", [
    ({"fx": 0.0}, "focal lengths must be positive"), ({"fy": -525.0}, "focal lengths must be positive"),
    ({"cx": float("nan")}, "cx nan is not a finite number"), ({"fx": float("inf")}, "fx inf is not a finite"),
    ({"depth_scale": 0.0}, "depth scale 0"), ({"depth_scale": -1000.0}, "depth scale -1000"),
    ({"width": 0}, "width 0"), ({"height": 2.5}, "height 2.5"),
    ({"distortion": (0.1, 0.2, 0.0, 0.0)}, "has 4 coefficients"), ({"frame_id": "a b"}, "frame_id 'a b'"),
])
def test_a_bad_camera_is_refused_in_one_line(change, message):
    with pytest.raises(InputError, match=message):
        Camera(**{**KINECT, **change})


def test_a_frame_of_another_size_is_refused():
    with pytest.raises(InputError, match="the camera is 640 x 480 pixels, the frame 320 x 240"):
        Camera(**KINECT).points_m(np.ones((240, 320)))


@pytest.mark.parametrize("config, message", [
    ([1, 2], "a camera is a map"), ({"fx": 1.0}, "camera needs fy, cx, cy, width, height"),
    ({**KINECT, "skew": 0}, "unknown fields: skew"), ({**KINECT, "distortion": "none"}, "list of numbers")])
def test_a_bad_camera_config_is_refused(config, message):
    with pytest.raises(InputError, match=message):
        Camera.from_config(config)


# ------------------------------------------------------------------ in grids and records

def kinect_grid(**camera):
    from surfpatch.codec import Grid
    return Grid(kinect_depth_mm(), camera=Camera(**{**KINECT, **camera}))


@pytest.mark.parametrize("extra", [{}, {"distortion": FREIBURG1_DISTORTION, "frame_id": "camera_depth_optical_frame",
                                        "depth_scale": 5000.0}])
def test_the_camera_travels_exactly_in_a_compact_record_under_its_crc(extra):
    from surfpatch.codec import CompactCodec, RecordError
    grid = kinect_grid(**extra)
    codec = CompactCodec(max_error_mm=1.0)
    record = codec.encode(grid)
    decoded = codec.decode(record)
    assert decoded.camera == grid.camera
    points = decoded.points_mm()
    assert points.shape == (int(grid.valid.sum()), 3)
    # Each point is its sample's ray at the decoded depth: within the bound along the ray.
    assert np.abs(points - grid.points_mm()).max() <= 1.0 * np.hypot(np.hypot(320 / 525, 240 / 525), 1) + 1e-9
    header = record.split(" ")
    word = next(w for w in header if w.startswith("camera="))
    tampered = record.replace(word, word.replace("525.0", "526.0", 1))
    with pytest.raises(RecordError, match="CRC-32"):
        codec.decode(tampered)


@pytest.mark.parametrize("words, message", [
    ("distortion=0.1,0,0,0,0", "without camera="), ("depth_scale=5000.0", "without camera="),
    ("camera=525,525,319.5", "camera='525,525,319.5' is not valid"),
    ("camera=-525,525,319.5,239.5", "focal lengths must be positive"),
    ("camera=525,525,319.5,239.5 depth_scale=0", "depth scale 0"),
    ("camera=525,525,319.5,239.5 frame_id=a\tb", "frame_id"),
])
def test_bad_camera_words_are_refused_by_name(words, message):
    from surfpatch.codec import RecordError
    from surfpatch.codec.compact.header import parse_compact_header
    line = ("surfpatch-compact/2 mode=bound shape=480x640 k1=1.0 k2=1.0 max_error=1.0 relative_error=0.0 unit=1.0 "
            f"frame=key {words} bytes=100 crc32=00000000")
    with pytest.raises(RecordError, match=message):
        parse_compact_header(line)


def test_densified_rows_keep_a_camera_that_sees_the_planes_where_they_were():
    from surfpatch.codec import densify
    grid = kinect_grid()
    dense = densify(grid, 2)
    assert dense.camera.height == dense.shape[0] == 3 * 479 + 1 and dense.camera.fy == 3 * 525.0
    # The plane rows (every third) back-project to the same points as before.
    planes = dense.camera.points_m(dense.z_mm)[::3]
    assert np.allclose(planes, grid.camera.points_m(grid.z_mm), equal_nan=True, atol=1e-12)


def test_a_grid_refuses_a_camera_of_another_size():
    from surfpatch.codec import Grid
    with pytest.raises(InputError, match="the camera is 640 x 480 pixels, the frame 64 x 48"):
        Grid(np.ones((48, 64)), camera=Camera(**KINECT))


def test_the_footprint_pitch_is_at_the_median_valid_depth():
    camera = Camera(500.0, 250.0, 1.5, 1.0, 4, 3)
    depth = np.array([[0, 1000, 2000, 3000], [0, 0, 1000, 3000], [2000, 2000, 0, 0]], np.uint16)
    assert camera.footprint_mm(depth) == (2000 / 250.0, 2000 / 500.0)
    assert camera.footprint_mm(np.where(depth == 0, np.nan, depth)) == (8.0, 4.0)     # NaN invalid as 0 is
    assert camera.footprint_mm(np.zeros((3, 4), np.uint16)) == (4.0, 2.0)             # nothing valid: at 1 m
