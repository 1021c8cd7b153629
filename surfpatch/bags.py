"""Depth frames out of recordings: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP), ``.mcap``
files, bare ``.db3`` files and RealSense recordings (``.bag``, ROS 1; ``.db3``, what SDK
2.56 and later write), read with ``rosbags`` (pure Python, no ROS install).

::

    with DepthRecording("scan.mcap", topic="/camera/depth/image_raw") as recording:
        recording.camera_topic, recording.skipped        # the CameraInfo topic used, bad messages
        for frame in recording.frames():                  # BagFrame(depth, camera, capture_ns)
            ...

Depth messages are ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``:

===============================  ===============================================
encoding                          depth
===============================  ===============================================
``16UC1``, ``mono16``             integers in the source's units (``depth_scale``
                                  per metre; default 1000: mm); 0 = invalid
``32FC1``                         metres, float; NaN, inf and 0 = invalid
``compressedDepth`` PNG or RVL    image_transport's ``compressed_depth_image_transport``:
                                  a 12-byte header (format, two depth parameters),
                                  then a 16-bit PNG, or RVL (width, height as u32,
                                  then Wilson's run-length and variable-length
                                  nibble code), of the depth (``16UC1``) or of its
                                  quantised inverse (``32FC1``: z = a / (q - b))
===============================  ===============================================

The frame's camera comes from the ``sensor_msgs/CameraInfo`` beside the image topic
(``<namespace>/camera_info``; a RealSense ``.bag``'s ``.../info/camera_info``; else a
recording's only CameraInfo topic) or ``camera_info_topic``: the latest one recorded at
or before the frame, else the first; its distortion in any of the models of
:mod:`surfpatch.codec.camera` (plumb_bob, rational_polynomial, equidistant).  ``camera``
(a camera config, as ``--intrinsics`` gives; the frame supplies a size it lacks)
replaces the recording's own.  The image's header stamp is the frame's ``capture_ns``.
With ``/tf`` or ``/tf_static`` in the recording, each frame's ``pose_mm`` is where its
image's frame was (:mod:`surfpatch.tf_tree`) in ``world_frame`` (default: the tree's
root, ``map`` or ``odom`` usually); a frame the transforms do not reach has none and is
counted in ``unposed``.

Integer depth counts the source's units: ``depth_scale`` of them a metre when given,
else what a RealSense recording holds as its depth sensor's *Depth Units* option
(metres a unit: 0.001 for a D435, 0.0001 for a D405; a ``.bag``'s Float32 on
``/device_0/sensor_N/option/Depth Units/value``, or the text the SDK's ``.db3`` has on
``.../option/Depth_Units/value``), else 1000 (millimetres, the ROS convention for
``16UC1``).  A recording that cannot be opened whole (cut short: no index, footer or
metadata.yaml) is read front to back by :mod:`surfpatch.salvage`, and ``damage`` says
why.
A message that cannot be read (corrupt, another size than its camera, an encoding
we do not read) is counted in ``skipped`` and left out; where the recording itself
stops being readable (a damaged chunk or database page) the rest is one
``unreadable_rest``; a recording that is not one, or a topic it does not have, is a
:class:`BagError` (one line).
"""

import bisect
import io
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from surfpatch.base import SurfpatchError

__all__ = ["BagError", "BagFrame", "DepthRecording", "RECORDING_SUFFIXES", "is_recording", "units_to_mm"]

RECORDING_SUFFIXES = (".bag", ".mcap", ".db3")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"
INTEGER_ENCODINGS = ("16UC1", "mono16")
_COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")      # format, depthParam[0], depthParam[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: The largest image a message may decode to: the wire's bound on a frame's samples.
MAX_IMAGE_SAMPLES = 1 << 24


class BagError(SurfpatchError):
    """A recording that cannot be read as a depth stream."""


