"""Paths and data the tests share.  Tests that read ../shared/data skip cleanly without it."""

import json
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "examples"
GOLDEN = Path(__file__).resolve().parent / "golden"
SHARED_DATA = REPO.parent / "shared" / "data"


def shared(relative):
    """Path of a file in ../shared/data, or skip the test when it is absent."""
    path = SHARED_DATA / relative
    if not path.is_file():
        pytest.skip(f"shared data not available: {relative}")
    return path


def golden_grid():
    """The small deterministic grid the golden records encode: a smooth relief in mm
    with an interior hole, a clipped row end and an empty row."""
    rows, cols = 6, 13
    y, x = np.mgrid[0:rows, 0:cols].astype(float)
    z = 500.0 + 12.5 * np.sin(x / 3.0) + 3.25 * np.cos(y / 2.0) + 0.125 * x * y
    z[1, 4:6] = np.nan        # a hole inside the span: filled linearly
    z[2, :3] = np.nan         # span starts at column 4 (1-based)
    z[3, 10:] = np.nan        # span ends at column 10
    z[4, :] = np.nan          # an empty row: "0 0"
    return z


def tear_down(daemons, sockets, context):
    """The teardown of a test that starts daemons: kill the ones still running (None:
    never started), close the sockets, end the ZeroMQ context."""
    for daemon in daemons:
        if daemon is not None:
            daemon.kill()
    for sock in sockets:
        sock.close(linger=0)
    context.destroy(linger=0)                # whatever is still open: never a wait


def synthetic_frame(seq, shape=(48, 64)):
    """A uint16 depth frame in mm with a hole and a depth edge, different per seq."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    z = 1200 + 80 * np.sin(cols / 9.0 + seq / 5.0) + 3 * rows
    z[10:20, 30:40] = 700                   # an object in front
    z[25:28, 5:15] = 0                      # no return
    return np.rint(z).astype(np.uint16)


def frame_parts(seq, sensor="cam0", **fields):
    """The wire message of :func:`synthetic_frame` ``seq`` from ``sensor``."""
    from surfpatch.daemon.wire import pack_frame
    return pack_frame(synthetic_frame(seq), sensor=sensor, seq=seq, capture_ns=time.time_ns(),
                      pitch_mm=(1.5, 1.5), **fields)


def delivered(out):
    """The lines of a receiver's frames.jsonl in ``out`` (none yet: [])."""
    path = out / "frames.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_delivered(out, count, timeout_s=60):
    """The first ``count`` or more lines of ``out``/frames.jsonl, waiting for them as
    long as they keep coming: it fails when ``timeout_s`` pass with no new line (a
    loaded machine delivers slower, not less), or after ten times that in all."""
    started = last_progress = time.monotonic()
    seen = 0
    while time.monotonic() - last_progress < timeout_s and time.monotonic() - started < 10 * timeout_s:
        lines = delivered(out)
        if len(lines) >= count:
            return lines
        if len(lines) > seen:
            seen, last_progress = len(lines), time.monotonic()
        time.sleep(0.05)
    raise AssertionError(f"{len(delivered(out))} of {count} records delivered; none for {timeout_s} s "
                         f"({time.monotonic() - started:.0f} s in all)")


def in_process_receiver(out, **changes):
    """A receiver daemon built in this process, without sockets, writing into ``out``
    with its sinks open: give it records with ``handle(parts)``."""
    from surfpatch.daemon import config as cfg
    from surfpatch.daemon.receiver import Receiver
    settings = cfg.resolve(cfg.RECEIVER_SETTINGS, {"connect": ["tcp://127.0.0.1:1"], "out": str(out), **changes},
                           environ={})
    Path(out).mkdir(exist_ok=True)
    receiver = Receiver(settings, emit=lambda event: None)
    receiver.jsonl = open(Path(out) / "frames.jsonl", "a", buffering=1)
    receiver.publisher = None
    receiver.open_outputs()                      # its sinks, as the running daemon opens them
    return receiver


def free_port():
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    import socket
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_metric(port, sample, value, timeout_s=60):
    """Wait until a daemon's /metrics on ``port`` says ``sample value`` (the sample as
    Prometheus writes it, labels included): a count reached, not a sleep guessed."""
    import urllib.request
    line = f"{sample} {float(value)}"
    deadline = time.monotonic() + timeout_s
    text = ""
    while time.monotonic() < deadline:
        try:
            text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
        except OSError:
            text = ""                            # not serving yet
        if line in text.splitlines():
            return text
        time.sleep(0.05)
    found = [t for t in text.splitlines() if t.startswith(sample.split("{")[0])]
    raise AssertionError(f"no {line!r} after {timeout_s} s: {found}")


