"""The RealSense SDK as a source: recordings the SDK itself writes here (its software
device and recorder, fed the real Kinect frames), played back through the SDK's own
playback device, read by surfpatch's recording reader too, and published by
``surfpatch camera realsense`` into a real encoder and receiver."""

import json
import subprocess
import sys

import numpy as np
import pytest

from support import free_port, kinect_depth_frames, wait_delivered
from surfpatch.base import SurfpatchError
from surfpatch.bags import DepthRecording
from surfpatch.sources import SourceOptions, open_source

rs = pytest.importorskip("pyrealsense2")

KINECT = dict(fx=525.0, fy=525.0, ppx=319.5, ppy=239.5)


def write_realsense_recording(path, frames, units_m=0.001, model="brown_conrady", coefficients=(0.0,) * 5):
    """A recording of uint16 depth ``frames`` (in ``units_m`` metres a unit) made by the
    RealSense SDK: a software device with one z16 stream, recorded by ``rs.recorder``
    (SDK 2.56 on writes a ROS 2 ``.db3``)."""
    rows, cols = frames[0].shape
    device = rs.software_device()
    sensor = device.add_sensor("Depth")
    intrinsics = rs.intrinsics()
    intrinsics.width, intrinsics.height = cols, rows
    intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy = KINECT.values()
    intrinsics.model = getattr(rs.distortion, model)
    intrinsics.coeffs = list(coefficients) + [0.0] * (5 - len(coefficients))
    stream = rs.video_stream()
    stream.type, stream.fmt = rs.stream.depth, rs.format.z16
    stream.index, stream.uid, stream.fps, stream.bpp = 0, 0, 30, 2
    stream.width, stream.height, stream.intrinsics = cols, rows, intrinsics
    profile = sensor.add_video_stream(stream)
    sensor.add_read_only_option(rs.option.depth_units, units_m)
    recorder = rs.recorder(str(path), device)
    queue = rs.frame_queue(len(frames) + 1)
    sensor.open(profile)
    sensor.start(queue)
    for index, depth in enumerate(frames):
        frame = rs.software_video_frame()
        frame.pixels = np.ascontiguousarray(depth, dtype=np.uint16)
        frame.bpp, frame.stride, frame.frame_number = 2, 2 * cols, index
        frame.timestamp, frame.domain = 1000.0 * index / 30, rs.timestamp_domain.hardware_clock
        frame.profile, frame.depth_units = profile.as_video_stream_profile(), units_m
        sensor.on_video_frame(frame)
        queue.wait_for_frame(5000)                    # recorded before the next is made
    sensor.stop()
    sensor.close()
    del recorder                                      # the file is finished when the recorder goes
    return path


@pytest.mark.parametrize("units_m, scale", [(0.001, 1000.0), (0.0001, 10000.0)], ids=["D435", "D405"])
def test_the_sdk_s_playback_and_the_recording_reader_give_the_same_frames(tmp_path, units_m, scale):
    frames_mm = kinect_depth_frames()[:3]
    counts = [np.rint(frame * (0.001 / units_m)).astype(np.uint16) for frame in frames_mm]
    path = write_realsense_recording(tmp_path / "d4xx.db3", counts, units_m)
    with open_source([f"realsense:{path}"], SourceOptions()) as camera:
        assert camera.describe() == f"RealSense playing {path}: depth 640x480 at 30 fps, {units_m * 1000:g} mm a unit"
        played = [frame.wire() for frame in camera.frames()]
    with DepthRecording(path) as recording:                          # no SDK: its compressedDepth PNG
        read = list(recording.frames())
        assert recording.depth_units_topic == "/device_0/sensor_0/option/Depth_Units/value"
    assert len(played) == len(read) == 3
    for (depth, fields), frame, original in zip(played, read, frames_mm):
        camera = fields["camera"]
        assert (camera.fx, camera.fy, camera.cx, camera.cy, camera.distortion) == (525.0, 525.0, 319.5, 239.5, ())
        assert camera.depth_scale == frame.camera.depth_scale == scale
        assert np.array_equal(np.nan_to_num(depth), np.nan_to_num(frame.depth_mm))
        assert np.array_equal(np.nan_to_num(depth), original)       # whole mm, in either unit
        assert depth.dtype == (np.uint16 if scale == 1000.0 else np.float32)


def test_the_sdk_s_lens_models_map_onto_surfpatch_s_and_others_are_one_line(tmp_path):
    frames = kinect_depth_frames()[:1]
    fisheye = (-0.0111, 0.0512, -0.0484, 0.0095)
    path = write_realsense_recording(tmp_path / "t265.db3", frames, model="kannala_brandt4", coefficients=fisheye)
    with open_source([f"realsense:{path}"], SourceOptions()) as camera:
        (_, fields), = [frame.wire() for frame in camera.frames()]
    assert fields["camera"].distortion_model == "equidistant"
    assert np.allclose(fields["camera"].distortion, fisheye, rtol=1e-6)      # the SDK keeps float32
    path = write_realsense_recording(tmp_path / "odd.db3", frames, model="ftheta", coefficients=(0.5,))
    with pytest.raises(SurfpatchError, match="the RealSense stream's distortion is ftheta .*: surfpatch carries none, "
                                             "brown_conrady"):
        open_source([f"realsense:{path}"], SourceOptions()).__enter__()
    with pytest.raises(SurfpatchError, match="no such RealSense recording"):
        open_source([f"realsense:{tmp_path / 'none.db3'}"], SourceOptions()).__enter__()


@pytest.mark.processes
def test_camera_realsense_pushes_every_frame_into_an_encoder_and_receiver(tmp_path):
    from surfpatch.daemon.process import DaemonProcess
    frames_mm = kinect_depth_frames()[:3] * 4
    path = write_realsense_recording(tmp_path / "d405.db3", [frame * 10 for frame in frames_mm], 0.0001)
    port = free_port()
    camera = subprocess.Popen([sys.executable, "-m", "surfpatch", "camera", "realsense", "--file", str(path),
                               "--endpoint", f"tcp://127.0.0.1:{port}", "--mode", "push", "--wait", "120"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    encoder = DaemonProcess(["encoder", "--ingest", f"tcp://127.0.0.1:{port}", "--ingest-mode", "pull", "--publish",
                             "tcp://127.0.0.1:*", "--profile", "compact", "--wait-subscribers", "1"],
                            tmp_path / "encoder.log")
    receiver = None
    try:
        endpoint = encoder.wait_for("ready", 60)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", endpoint, "--out", str(tmp_path / "rx"), "--save", "pcd"],
                                 tmp_path / "rx.log")
        receiver.wait_for("ready", 60)
        out, err = camera.communicate(timeout=180)
        assert camera.returncode == 0, err
        assert json.loads(out.strip().splitlines()[-1])["frames_sent"] == len(frames_mm)
        lines = wait_delivered(tmp_path / "rx", len(frames_mm))
        assert [line["seq"] for line in lines] == list(range(len(frames_mm))) and all(line["ok"] for line in lines)
        assert not encoder.stop()["drops"]
    finally:
        camera.kill()
        encoder.kill()
        if receiver is not None:
            receiver.kill()
    # The cloud is the camera's back-projection of the frame, in metres, at 0.1 mm units.
    from pypcd4 import PointCloud
    points = PointCloud.from_path(tmp_path / "rx" / "realsense_00000000.pcd").numpy()
    depth = frames_mm[0].ravel()
    valid = depth > 0
    assert np.array_equal(~np.isnan(points[:, 2]), valid)
    assert np.abs(points[valid, 2] - depth[valid] / 1000.0).max() < 1e-6