@dataclass
class BagFrame:
    """A depth frame in mm (uint16, 0 = invalid, when the source counts mm; float32
    with NaN otherwise), its camera, its header stamp, and where its camera was (a
    camera-to-world pose in mm, from the recording's /tf; None without one)."""
    depth_mm: np.ndarray
    camera: object
    capture_ns: int
    pose_mm: object = None

    def wire_fields(self):
        """Header fields of its frame message (``daemon.wire.pack_frame``): the camera,
        the stamp, the pitch as the pixel footprint at the median depth, the pose."""
        fields = {"capture_ns": self.capture_ns}
        if self.camera is not None:
            fields.update(camera=self.camera, pitch_mm=self.camera.footprint_mm(self.depth_mm))
        if self.pose_mm is not None:
            fields["pose"] = self.pose_mm
        return fields

    def grid(self, pitch_mm=None):
        """The codec :class:`~surfpatch.codec.Grid` of the frame."""
        from surfpatch.codec import Grid
        k1, k2 = pitch_mm or self.wire_fields().get("pitch_mm", (1.0, 1.0))
        grid = Grid.of_frame(self.depth_mm, k1, k2, camera=self.camera)
        return grid if self.pose_mm is None else grid.replace(pose=self.pose_mm)


@dataclass
class _Skipped:
    count: int = 0
    reasons: dict = field(default_factory=dict)

    def add(self, reason):
        self.count += 1
        self.reasons[reason] = self.reasons.get(reason, 0) + 1


def is_recording(path):
    """Whether ``path`` is a recording :class:`DepthRecording` reads: a ROS 1 bag, an
    ``.mcap`` file or a ROS 2 bag folder (one with metadata.yaml, or, as ``ros2 bag
    record`` leaves it when killed, without one but with its ``.mcap`` or ``.db3``)."""
    path = Path(path)
    if path.suffix.lower() in RECORDING_SUFFIXES:
        return True
    if not path.is_dir():
        return False
    return (path / "metadata.yaml").is_file() or any(p.suffix in (".mcap", ".db3") for p in path.iterdir())