def wait_for_log(path, text, timeout_s=60, after=0):
    """The offset just past the first ``text`` in the log file ``path`` at or beyond
    offset ``after``, waiting for it: a daemon's step seen done, not slept on."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = Path(path).read_text(errors="replace").find(text, after)
        if found >= 0:
            return found + len(text)
        time.sleep(0.05)
    raise AssertionError(f"{path}: no {text!r} after {timeout_s} s")


def run(capsys, *args):
    """(exit status, stderr lines) of ``surfpatch ARGS`` run in this process."""
    from surfpatch.cli import main
    status = main([str(a) for a in args])
    return status, capsys.readouterr().err.strip().splitlines()


def one_error(capsys, *args, expect):
    """``surfpatch ARGS`` fails with exit status 2 and one line holding ``expect``; the line."""
    status, lines = run(capsys, *args)
    assert status == 2, lines
    assert len(lines) == 1 and lines[0].startswith("surfpatch: error: "), lines
    for fragment in ([expect] if isinstance(expect, str) else expect):
        assert fragment in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------ recordings

def kinect_depth_frames():
    """The Kinect sweep from ../shared/data when it is there (uint16 mm), else the
    bundled frame and two shifted copies of it (a user's clone)."""
    from PIL import Image
    sweep = sorted((SHARED_DATA / "kinect_pcl").glob("capture000*_depth_mm.png"))
    if sweep:
        return [np.asarray(Image.open(path)) for path in sweep[:5]]
    frame = np.asarray(Image.open(EXAMPLES / "kinect_capture0001_depth_mm.png"))
    return [frame, np.roll(frame, 3, axis=1), np.roll(frame, -2, axis=0)]


#: The PCL / TUM Kinect intrinsics of the Kinect frames.
KINECT_INTRINSICS = dict(fx=525.0, fy=525.0, cx=319.5, cy=239.5)


def write_depth_bag(path, kind, frames, topic="/camera/depth/image_raw", encoding="16UC1", compressed=False,
                    camera_size=None, start_ns=1_700_000_000_000_000_000, period_ns=33_333_333, corrupt=(),
                    info_topic=None, lens=("plumb_bob", (0.0,) * 5), depth_units=None, chunks=None, transforms=()):
    """A recording of depth ``frames`` (uint16 mm arrays) with rosbags: ``kind`` is
    ``ros1`` (a .bag), ``sqlite3`` or ``mcap`` (ROS 2 bag folders), with a CameraInfo
    beside the image topic.  ``encoding`` 32FC1 writes metres; ``compressed`` a
    compressedDepth topic (``<topic>/compressedDepth``), PNG (True) or ``"rvl"``; ``corrupt`` the indices
    of frames written as garbage bytes; ``info_topic`` the CameraInfo topic (default:
    beside the image topic); ``lens`` its (distortion_model, coefficients);
    ``depth_units`` a RealSense Depth Units option (metres a unit) for the topic's
    ``/device_0/sensor_0``; ``chunks`` a ROS 1 bag's chunk compression (``bz2``,
    ``lz4``; default stored plain, as ``rosbag record`` does); ``transforms`` (stamp ns,
    parent, child, 4 x 4 pose in mm, static) on /tf and /tf_static."""
    import io
    import struct

    from PIL import Image as PILImage
    from rosbags.typesys import Stores, get_typestore
    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    types = store.types
    Time, Header = types["builtin_interfaces/msg/Time"], types["std_msgs/msg/Header"]

    def header(stamp_ns):
        fields = dict(stamp=Time(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9), frame_id="camera_depth_optical_frame")
        return Header(seq=0, **fields) if ros1 else Header(**fields)

    def image(depth, stamp_ns):
        if compressed:
            params = (0.0, 0.0)
            if encoding == "32FC1":
                # compressed_depth_image_transport's inverse depth: q = A / z + B, 0 = invalid
                # (depth_quantization 100, depth_max 10 m).
                params = (100.0 * 101.0, 1.0 - 100.0 * 101.0 / 10.0)
                depth = np.where(depth == 0, 0, np.rint(params[0] / np.maximum(depth, 1) * 1000 + params[1]))
                depth = depth.astype(np.uint16)
            if compressed == "rvl":
                from surfpatch.rvl import rvl_encode
                body = struct.pack("<II", depth.shape[1], depth.shape[0]) + rvl_encode(depth.ravel()).tobytes()
            else:
                png = io.BytesIO()
                PILImage.fromarray(depth).save(png, format="PNG")
                body = png.getvalue()
            data = struct.pack("<iff", 0, *params) + body
            return "sensor_msgs/msg/CompressedImage", types["sensor_msgs/msg/CompressedImage"](
                header=header(stamp_ns), format=f"{encoding}; compressedDepth {'rvl' if compressed == 'rvl' else 'png'}",
                data=np.frombuffer(data, np.uint8))
        if encoding == "32FC1":
            pixels = np.where(depth == 0, np.nan, depth / 1000.0).astype("<f4")
        else:
            pixels = depth.astype("<u2")
        rows, cols = depth.shape
        return "sensor_msgs/msg/Image", types["sensor_msgs/msg/Image"](
            header=header(stamp_ns), height=rows, width=cols, encoding=encoding, is_bigendian=0,
            step=cols * pixels.itemsize, data=np.frombuffer(pixels.tobytes(), np.uint8))

    def camera_info(stamp_ns, rows, cols):
        k = np.array([KINECT_INTRINSICS["fx"], 0, KINECT_INTRINSICS["cx"], 0, KINECT_INTRINSICS["fy"],
                      KINECT_INTRINSICS["cy"], 0, 0, 1], np.float64)
        p = np.array([k[0], 0, k[2], 0, 0, k[4], k[5], 0, 0, 0, 1, 0], np.float64)
        roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        d = np.array(lens[1], np.float64)
        matrices = dict(D=d, K=k, R=np.eye(3).ravel(), P=p) if ros1 else dict(d=d, k=k, r=np.eye(3).ravel(), p=p)
        return types["sensor_msgs/msg/CameraInfo"](header=header(stamp_ns), height=rows, width=cols,
                                                   distortion_model=lens[0], binning_x=0, binning_y=0, roi=roi,
                                                   **matrices)

    if ros1:
        from rosbags.rosbag1 import Writer
        writer, serialize = Writer(path), store.serialize_ros1
        if chunks:
            writer.set_compression(Writer.CompressionFormat[chunks.upper()])
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), store.serialize_cdr
    image_topic = f"{topic}/compressedDepth" if compressed else topic
    with writer:
        rows, cols = camera_size or frames[0].shape
        msgtype = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        images = writer.add_connection(image_topic, msgtype, typestore=store)
        infos = writer.add_connection(info_topic or topic.rsplit("/", 1)[0] + "/camera_info",
                                      "sensor_msgs/msg/CameraInfo", typestore=store)
        _write_transforms(writer, store, serialize, transforms, header)
        if depth_units is not None:          # as the RealSense SDK records its options, once at the start
            units = writer.add_connection("/device_0/sensor_0/option/Depth Units/value", "std_msgs/msg/Float32",
                                          typestore=store)
            writer.write(units, start_ns, serialize(types["std_msgs/msg/Float32"](data=depth_units),
                                                    "std_msgs/msg/Float32"))
        for index, depth in enumerate(frames):
            stamp_ns = start_ns + index * period_ns
            writer.write(infos, stamp_ns, serialize(camera_info(stamp_ns, rows, cols), "sensor_msgs/msg/CameraInfo"))
            msgtype, message = image(depth, stamp_ns)
            data = b"\x07" * 40 if index in corrupt else serialize(message, msgtype)
            writer.write(images, stamp_ns, data)
    return path


