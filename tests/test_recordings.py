"""Recorded streams in and out: ROS 1 bags, ROS 2 bags (sqlite3, MCAP) and .mcap files
built here with rosbags from the real Kinect frames, replayed through a real encoder
and receiver, and the receiver's MCAP read back with rosbags and mcap."""

import contextlib
import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from support import (KINECT_INTRINSICS, delivered, free_port, kinect_depth_frames, one_error, run, usage_error,
                     wait_delivered, write_depth_bag)
from surfpatch.bags import BagError, DepthRecording
from surfpatch.codec import Camera
from surfpatch.daemon.process import DaemonProcess

pytest.importorskip("rosbags")

KINECT_CAMERA = Camera(**KINECT_INTRINSICS, width=640, height=480, frame_id="camera_depth_optical_frame")


kinect_frames = kinect_depth_frames


def bag_path(tmp_path, kind):
    return tmp_path / ("depth.bag" if kind == "ros1" else f"depth_{kind}")


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("encoding, compressed", [("16UC1", False), ("32FC1", False), ("16UC1", True),
                                                  ("16UC1", "rvl")])
def test_every_kind_of_recording_gives_the_frames_their_camera_and_stamps(tmp_path, kind, encoding, compressed):
    frames = kinect_frames()
    path = write_depth_bag(bag_path(tmp_path, kind), kind, frames, encoding=encoding, compressed=compressed)
    with DepthRecording(path) as recording:
        read = list(recording.frames())
        assert recording.camera_topic == "/camera/depth/camera_info" and recording.skipped.count == 0
    assert len(read) == len(frames)
    for index, (frame, original) in enumerate(zip(read, frames)):
        # 32FC1 metres of whole millimetres come back as the integers (float32 cannot hold 2.967 m).
        assert frame.depth_mm.dtype == np.uint16 and np.array_equal(frame.depth_mm, original)
        assert frame.camera == KINECT_CAMERA
        assert frame.capture_ns == 1_700_000_000_000_000_000 + index * 33_333_333