class DepthRecording:
    """One depth topic of a recording, as :class:`BagFrame` s."""

    def __init__(self, path, topic=None, camera_info_topic=None, depth_scale=None, camera=None, world_frame=None):
        self.path = Path(path)
        self._topic, self._camera_info_topic, self._depth_scale = topic, camera_info_topic, depth_scale
        self._camera_override = camera
        self.depth_scale = depth_scale          # units per metre of integer depth, once open
        self.depth_units_topic = None           # where it came from, when the recording said
        self.damage = None                      # why it was read without its index, when it was
        self.messages_read = None               # the complete messages it then held
        self._world_frame, self._tree = world_frame, None
        self.tf_topics = []                     # /tf and /tf_static, when it has them
        self.unposed = 0                        # frames the transforms did not place
        self.skipped = _Skipped()
        self._reader = None
        self._mismatch = None                   # why the last frame's size did not fit its CameraInfo

    # ------------------------------------------------------------ opening
    def __enter__(self):
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
        if not self.path.exists():
            raise BagError(f"{self.path}: no such recording")
        try:
            # A ROS 2 bag without type definitions (a bare .db3, as the RealSense SDK
            # records) is read with the standard ROS 2 messages.
            reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except (AnyReaderError, Exception) as exc:       # rosbags raises several kinds for a non-bag
            # A recording cut short (no index, footer or metadata.yaml): what it holds whole.
            from surfpatch.salvage import salvage
            reader = salvage(self.path, _first_line(exc))
            if reader is None:
                raise BagError(f"{self.path}: not a ROS bag or MCAP recording ({_first_line(exc)})") from None
            self.damage, self.messages_read = reader.damage, reader.messages_read
        self._reader = reader
        try:
            self._check_override()
            self.topic, self.connection = self._depth_connection()
            self.camera_topic, self._cameras = (None, []) if self._camera_override else self._camera_infos()
            self._camera_stamps = [stamp for stamp, _ in self._cameras]
            if self._depth_scale is None:
                self.depth_units_topic, self.depth_scale = self._depth_units()
            self._tree = self._transforms()
        except BaseException:
            reader.close()
            raise
        return self

    def __exit__(self, *exc):
        self._reader.close()

    def _depth_connection(self):
        connections = self._reader.connections
        images = [c for c in connections if c.msgtype in IMAGE_TYPES]
        if self._topic is not None:
            named = [c for c in connections if c.topic == self._topic]
            if not named:
                listing = ", ".join(f"{c.topic} ({c.msgtype.rsplit('/', 1)[-1]})" for c in connections) or "none"
                raise BagError(f"{self.path}: no topic {self._topic}; it has {listing}")
            if named[0].msgtype not in IMAGE_TYPES:
                raise BagError(f"{self.path}: topic {self._topic} holds {named[0].msgtype}, not depth images")
            return self._topic, named[0]
        depth = [c for c in images if "depth" in c.topic.lower()] or images
        if len({c.topic for c in depth}) != 1:
            listing = ", ".join(sorted({c.topic for c in images})) or "none"
            raise BagError(f"{self.path}: {'several' if depth else 'no'} image topics ({listing}): pick one "
                           "with --topic")
        return depth[0].topic, depth[0]

    def _camera_infos(self):
        """(topic, [(stamp ns, CameraInfo message)] in stamp order) of the frame's camera."""
        infos = [c for c in self._reader.connections if c.msgtype == CAMERA_INFO_TYPE]
        if self._camera_info_topic is not None:
            chosen = [c for c in infos if c.topic == self._camera_info_topic]
            if not chosen:
                raise BagError(f"{self.path}: no CameraInfo topic {self._camera_info_topic}; it has "
                               f"{', '.join(c.topic for c in infos) or 'none'}")
        else:
            base = self.topic
            if base.endswith(("/compressedDepth", "/compressed")):
                base = base.rsplit("/", 1)[0]
            namespace = base.rsplit("/", 1)[0]
            # ROS: <ns>/camera_info beside <ns>/image_raw; RealSense .bag files:
            # .../Depth_0/info/camera_info beside .../Depth_0/image/data; else the only one.
            beside = (f"{namespace}/camera_info", f"{namespace.rsplit('/', 1)[0]}/info/camera_info")
            chosen = [c for name in beside for c in infos if c.topic == name] or (infos if len(infos) == 1 else [])
        if not chosen:
            return None, []
        messages = []
        for connection, raw in self._messages(chosen[:1]):
            try:
                message = self._reader.deserialize(raw, connection.msgtype)
            except Exception:                           # a corrupt CameraInfo is left out, like a frame
                self.skipped.add("bad_camera_info")
                continue
            messages.append((_stamp_ns(message.header), message))
        messages.sort(key=lambda pair: pair[0])
        return chosen[0].topic, messages

    def _check_override(self):
        from surfpatch.codec import Camera, InputError
        if self._camera_override is None:
            return
        try:
            Camera.from_config({"width": 1, "height": 1, **self._camera_override})
        except InputError as exc:
            raise BagError(f"--intrinsics for {self.path}: {exc}") from None

    def _transforms(self):
        """The recording's /tf and /tf_static (tf2_msgs/TFMessage) as a
        :class:`~surfpatch.tf_tree.TransformTree`, or None when it has neither."""
        from surfpatch.tf_tree import TransformTree
        chosen = [c for c in self._reader.connections if c.topic in ("/tf", "/tf_static") and c.msgtype == TF_TYPE]
        if not chosen:
            return None
        tree = TransformTree(self._world_frame)
        for connection, raw in self._messages(chosen):
            try:
                message = self._reader.deserialize(raw, connection.msgtype)
            except Exception:                           # a corrupt one is left out, like a frame
                self.skipped.add("bad_transform")
                continue
            for stamped in message.transforms:
                move, turn = stamped.transform.translation, stamped.transform.rotation
                tree.add(stamped.header.frame_id, stamped.child_frame_id, _stamp_ns(stamped.header),
                         (move.x, move.y, move.z), (turn.x, turn.y, turn.z, turn.w), connection.topic == "/tf_static")
        if tree.refused:
            self.skipped.reasons["bad_transform"] = self.skipped.reasons.get("bad_transform", 0) + tree.refused
        self.tf_topics = sorted({c.topic for c in chosen})
        return tree

    def _depth_units(self):
        """(topic, units per metre) of a RealSense recording's Depth Units option for
        the depth sensor, or (None, None) when it has none: a ``.bag``'s Float32 on
        ``.../option/Depth Units/value``, or the String (a number) that the SDK's ROS 2
        ``.db3`` recordings hold on ``.../option/Depth_Units/value``."""
        parts = self.topic.split("/")
        if len(parts) < 3 or not parts[1].startswith("device_") or not parts[2].startswith("sensor_"):
            return None, None
        topics = ["/".join(parts[:3]) + f"/option/{name}/value" for name in ("Depth Units", "Depth_Units")]
        chosen = [c for c in self._reader.connections if c.topic in topics]
        for connection, raw in self._messages(chosen[:1]):
            topic = connection.topic
            try:
                metres = float(self._reader.deserialize(raw, connection.msgtype).data)
            except Exception:
                self.skipped.add("bad_depth_units")
                continue
            if not (1e-7 <= metres <= 1.0):      # 0.1 um to 1 m a unit: a hostile or broken option
                raise BagError(f"{self.path}: {topic} says {metres:g} m a depth unit; give --depth-scale")
            # A float32 option (0.001 is 0.0010000000475): its 6 significant digits are the scale.
            return topic, float(f"{1.0 / metres:.6g}")
        return None, None

    # ------------------------------------------------------------- frames
    def frames(self):
        """The depth frames, in recorded order; bad messages counted in ``skipped``.
        A topic whose first readable message is in an encoding we do not read (an
        ``rgb8`` camera, say) is a :class:`BagError`: it is not a depth stream."""
        yielded = False
        for connection, raw in self._messages([self.connection]):
            try:
                message = self._reader.deserialize(raw, connection.msgtype)
                capture_ns = _stamp_ns(message.header)
                depth_mm, scale = self._depth(message, connection.msgtype)
                camera = self._camera(capture_ns, depth_mm.shape, message.header.frame_id, scale)
            except BadMessage as exc:
                if exc.reason == "unsupported_encoding" and not yielded:
                    encoding = getattr(message, "encoding", None) or getattr(message, "format", "?")
                    raise BagError(f"{self.path}: {self.topic} holds {encoding} images; surfpatch reads "
                                   f"{', '.join(INTEGER_ENCODINGS)}, 32FC1 and compressedDepth (PNG, RVL)") from None
                self.skipped.add(exc.reason)
                continue
            except BagError:
                raise
            except Exception:      # a corrupt message: rosbags' and numpy's errors alike
                self.skipped.add("bad_message")
                continue
            yielded = True
            yield BagFrame(depth_mm, camera, capture_ns, self._pose(message.header.frame_id, camera, capture_ns))
        if not yielded and self._mismatch is not None:
            raise BagError(self._mismatch)

    def _pose(self, frame_id, camera, capture_ns):
        """Where the frame's camera was, from /tf: the image's frame, else its camera's."""
        if self._tree is None:
            return None
        pose = self._tree.pose_mm(frame_id or getattr(camera, "frame_id", ""), capture_ns)
        if pose is None:
            self.unposed += 1
        return pose

    def _messages(self, connections):
        """(connection, raw message) of ``connections`` in recorded order, up to where the
        recording can no longer be read: a damaged chunk, index or database page ends
        it (counted as ``unreadable_rest`` in ``skipped``), like a torn tail."""
        messages = self._reader.messages(connections=connections)
        while True:
            try:
                connection, _, raw = next(messages)
            except StopIteration:
                return
            except Exception:           # rosbags', sqlite's and the decompressors' errors alike
                self.skipped.add("unreadable_rest")
                return
            yield connection, raw

    def _depth(self, message, msgtype):
        """(depth in mm, the source's units per metre) of an image message."""
        if msgtype == "sensor_msgs/msg/CompressedImage":
            return compressed_depth(message, self.depth_scale)
        scale = self.depth_scale or 1000.0
        encoding = message.encoding
        rows, cols, step = int(message.height), int(message.width), int(message.step)
        data = np.asarray(message.data, dtype=np.uint8)
        if encoding in INTEGER_ENCODINGS:
            dtype, itemsize = (">u2" if message.is_bigendian else "<u2"), 2
        elif encoding == "32FC1":
            dtype, itemsize = (">f4" if message.is_bigendian else "<f4"), 4
        else:
            raise BadMessage("unsupported_encoding")
        if rows < 1 or cols < 1 or step < cols * itemsize or data.size != rows * step:
            raise BadMessage("bad_image")
        image = data.reshape(rows, step)[:, :cols * itemsize].copy().view(dtype).reshape(rows, cols)
        if encoding == "32FC1":
            return _metres_to_mm(image), 1000.0
        return units_to_mm(image, scale), scale

    def _camera(self, capture_ns, shape, frame_id, depth_scale):
        """The camera of a frame: the latest CameraInfo at or before it, else the first."""
        from surfpatch.codec import Camera, InputError
        if self._camera_override is not None:
            config = {"width": shape[1], "height": shape[0], "frame_id": frame_id.lstrip("/"),
                      "depth_scale": depth_scale, **self._camera_override}
            camera = Camera.from_config(config)     # checked when the option was read
            if (camera.height, camera.width) != tuple(shape):
                self._mismatch = (f"{self.path}: --intrinsics is {camera.width} x {camera.height}, the images on "
                                  f"{self.topic} {shape[1]} x {shape[0]}")
                raise BadMessage("camera_size_mismatch")
            return camera
        if not self._cameras:
            return None
        # The stamps are sorted: a binary search, as a long recording has one per frame.
        index = bisect.bisect_right(self._camera_stamps, capture_ns)
        info = self._cameras[index - 1 if index else 0][1]
        k = _field(info, "k", "K")
        distortion = [float(v) for v in _field(info, "d", "D")]
        if (int(info.height), int(info.width)) != tuple(shape):
            # One odd message is skipped; if every one disagrees, frames() says the
            # recording is wrong.
            self._mismatch = (f"{self.path}: the CameraInfo on {self.camera_topic} is {info.width} x {info.height}, "
                              f"the images on {self.topic} {shape[1]} x {shape[0]}")
            raise BadMessage("camera_size_mismatch")
        try:
            return Camera(float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(info.width), int(info.height),
                          tuple(distortion), frame_id.lstrip("/") or info.header.frame_id.lstrip("/"), depth_scale,
                          info.distortion_model)
        except InputError:
            raise BadMessage("bad_camera_info") from None


