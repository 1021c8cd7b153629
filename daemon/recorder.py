"""The receiver's ``--record OUT.mcap``: reconstructed frames as ROS 2 messages.

Per sensor ``S`` (``-`` becomes ``_``, as ROS names need), three topics:

==========================  ===========================  ==============================
topic                       type                         what
==========================  ===========================  ==============================
``/S/depth/image``          ``sensor_msgs/msg/Image``    ``32FC1`` metres, NaN invalid
                                                         (or ``16UC1`` mm, 0 invalid)
``/S/depth/camera_info``    ``sensor_msgs/msg/CameraInfo``  the frame's camera (pinhole
                                                         frames only)
``/S/depth/points``         ``sensor_msgs/msg/PointCloud2``  with ``points``: the organised
                                                         cloud, x y z float32 metres
==========================  ===========================  ==============================

Messages are serialised to CDR by ``rosbags`` and written by ``mcap``'s writer with
their ``ros2msg`` schemas, so Foxglove, ``ros2 bag`` (rosbag2's MCAP plugin),
``rosbags`` and ``mcap`` read the file.  Each message's log time and header stamp are
the frame's capture time.  Chunks are written as they fill (1 MiB, zstd; a 640 x 480
image fills one) and flushed to the file at once; :meth:`McapRecorder.close` writes the
summary.  A file cut short by a kill has no summary, but holds every finished chunk,
which ``surfpatch encode`` and ``replay`` (:mod:`surfpatch.salvage`) and the mcap
library's stream reader recover.
"""

from collections.abc import Callable
from os import PathLike
from pathlib import Path

import numpy as np

from surfpatch.codec import Grid

__all__ = ["McapRecorder", "RECORD_ENCODINGS", "MAX_STAMP_NS"]

RECORD_ENCODINGS = ("32FC1", "16UC1")
_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "sensor_msgs/msg/PointCloud2")


#: The latest capture time a ROS 2 header stamp holds (builtin_interfaces/Time: int32
#: seconds): 2038-01-19T03:14:07.999999999Z.  The receiver refuses a later one before it
#: decodes, when it records.
MAX_STAMP_NS = (2 ** 31 - 1) * 10 ** 9 + 999_999_999


class McapRecorder:
    """An MCAP file of reconstructed frames (see the module docstring)."""

    def __init__(self, path: "str | PathLike[str]", encoding: str = "32FC1", points: bool = False,
                 report: "Callable[[str], object] | None" = None) -> None:
        from mcap.writer import CompressionType, Writer
        from rosbags.typesys import Stores, get_typestore
        if encoding not in RECORD_ENCODINGS:
            raise ValueError(f"record encoding {encoding!r}: choose {', '.join(RECORD_ENCODINGS)}")
        self.path, self.encoding, self.points = _fresh(Path(path), report), encoding, points
        self.store = get_typestore(Stores.ROS2_HUMBLE)
        self._file = open(self.path, "xb")                 # never over a file that is there
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="surfpatch")
        self._schemas = {name: self._writer.register_schema(
            name, "ros2msg", self.store.generate_msgdef(name, ros_version=2)[0].encode()) for name in _TYPES}
        self._channels: "dict[str, int]" = {}
        self.frames = 0

    def _channel(self, topic, msgtype):
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(topic, "cdr", self._schemas[msgtype])
        return self._channels[topic]

    def _write(self, topic, msgtype, message, stamp_ns, seq):
        # MCAP's sequence is u32: the low 32 bits of the record's seq (a gap still shows).
        self._writer.add_message(self._channel(topic, msgtype), log_time=stamp_ns, publish_time=stamp_ns,
                                 data=bytes(self.store.serialize_cdr(message, msgtype)), sequence=seq & 0xFFFFFFFF)

    def write(self, sensor: str, seq: int, capture_ns: int, grid: Grid) -> None:
        """Record one reconstructed frame (a :class:`~surfpatch.codec.Grid`)."""
        types = self.store.types
        prefix = "/" + sensor.replace("-", "_") + "/depth"
        camera = grid.camera
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=capture_ns // 10 ** 9, nanosec=capture_ns % 10 ** 9),
            frame_id=camera.frame_id if camera is not None and camera.frame_id else sensor)
        rows, cols = grid.shape
        if self.encoding == "32FC1":
            pixels = (grid.z_mm / 1000.0).astype("<f4")
        else:
            pixels = np.where(grid.valid, np.clip(np.rint(grid.z_mm), 1, 65535), 0).astype("<u2")
        image = types["sensor_msgs/msg/Image"](header=header, height=rows, width=cols, encoding=self.encoding,
                                               is_bigendian=0, step=cols * pixels.itemsize,
                                               data=np.frombuffer(pixels.tobytes(), np.uint8))
        self._write(prefix + "/image", "sensor_msgs/msg/Image", image, capture_ns, seq)
        if camera is not None:
            self._write(prefix + "/camera_info", "sensor_msgs/msg/CameraInfo", _camera_info(types, header, camera),
                        capture_ns, seq)
        if self.points:
            self._write(prefix + "/points", "sensor_msgs/msg/PointCloud2",
                        _point_cloud(types, header, grid.organised_points_m()), capture_ns, seq)
        self.frames += 1
        # The chunks the writer has finished reach the file now, not when the buffer
        # fills: after a kill every one of them is there for a reader to recover.
        self._file.flush()

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


def _fresh(path, report):
    """``path``, or when a file is there (a receiver restarted after a crash: refusing
    it would be a restart loop) the first free ``<stem>.N<suffix>``, with ``report``
    told which.  Nothing is ever written over."""
    if not path.exists():
        return path
    for number in range(1, 100000):
        candidate = path.with_name(f"{path.stem}.{number}{path.suffix}")
        if not candidate.exists():
            if report is not None:
                report(f"--record {path} exists already: recording into {candidate.name} beside it")
            return candidate
    raise FileExistsError(f"{path} and 99,999 numbered files beside it exist")


def _camera_info(types, header, camera):
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], np.float64)
    roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return types["sensor_msgs/msg/CameraInfo"](
        header=header, height=camera.height, width=camera.width, distortion_model=camera.distortion_model,
        d=np.array(camera.distortion or (0.0,) * 5, np.float64), k=k, r=np.eye(3).ravel(),
        p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], np.float64), binning_x=0, binning_y=0, roi=roi)


def _point_cloud(types, header, points_m):
    rows, cols = points_m.shape[:2]
    field = types["sensor_msgs/msg/PointField"]
    fields = [field(name=name, offset=4 * index, datatype=7, count=1) for index, name in enumerate("xyz")]  # FLOAT32
    data = np.ascontiguousarray(points_m, dtype="<f4")
    return types["sensor_msgs/msg/PointCloud2"](
        header=header, height=rows, width=cols, fields=fields, is_bigendian=False, point_step=12, row_step=12 * cols,
        data=np.frombuffer(data.tobytes(), np.uint8), is_dense=bool(np.isfinite(data).all()))