def test_a_bare_mcap_file_and_a_depth_scale(tmp_path):
    frames = [frame // 2 for frame in kinect_frames()]                # as a source counting 2 mm units
    folder = write_depth_bag(tmp_path / "half", "mcap", frames)
    mcap = next(folder.glob("*.mcap"))
    with DepthRecording(mcap, depth_scale=500.0) as recording:
        read = list(recording.frames())
    assert read[0].depth_mm.dtype == np.float32 and read[0].camera.depth_scale == 500.0
    assert np.array_equal(np.nan_to_num(read[0].depth_mm), frames[0] * 2.0)


def test_a_realsense_bag_finds_its_camera_under_info(tmp_path):
    """realsense-ros / the RealSense Viewer: .../Depth_0/image/data and .../Depth_0/info/camera_info."""
    frames = kinect_frames()[:2]
    path = write_depth_bag(tmp_path / "realsense.bag", "ros1", frames, topic="/device_0/sensor_0/Depth_0/image/data",
                           info_topic="/device_0/sensor_0/Depth_0/info/camera_info")
    with DepthRecording(path) as recording:
        assert recording.topic == "/device_0/sensor_0/Depth_0/image/data"
        assert recording.camera_topic == "/device_0/sensor_0/Depth_0/info/camera_info"
        assert [frame.camera.fx for frame in recording.frames()] == [525.0, 525.0]


REALSENSE_TOPICS = dict(topic="/device_0/sensor_0/Depth_0/image/data",
                        info_topic="/device_0/sensor_0/Depth_0/info/camera_info")


@pytest.mark.parametrize("units, scale", [(0.001, 1000.0), (0.0001, 10000.0), (0.0005, 2000.0)])
def test_a_realsense_bag_s_depth_units_say_what_its_integers_count(tmp_path, units, scale):
    """0.6 read a D405's 0.0001 m units as mm: clouds ten times too far."""
    frames = kinect_frames()[:2]
    path = write_depth_bag(tmp_path / "d4xx.bag", "ros1", frames, depth_units=units, **REALSENSE_TOPICS)
    with DepthRecording(path) as recording:
        read = list(recording.frames())
        assert recording.depth_units_topic == "/device_0/sensor_0/option/Depth Units/value"
        assert recording.depth_scale == scale
    assert [frame.camera.depth_scale for frame in read] == [scale, scale]
    if scale == 1000.0:
        assert read[0].depth_mm.dtype == np.uint16 and np.array_equal(read[0].depth_mm, frames[0])
    else:
        assert np.array_equal(np.nan_to_num(read[0].depth_mm), (frames[0] * (1000.0 / scale)).astype(np.float32))
    with DepthRecording(path, depth_scale=1000.0) as recording:        # --depth-scale: the user knows better
        assert recording.depth_units_topic is None and next(recording.frames()).camera.depth_scale == 1000.0


def test_a_hostile_depth_units_option_is_one_line(tmp_path):
    path = write_depth_bag(tmp_path / "odd.bag", "ros1", kinect_frames()[:1], depth_units=1e-30, **REALSENSE_TOPICS)
    with pytest.raises(BagError, match="Depth Units/value says 1e-30 m a depth unit; give --depth-scale"):
        DepthRecording(path).__enter__()


AZURE_LENS = ("rational_polynomial", (0.51, -2.7, 1.2e-4, -4.3e-05, 1.47, 0.39, -2.53, 1.4))
FISHEYE_LENS = ("equidistant", (-0.0111, 0.0512, -0.0484, 0.0095))


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
@pytest.mark.parametrize("lens", [AZURE_LENS, FISHEYE_LENS], ids=["rational_polynomial", "equidistant"])
def test_rational_polynomial_and_equidistant_cameras_are_carried_and_undistorted(tmp_path, kind, lens, capsys):
    """0.6 dropped every frame of an Azure Kinect's rational_polynomial CameraInfo."""
    cv2 = pytest.importorskip("cv2")
    frames = kinect_frames()[:2]
    path = write_depth_bag(bag_path(tmp_path, kind), kind, frames, lens=lens)
    with DepthRecording(path) as recording:
        read = list(recording.frames())
        assert recording.skipped.count == 0
    camera = read[0].camera
    assert (camera.distortion_model, camera.distortion) == lens
    # The record carries the lens exactly, and decode's cloud is OpenCV's undistortion of the pixels.
    status, _ = run(capsys, "encode", path, "--profile", "compact", "-o", tmp_path / "rec")
    records = sorted((tmp_path / "rec").glob("*.spc"))
    assert status == 0 and len(records) == 2
    from surfpatch.codec import load_record
    assert load_record(records[0]).camera == camera
    status, _ = run(capsys, "decode", records[0], "--points", "-o", tmp_path / "cloud.ply")
    assert status == 0
    o3d = pytest.importorskip("open3d")
    points = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "cloud.ply")).points)
    rows, cols = np.nonzero(frames[0] > 0)
    matrix = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]])
    pixels = np.stack([cols, rows], axis=-1).astype(np.float64)[:, None, :]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    if lens[0] == "equidistant":
        rays = cv2.fisheye.undistortPoints(pixels, matrix, np.array(lens[1]), criteria=criteria)
    else:
        iterated = getattr(cv2, "undistortPointsIter", None)
        rays = iterated(pixels, matrix, np.array(lens[1]), None, None, criteria) if iterated else \
            cv2.undistortPoints(pixels, matrix, np.array(lens[1]), None, None, None, criteria)
    z_m = frames[0][rows, cols] / 1000.0
    expected = np.concatenate([rays.reshape(-1, 2) * z_m[:, None], z_m[:, None]], axis=1)
    assert points.shape == expected.shape
    # Lossless compact record: the cloud is OpenCV's to float32 and 1e-7 of a normalised unit.
    assert np.abs(points - expected).max() < 1e-5


def test_intrinsics_replace_a_recording_s_camera(tmp_path, capsys):
    frames = kinect_frames()[:1]
    path = write_depth_bag(tmp_path / "plain.bag", "ros1", frames)
    with DepthRecording(path, camera={"fx": 600.0, "fy": 601.0, "cx": 320.0, "cy": 240.0}) as recording:
        camera = next(recording.frames()).camera
    assert (camera.fx, camera.fy, camera.width, camera.height) == (600.0, 601.0, 640, 480)
    with pytest.raises(BagError, match="--intrinsics is 320 x 240, the images on /camera/depth/image_raw 640 x 480"):
        with DepthRecording(path, camera={"fx": 600.0, "fy": 601.0, "cx": 160.0, "cy": 120.0, "width": 320,
                                          "height": 240}) as recording:
            list(recording.frames())
    status, _ = run(capsys, "encode", path, "--intrinsics", "600,601,320,240", "-o", tmp_path / "out")
    assert status == 0