class BadMessage(Exception):
    def __init__(self, reason):
        super().__init__(reason)
        self.reason = reason


def _first_line(exc):
    return (str(exc).splitlines() or [type(exc).__name__])[0][:160]


def _field(message, ros2_name, ros1_name):
    return getattr(message, ros2_name) if hasattr(message, ros2_name) else getattr(message, ros1_name)


def _stamp_ns(header):
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def units_to_mm(image, depth_scale):
    """Integer depth in the source's units (``depth_scale`` a metre; 0 = invalid) as
    mm: uint16 as they are when the source counts mm, float32 (NaN = invalid)
    otherwise."""
    if depth_scale == 1000.0:
        return image.astype(np.uint16, copy=False)
    return np.where(image == 0, np.nan, image * (1000.0 / depth_scale)).astype(np.float32)


def _metres_to_mm(image):
    """float32 mm (NaN = invalid) of depth in metres; whole mm when every value is
    whole mm to within a micrometre (an mm camera's driver wrote it: float32 metres
    cannot hold 2.967 exactly, and the codec's lossless mode needs the integers)."""
    depth = image.astype(np.float64) * 1000.0
    # Beyond float32 in mm (a damaged message: 1e37 m) is no depth, not an infinite one.
    depth[~np.isfinite(depth) | (depth <= 0) | (depth > np.finfo(np.float32).max)] = np.nan
    whole = np.rint(depth)
    if np.nanmax(np.abs(depth - whole), initial=0.0) < 1e-3 and np.nanmax(whole, initial=0.0) <= 65535:
        return np.where(np.isnan(whole), 0, whole).astype(np.uint16)
    return depth.astype(np.float32)