def quaternion_xyzw(rotation):
    """The unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2 * np.sqrt(1 + trace)
        return ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    i = int(np.argmax(np.diag(m)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2 * np.sqrt(1 + m[i, i] - m[j, j] - m[k, k])
    q = np.empty(4)
    q[i], q[j], q[k], q[3] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s, (m[k, j] - m[j, k]) / s
    return tuple(q)


def _write_transforms(writer, store, serialize, transforms, header):
    if not transforms:
        return
    if "tf2_msgs/msg/TFMessage" not in store.types:          # ROS 1's store leaves tf2_msgs out
        from rosbags.typesys import get_types_from_msg
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    types = store.types
    topics = {}
    for stamp_ns, parent, child, pose_mm, static in transforms:
        topic = "/tf_static" if static else "/tf"
        if topic not in topics:
            topics[topic] = writer.add_connection(topic, "tf2_msgs/msg/TFMessage", typestore=store)
        x, y, z, w = quaternion_xyzw(np.asarray(pose_mm)[:3, :3])
        move = types["geometry_msgs/msg/Vector3"](*(np.asarray(pose_mm)[:3, 3] / 1000.0))
        transform = types["geometry_msgs/msg/Transform"](move, types["geometry_msgs/msg/Quaternion"](x, y, z, w))
        stamped_header = header(stamp_ns)
        stamped_header.frame_id = parent
        stamped = types["geometry_msgs/msg/TransformStamped"](stamped_header, child, transform)
        writer.write(topics[topic], stamp_ns, serialize(types["tf2_msgs/msg/TFMessage"]([stamped]),
                                                        "tf2_msgs/msg/TFMessage"))


def usage_error(capsys, *args, expect):
    """``surfpatch ARGS`` is refused by its argument parser: exit status 2, usage, and
    one error line holding ``expect``."""
    from surfpatch.cli import main
    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in args])
    lines = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and "error:" in lines[-1] and expect in lines[-1], lines