def test_the_camera_info_topic_can_be_named_and_a_wrong_name_lists_the_real_ones(tmp_path):
    frames = kinect_frames()[:1]
    path = write_depth_bag(tmp_path / "odd.bag", "ros1", frames, info_topic="/calibration/depth_info")
    with DepthRecording(path) as recording:                       # the only CameraInfo: taken
        assert recording.camera_topic == "/calibration/depth_info"
    with DepthRecording(path, camera_info_topic="/calibration/depth_info") as recording:
        assert next(recording.frames()).camera == KINECT_CAMERA
    with pytest.raises(BagError, match="no CameraInfo topic /camera/info; it has /calibration/depth_info"):
        DepthRecording(path, camera_info_topic="/camera/info").__enter__()


def test_corrupt_and_unreadable_messages_are_counted_and_skipped(tmp_path):
    frames = kinect_frames()
    path = write_depth_bag(tmp_path / "bad.bag", "ros1", frames, corrupt=(1,))
    with DepthRecording(path) as recording:
        read = list(recording.frames())
        assert recording.skipped.reasons == {"bad_message": 1}
    assert [frame.capture_ns for frame in read] == [1_700_000_000_000_000_000 + i * 33_333_333
                                                    for i in range(len(frames)) if i != 1]



def test_mono16_is_millimetres_and_compressed_32fc1_inverse_depth_is_within_its_quantisation(tmp_path):
    frames = kinect_frames()[:2]
    with DepthRecording(write_depth_bag(tmp_path / "mono.bag", "ros1", frames, encoding="mono16")) as recording:
        assert [np.array_equal(f.depth_mm, original) for f, original in zip(recording.frames(), frames)] == [True] * 2
    path = write_depth_bag(tmp_path / "inverse.bag", "ros1", frames, encoding="32FC1", compressed=True)
    with DepthRecording(path) as recording:
        read = list(recording.frames())
    for frame, original in zip(read, frames):
        valid = original > 0
        assert np.array_equal(np.isfinite(frame.depth_mm), valid)
        # One quantisation step of inverse depth is z^2 / A: 0.9 mm at 3 m.
        step_mm = (original[valid] / 1000.0) ** 2 / 10100.0 * 1000
        assert np.all(np.abs(frame.depth_mm[valid] - original[valid]) <= step_mm / 2 + 1e-3)