def compressed_depth(message, depth_scale):
    """(depth in mm, units per metre) of a ``compressedDepth`` CompressedImage."""
    fmt = message.format
    if "compressedDepth" not in fmt:
        raise BadMessage("unsupported_encoding")
    data = bytes(np.asarray(message.data, dtype=np.uint8))
    if len(data) < _COMPRESSED_DEPTH_HEADER.size + 8:
        raise BadMessage("bad_image")
    _, depth_a, depth_b = _COMPRESSED_DEPTH_HEADER.unpack_from(data)
    body = data[_COMPRESSED_DEPTH_HEADER.size:]
    if "compressedDepth rvl" in fmt:
        quantised = _rvl_image(body)
    else:
        if body[:8] != PNG_MAGIC:
            raise BadMessage("bad_image")
        quantised = _png_pixels(body)
    if quantised.ndim != 2:
        raise BadMessage("bad_image")
    if fmt.split(";")[0].strip() == "32FC1":
        # Inverse depth quantised: z_m = a / (q - b), q = 0 invalid (compressed_depth_image_transport).
        q = quantised.astype(np.float32)
        with np.errstate(divide="ignore"):
            depth_m = np.where(q == 0, np.nan, depth_a / (q - depth_b))
        return _metres_to_mm(depth_m), 1000.0
    return units_to_mm(quantised.astype(np.uint16), depth_scale or 1000.0), depth_scale or 1000.0


def _png_pixels(body):
    """The pixels of a PNG held to :data:`MAX_IMAGE_SAMPLES` by its header, before they
    are decoded: a 329 KB PNG declaring 13000 x 13000 took replay to 1 GB.  (Pillow's
    own decompression-bomb warning is ours to give, as ``oversize``.)"""
    import warnings

    from PIL import Image
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(body)) as png:
                if png.size[0] * png.size[1] > MAX_IMAGE_SAMPLES:
                    raise BadMessage("oversize")
                return np.asarray(png)
    except Image.DecompressionBombError:
        raise BadMessage("oversize") from None


_RVL_FAULTS = {1: "its RVL code runs past the end of the message", 2: "its RVL runs overflow the image"}


def _rvl_image(body):
    """The uint16 image of an RVL body: width, height (u32 little-endian), then the
    code.  The size may be at most 5 pixels a byte of the message, the limit
    compressed_depth_image_transport's own decoder sets, so a header cannot make us
    allocate more than the message justifies."""
    cols, rows = struct.unpack_from("<II", body)
    words = np.frombuffer(body[8:len(body) - (len(body) - 8) % 4], dtype="<u4")
    if cols == 0 or rows == 0 or rows * cols > 5 * (len(body) + _COMPRESSED_DEPTH_HEADER.size):
        raise BadMessage("bad_image")
    image = np.empty(rows * cols, np.uint16)
    if _rvl_decode(words.astype(np.uint32), image):
        raise BadMessage("bad_image")
    return image.reshape(rows, cols)


def _rvl_decode(words, out):
    from surfpatch.rvl import rvl_decode
    return rvl_decode(words, out)