def test_rvl_round_trips_and_a_damaged_code_is_a_status_not_a_crash():
    from surfpatch.rvl import rvl_decode, rvl_encode
    for image in [*kinect_frames()[:2], np.zeros(640 * 480, np.uint16), np.arange(1, 5000, dtype=np.uint16)]:
        image = image.ravel()
        out = np.empty_like(image)
        words = rvl_encode(image)
        assert rvl_decode(words, out) == 0 and np.array_equal(out, image)
        assert rvl_decode(words[:len(words) // 2], out) in (1, 2)           # cut short
    assert rvl_decode(np.full(4, 0xFFFFFFFF, np.uint32), np.empty(100, np.uint16)) in (1, 2)


def test_a_topic_of_colour_images_is_one_line(tmp_path, capsys):
    rgb = write_depth_bag(tmp_path / "rgb.bag", "ros1", kinect_frames()[:2], encoding="rgb8")
    with pytest.raises(BagError, match="/camera/depth/image_raw holds rgb8 images; surfpatch reads 16UC1, mono16, "
                                       "32FC1 and compressedDepth \\(PNG, RVL\\)"):
        with DepthRecording(rgb) as recording:
            list(recording.frames())
    one_error(capsys, "encode", rgb, "-o", tmp_path / "out", expect="holds rgb8 images")
    small = write_depth_bag(tmp_path / "small.bag", "ros1", kinect_frames()[:1], camera_size=(240, 320))
    one_error(capsys, "encode", small, "-o", tmp_path / "out", expect="CameraInfo on /camera/depth/camera_info is "
                                                                     "320 x 240")
    assert not (tmp_path / "out").exists()


def test_bad_recordings_are_one_line_that_says_what_is_there(tmp_path):
    frames = kinect_frames()[:1]
    path = write_depth_bag(tmp_path / "d.bag", "ros1", frames)
    with pytest.raises(BagError, match=r"no topic /nope; it has /camera/depth/image_raw \(Image\), "
                                       r"/camera/depth/camera_info \(CameraInfo\)"):
        DepthRecording(path, topic="/nope").__enter__()
    with pytest.raises(BagError, match="holds sensor_msgs/msg/CameraInfo, not depth images"):
        DepthRecording(path, topic="/camera/depth/camera_info").__enter__()
    (tmp_path / "not.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    with pytest.raises(BagError, match="not.bag: not a ROS bag or MCAP recording"):
        DepthRecording(tmp_path / "not.bag").__enter__()
    small = write_depth_bag(tmp_path / "small.bag", "ros1", frames, camera_size=(240, 320))
    with pytest.raises(BagError, match="CameraInfo on /camera/depth/camera_info is 320 x 240, the images on "
                                       "/camera/depth/image_raw 640 x 480"):
        with DepthRecording(small) as recording:
            list(recording.frames())


def test_the_command_line_refuses_bad_recordings_in_one_line(tmp_path, capsys):
    path = write_depth_bag(tmp_path / "d.bag", "ros1", kinect_frames()[:1])
    one_error(capsys, "encode", path, "-o", tmp_path / "out", "--topic", "/nope", expect="no topic /nope; it has")
    one_error(capsys, "replay", path, "--endpoint", "tcp://127.0.0.1:1", "--topic", "/nope", expect="no topic /nope")
    (tmp_path / "not.mcap").write_bytes(b"hello")
    one_error(capsys, "encode", tmp_path / "not.mcap", "-o", tmp_path / "out", expect="not a ROS bag or MCAP")
    usage_error(capsys, "replay", path, "--endpoint", "tcp://127.0.0.1:1", "--depth-scale", "-5",
                expect="must be > 0, got -5")
    assert not (tmp_path / "out").exists()


def test_encode_of_a_recording_with_no_readable_frame_fails_and_writes_nothing(tmp_path, capsys):
    """0.6 exited 0 with "0 records": a script took the empty folder for success."""
    frames = kinect_frames()[:3]
    path = write_depth_bag(tmp_path / "bad.bag", "ros1", frames, corrupt=(0, 1, 2))
    one_error(capsys, "encode", path, "-o", tmp_path / "records", "--profile", "compact",
              expect=["no frame of /camera/depth/image_raw could be read: 3 messages skipped (bad_message)",
                      "nothing written"])
    assert not (tmp_path / "records").exists()


def test_encode_takes_a_recording_frame_by_frame_with_its_camera(tmp_path, capsys):
    from surfpatch.codec import load_record
    frames = kinect_frames()
    path = write_depth_bag(tmp_path / "d_mcap", "mcap", frames)
    status, lines = run(capsys, "encode", path, "-o", tmp_path / "records", "--profile", "compact")
    assert status == 0 and f"{len(frames)} records of /camera/depth/image_raw" in lines[-1]
    records = sorted((tmp_path / "records").glob("*.spc"))
    assert len(records) == len(frames)
    for record, original in zip(records, frames):
        grid = load_record(record)
        assert grid.camera == KINECT_CAMERA
        assert np.array_equal(np.nan_to_num(grid.z_mm), original)           # lossless


def test_bench_takes_a_recording_as_consecutive_frames(tmp_path, capsys):
    import json
    from surfpatch.cli import main
    frames = kinect_frames()
    path = write_depth_bag(tmp_path / "d.bag", "ros1", frames)
    assert main(["bench", str(path), "--no-peers", "--max-error", "1", "--recording-frames", "2", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["runs"]
    compact = [row for row in rows if row["codec"] == "compact" and row["setting"] == "e=1"]
    assert [row["file"] for row in compact] == [f"{path}#000000", f"{path}#000001"]
    assert all(row["max_error_mm"] <= 1 for row in compact)
    assert len([row for row in rows if row["codec"] == "compact-temporal" and row["setting"] == "e=1"]) == 2



def open3d_cloud(depth):
    o3d = pytest.importorskip("open3d")
    intrinsic = o3d.camera.PinholeCameraIntrinsic(640, 480, 525.0, 525.0, 319.5, 239.5)
    return np.asarray(o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(depth), intrinsic, depth_scale=1000.0, depth_trunc=1e9).points)


@contextlib.contextmanager
def replayed(tmp_path, bag, count, encoder_args, receiver_args):
    """An encoder and a receiver (into tmp_path/rx) with ``bag`` replayed through them at
    30 fps: (receiver, its first ``count`` frames.jsonl lines); both killed at the end."""
    port = free_port()
    encoder = DaemonProcess(["encoder", "--ingest", f"tcp://127.0.0.1:{port}", "--publish", "tcp://127.0.0.1:*",
                             "--wait-subscribers", "1", *encoder_args], tmp_path / "encoder.log")
    receiver = None
    try:
        endpoint = encoder.wait_for("ready", 60)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", endpoint, "--out", str(tmp_path / "rx"), *receiver_args],
                                 tmp_path / "rx.log")
        receiver.wait_for("ready", 60)
        encoder.wait_for("ingesting", 30)
        replay = subprocess.run([sys.executable, "-m", "surfpatch", "replay", str(bag), "--endpoint",
                                 f"tcp://127.0.0.1:{port}", "--fps", "30"], capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        yield receiver, wait_delivered(tmp_path / "rx", count)
    finally:
        encoder.kill()
        if receiver is not None:
            receiver.kill()


@pytest.mark.parametrize("kind, encoding, compressed, max_error", [
    ("ros1", "16UC1", False, "0"), ("sqlite3", "32FC1", False, "1"), ("mcap", "16UC1", True, "1")])
def test_a_replayed_recording_comes_out_as_open3ds_clouds_and_an_mcap(tmp_path, kind, encoding, compressed,
                                                                     max_error):
    from pypcd4 import PointCloud
    from rosbags.highlevel import AnyReader
    frames = kinect_frames()
    bag = write_depth_bag(bag_path(tmp_path, kind), kind, frames, encoding=encoding, compressed=compressed)
    with replayed(tmp_path, bag, len(frames), ["--max-error", max_error],
                  ["--save", "pcd", "--record", str(tmp_path / "out.mcap"), "--record-points"]) as (receiver, lines):
        assert all(line["ok"] for line in lines) and len(delivered(tmp_path / "rx")) == len(frames)
        # Latency counts from the encoder's intake, not the 2023 stamps (0.6: 3e10 ms, all in +Inf).
        assert all(0 < line["latency_ms"] < 120_000 for line in lines), [line["latency_ms"] for line in lines]
        assert receiver.stop()["records"] == len(frames)
    bound_m = float(max_error) / 1000
    for seq, depth in enumerate(frames):
        cloud = PointCloud.from_path(tmp_path / "rx" / f"replay_{seq:08d}.pcd")
        points = cloud.numpy()
        assert (cloud.metadata.width, cloud.metadata.height) == (640, 480)
        valid = depth.ravel() > 0
        assert np.array_equal(~np.isnan(points[:, 2]), valid)                 # the invalid set, exactly
        reference = open3d_cloud(depth)
        ray = np.linalg.norm(reference / reference[:, 2:], axis=1)
        assert np.all(np.linalg.norm(points[valid] - reference, axis=1) <= bound_m * ray + 1e-6)
    # The receiver's MCAP: the same frames, read by rosbags and by mcap.
    with AnyReader([tmp_path / "out.mcap"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        images = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                  if c.topic == "/replay/depth/image"]
    assert counts == {"/replay/depth/image": len(frames), "/replay/depth/camera_info": len(frames),
                      "/replay/depth/points": len(frames)}
    for index, (message, depth) in enumerate(zip(images, frames)):
        stamp = message.header.stamp                                    # the recorded stamps, kept
        assert stamp.sec * 10 ** 9 + stamp.nanosec == 1_700_000_000_000_000_000 + index * 33_333_333
        z_m = np.frombuffer(message.data.tobytes(), "<f4").reshape(480, 640)
        assert message.encoding == "32FC1" and message.header.frame_id == "camera_depth_optical_frame"
        assert np.array_equal(np.isnan(z_m), depth == 0)
        assert np.nanmax(np.abs(z_m * 1000 - depth)) <= float(max_error) + 1e-3
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(tmp_path / "out.mcap", "rb") as stream:
        infos = [message for _, channel, _, message in
                 make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
                 if channel.topic.endswith("info")]
    assert len(infos) == len(frames) and list(infos[0].k) == [525.0, 0.0, 319.5, 0.0, 525.0, 239.5, 0.0, 0.0, 1.0]


@pytest.mark.processes
def test_replay_mode_push_feeds_a_pull_ingest_and_waits_for_it_losing_nothing(tmp_path):
    """0.6's replay only bound PUB: an encoder in pull mode saw a socket type mismatch.
    Here the replay starts first and pushes far faster than one worker encodes: its
    frames wait in its queue for the encoder instead of being dropped."""
    frames = kinect_frames() * 8
    bag = write_depth_bag(tmp_path / "many.bag", "ros1", frames)
    port = free_port()
    replay = subprocess.Popen([sys.executable, "-m", "surfpatch", "replay", str(bag), "--mode", "push", "--endpoint",
                               f"tcp://127.0.0.1:{port}", "--fps", "1000", "--wait", "120"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    encoder = DaemonProcess(["encoder", "--ingest", f"tcp://127.0.0.1:{port}", "--ingest-mode", "pull", "--publish",
                             "tcp://127.0.0.1:*", "--workers", "1", "--queue", "2", "--wait-subscribers", "1"],
                            tmp_path / "encoder.log")
    receiver = None
    try:
        endpoint = encoder.wait_for("ready", 60)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", endpoint, "--out", str(tmp_path / "rx")], tmp_path / "rx.log")
        receiver.wait_for("ready", 60)
        out, err = replay.communicate(timeout=180)
        assert replay.returncode == 0, err
        lines = wait_delivered(tmp_path / "rx", len(frames))
        assert [line["seq"] for line in lines] == list(range(len(frames))) and all(line["ok"] for line in lines)
        summary = encoder.stop()
        assert summary["frames_in"] == len(frames) and not summary["drops"], summary
        assert json.loads(out.strip().splitlines()[-1])["frames_sent"] == len(frames)
        assert "publishing (push) on" in err
    finally:
        replay.kill()
        encoder.kill()
        if receiver is not None:
            receiver.kill()


def test_a_push_replay_that_no_encoder_takes_from_ends_in_one_line(tmp_path, capsys):
    frame = tmp_path / "f.png"
    Image.fromarray(kinect_frames()[0]).save(frame)
    status, lines = run(capsys, "replay", frame, "--mode", "push", "--endpoint", f"tcp://127.0.0.1:{free_port()}",
                        "--wait", "0.3")
    assert status == 2 and lines[-1].startswith("surfpatch: error: tcp://127.0.0.1:")
    assert lines[-1].endswith("no encoder took frame 0 within 0.3 s (0 sent)")


def test_the_receiver_never_records_over_a_file_and_a_restart_records_beside_it(tmp_path):
    """0.5 refused to start when --record existed: after a crash, a restart loop."""
    from surfpatch.daemon.recorder import McapRecorder
    (tmp_path / "out.mcap").write_bytes(b"keep me")
    (tmp_path / "out.1.mcap").write_bytes(b"and me")
    said = []
    recorder = McapRecorder(tmp_path / "out.mcap", report=said.append)
    recorder.close()
    assert recorder.path == tmp_path / "out.2.mcap" and said == [
        f"--record {tmp_path / 'out.mcap'} exists already: recording into out.2.mcap beside it"]
    assert (tmp_path / "out.mcap").read_bytes() == b"keep me" and (tmp_path / "out.1.mcap").read_bytes() == b"and me"
    from mcap.reader import make_reader
    with open(recorder.path, "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_realtime_replay_keeps_the_recorded_spacing_and_stamps():
    import time

    import zmq

    from surfpatch.daemon.replay import open_publisher, publish_stream
    from surfpatch.daemon.wire import unpack
    context = zmq.Context()
    publisher = open_publisher(context, "tcp://127.0.0.1:*")
    subscriber = context.socket(zmq.SUB)
    subscriber.setsockopt(zmq.SUBSCRIBE, b"")
    subscriber.connect(publisher.getsockopt(zmq.LAST_ENDPOINT).decode())
    stamps = [5_000_000_000 + k * 150_000_000 for k in range(3)]          # 150 ms apart
    frames = [(np.full((4, 4), 1000, np.uint16), {"capture_ns": stamp}) for stamp in stamps]
    started = time.monotonic()
    summary = publish_stream(publisher, frames, fps=1000.0, realtime=True, progress=False)
    elapsed_s = time.monotonic() - started
    received = [unpack(subscriber.recv_multipart()) for _ in range(3)]
    subscriber.close()
    context.destroy(linger=0)
    assert summary["frames_sent"] == 3 and 0.29 <= elapsed_s < 1.0          # 2 x 150 ms, not 2 ms at --fps 1000
    assert [message.capture_ns for message in received] == stamps


def test_the_record_encoding_16uc1_writes_millimetres(tmp_path):
    from rosbags.highlevel import AnyReader

    from surfpatch.codec import Grid
    from surfpatch.daemon.recorder import McapRecorder
    depth = kinect_frames()[0]
    recorder = McapRecorder(tmp_path / "mm.mcap", encoding="16UC1")
    recorder.write("cam-0", 0, 1_000, Grid.of_depth(depth, 1.0, 1.0, camera=KINECT_CAMERA))
    recorder.close()
    with AnyReader([tmp_path / "mm.mcap"]) as reader:
        (connection, _, raw), = [m for m in reader.messages() if m[0].msgtype == "sensor_msgs/msg/Image"]
        message = reader.deserialize(raw, connection.msgtype)
    assert connection.topic == "/cam_0/depth/image" and message.encoding == "16UC1"
    assert np.array_equal(np.frombuffer(message.data.tobytes(), "<u2").reshape(480, 640), depth)


CUT_RECORDINGS = ["ros1", "ros1-bz2", "ros1-lz4", "sqlite3", "mcap", "mcap-file"]


def cut_recording(tmp_path, variant, frames, keep=0.6):
    """A recording of ``frames`` cut to ``keep`` of its bytes, as a full disk or a
    killed recorder leaves it; (what to open, the storage file cut)."""
    kind, _, detail = variant.partition("-")
    path = write_depth_bag(bag_path(tmp_path, kind), kind, frames, chunks=detail if kind == "ros1" else None)
    storage = path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    data = storage.read_bytes()
    storage.write_bytes(data[:int(len(data) * keep)])
    return (storage if detail == "file" else path), storage


@pytest.mark.parametrize("variant", CUT_RECORDINGS)
def test_a_recording_cut_short_gives_its_complete_messages(tmp_path, variant, capsys):
    """0.6 refused them whole ("File end magic is invalid", "Bag index looks damaged")."""
    frames = kinect_frames() * 2
    path, _ = cut_recording(tmp_path, variant, frames)
    with DepthRecording(path) as recording:
        read = list(recording.frames())
        assert recording.damage and recording.messages_read >= len(read)
    # A prefix of what was recorded, every frame whole and with its camera.
    assert 0 < len(read) < len(frames)
    for index, frame in enumerate(read):
        assert frame.capture_ns == 1_700_000_000_000_000_000 + index * 33_333_333
        assert np.array_equal(frame.depth_mm, frames[index]) and frame.camera == KINECT_CAMERA
    status, lines = run(capsys, "encode", path, "-o", tmp_path / "records", "--profile", "compact")
    assert status == 0 and len(list((tmp_path / "records").glob("*.spc"))) == len(read)
    assert lines[0] == f"surfpatch: warning: {path} is damaged ({recording.damage}): read the " \
                       f"{recording.messages_read} complete messages it holds"


@pytest.mark.parametrize("kind", ["sqlite3", "mcap"])
def test_a_ros2_bag_folder_a_killed_recorder_left_without_metadata_reads_whole(tmp_path, kind):
    """``ros2 bag record`` writes metadata.yaml on a clean stop only."""
    frames = kinect_frames()
    folder = write_depth_bag(bag_path(tmp_path, kind), kind, frames)
    (folder / "metadata.yaml").unlink()
    with DepthRecording(folder) as recording:
        read = list(recording.frames())
        assert recording.damage and recording.topic == "/camera/depth/image_raw"
    assert [np.array_equal(frame.depth_mm, original) for frame, original in zip(read, frames)] == [True] * len(frames)


def test_lengths_in_a_damaged_bag_are_checked_against_the_file_before_anything_is_read(tmp_path):
    import tracemalloc
    hostile = tmp_path / "hostile.bag"
    # A record header that says 4 GB, then a chunk whose data says 4 GB: 40 bytes of file.
    hostile.write_bytes(b"#ROSBAG V2.0\n" + (0xFFFFFFF0).to_bytes(4, "little") + b"\0" * 8
                        + (8).to_bytes(4, "little") + (4).to_bytes(4, "little") + b"op=\x05"
                        + (0xFFFFFFF0).to_bytes(4, "little"))
    with pytest.raises(BagError, match="hostile.bag: not a ROS bag or MCAP recording"):
        DepthRecording(hostile).__enter__()
    # (rosbags' own reader asks for the 4 GB, which the OS lends untouched and takes back;
    # the salvage asks for nothing a length says.)
    from surfpatch.salvage import salvage
    tracemalloc.start()
    assert salvage(hostile, "its index is damaged") is None
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 64 << 20


@pytest.mark.processes
def test_a_killed_receiver_s_record_gives_every_frame_it_reconstructed(tmp_path):
    """The recorder flushes each finished chunk (a 640 x 480 image fills one): after a
    SIGKILL, with no summary written, a reader recovers every frame the receiver logged."""
    frames = kinect_frames()
    bag = write_depth_bag(tmp_path / "in.bag", "ros1", frames)
    with replayed(tmp_path, bag, len(frames), [], ["--record", str(tmp_path / "killed.mcap")]) as (receiver, lines):
        receiver.kill()                                     # SIGKILL: no summary, no goodbye
    with DepthRecording(tmp_path / "killed.mcap") as recording:
        read = list(recording.frames())
        assert recording.damage                             # no footer: read without its index
    assert len(read) == len(lines) == len(frames)
    for frame, original in zip(read, frames):              # the encoder's default bound: 1 mm
        depth = np.asarray(frame.depth_mm, np.float64)
        assert np.array_equal(np.isnan(depth) | (depth == 0), original == 0)
        assert np.nanmax(np.abs(depth - original)[original > 0]) <= 1.0 + 1e-3


@pytest.mark.parametrize("kind", ["sqlite3", "mcap"])
def test_a_recording_damaged_in_its_middle_gives_the_frames_before_and_counts_the_rest(tmp_path, kind):
    """0.6: sqlite's CorruptError, rosbags' ReaderError (a torn MCAP chunk) came out of
    the reader mid-recording: an internal error in 1 % of damaged bags."""
    frames = kinect_frames()
    folder = write_depth_bag(bag_path(tmp_path, kind), kind, frames * 4)
    storage = next(p for p in folder.iterdir() if p.suffix in (".db3", ".mcap"))
    data = bytearray(storage.read_bytes())
    middle = len(data) // 2
    if kind == "sqlite3":
        data[middle:middle + 4096] = bytes(range(256)) * 16      # a damaged database page
    else:                                                         # the CRC of a chunk in the middle
        chunks, offset = [], 8                                    # after the magic: opcode, u64 length, body
        while offset < len(data) and data[offset] != 0x0F:        # (0x0F: the footer)
            length = int.from_bytes(data[offset + 1:offset + 9], "little")
            if data[offset] == 0x06:
                chunks.append(offset)
            offset += 9 + length
        crc_at = chunks[len(chunks) // 2] + 9 + 24                 # start, end, uncompressed size, then crc
        data[crc_at:crc_at + 4] = bytes(4 * [0x5A])
    storage.write_bytes(bytes(data))
    with DepthRecording(folder) as recording:
        read = list(recording.frames())
        skipped = dict(recording.skipped.reasons)
    assert 0 < len(read) < len(frames) * 4
    # Once for each topic read up to the damage: the images, and the CameraInfo beside them.
    assert set(skipped) <= {"unreadable_rest", "bad_message"} and 1 <= skipped.get("unreadable_rest", 0) <= 2
    stamps = [frame.capture_ns for frame in read]
    assert stamps == sorted(stamps) and stamps[0] == 1_700_000_000_000_000_000
