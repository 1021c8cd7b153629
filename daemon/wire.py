"""The surfpatch wire format: the one module that packs and unpacks messages.

Every message is a ZeroMQ multipart message of exactly four frames::

    +---------------------------+  frame 0: topic, ASCII
    | frame.<sensor>            |    "frame.<sensor>"  a depth frame (scanner -> encoder)
    | record.<sensor>           |    "record.<sensor>" an encoded record (encoder -> receiver)
    +---------------------------+    first, so SUB prefix filtering works per sensor
    | surfpatch/<major>         |  frame 1: protocol signature and major version, ASCII
    +---------------------------+    (the protocol version, not the package version)
    | msgpack map               |  frame 2: header (at most 64 KiB), see below
    +---------------------------+
    | payload                   |  frame 3: frame: raw little-endian array bytes, row-major
    |                           |           record: the ASCII record text
    +---------------------------+

Header keys (a map with string keys; unknown keys are ignored, so a newer minor
version can add fields):

===============  ========  =====================================================
key              type      meaning
===============  ========  =====================================================
sensor           str       sensor id, ``[A-Za-z0-9_-]{1,64}``; equals the topic's
seq              int       sequence number per sensor, from 0
capture_ns       int       capture time, ns since the Unix epoch (a replayed frame
                           keeps its recorded stamp)
received_ns      int       records, optional: when the encoder took the frame in, ns
                           since the Unix epoch; the receiver's latency counts from it
                           (from ``capture_ns`` without it)
shape            [int,int] rows, columns
dtype            str       frames: ``<u2`` (mm, 0 = invalid), ``<f4``, ``<f8`` (mm, NaN =
                           invalid); records: ``ascii``
units            str       ``mm``
pitch_mm         [f, f]    optional: row and column pitch of a regular grid
camera           map       optional: the pinhole camera of a depth frame, as
                           ``Camera.get_config()``: fx, fy, cx, cy (pixels), width
                           and height (= shape), and optionally distortion and
                           distortion_model (plumb_bob k1 k2 p1 p2 k3, else
                           rational_polynomial, 8, or equidistant, 4), frame_id,
                           depth_scale (source units per metre)
intrinsics       map       optional, older senders: fx, fy, cx, cy; read as a
                           camera of the frame's size
pose             [16 f]    optional: camera-to-world 4 x 4, row-major
codec            map       records: the codec config (``get_codec`` rebuilds it)
payload_crc32c   int       the CRC32C (Castagnoli) of the payload frame; written
                           by every 0.4 sender, checked by every reader when
                           present (``bad_checksum``)
===============  ========  =====================================================

Readers are strict where it matters: the frame count, the signature and major version,
the header size, msgpack limits sized to this schema (never msgpack's defaults), the
types of the keys above, the dtype allow-list, a shape bound, and
``prod(shape) * itemsize == len(payload)`` are all checked before any array is built.
Every failure is a :class:`WireError` with a short stable ``reason`` (for counters)
and a one-line message.

**Reliable delivery** (``--delivery reliable``, encoder ROUTER, receiver DEALER) wraps
those messages in a *delivery envelope*: three control frames, then the record's four
frames for ``rec``::

    frame 0  surfpatch-rel/1          signature and version of the delivery protocol
    frame 1  rec | gap | hello | ack  the kind
    frame 2  <u64 epoch, <u64 seq, <u64 extra   (24 bytes, little-endian)
    frames 3-6  (rec only) the record message above
    frame 3  (hello, optional) the receiver's name, [A-Za-z0-9_.-]{1,64}
             (gap, optional) the reason, ASCII: spool_gap | too_large

=====  =====================  ===============================================
kind   direction              meaning of seq / extra
=====  =====================  ===============================================
start  encoder -> receiver    the first seq it will send / its record limit in
                              bytes (0: none) in the low 63 bits: a receiver
                              with no position in this epoch starts there; bit
                              63 set: the hello named a seq this spool never
                              issued (a spool restored from an older copy)
rec    encoder -> receiver    the record's spool seq / 0
gap    encoder -> receiver    first seq it will not get / last (lost, evicted,
                              or over the receiver's limit: the reason frame)
hello  receiver -> encoder    last seq delivered (2**64 - 1: none) / credit in
                              the low 32 bits, the largest record it takes in
                              KiB in the high 32 (0: unsaid)
ack    receiver -> encoder    last seq delivered, cumulative / as hello
=====  =====================  ===============================================

A 0.3 receiver sends no name: its DEALER routing id is taken as one.

``epoch`` names the encoder's spool (it changes only when the spool is new), so
(epoch, seq) names a record for good.  *Credit* is how many records the receiver
lets be in flight beyond its acknowledgement.  In the spool a record is stored as
:func:`pack_parts` of its frames: a u32 count, then each frame as u32 length + bytes.
"""

import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import google_crc32c
import msgpack
import numpy as np

__all__ = ["PROTOCOL_MAJOR", "SIGNATURE", "WireError", "Message", "pack_frame", "pack_record", "header_camera",
           "unpack", "frame_array", "MAX_HEADER_BYTES", "MAX_SAMPLES", "DELIVERY_SIGNATURE", "Delivery",
           "pack_delivery", "unpack_delivery", "pack_parts", "unpack_parts", "NO_SEQ", "START_BELOW", "MESSAGE_FRAMES",
           "CONTROL_FRAMES", "NAME"]

PROTOCOL_MAJOR = 1
SIGNATURE = f"surfpatch/{PROTOCOL_MAJOR}".encode("ascii")
MESSAGE_FRAMES = 4                         # every message has exactly this many frames
MAX_HEADER_BYTES = 64 * 1024
MAX_SAMPLES = 2 ** 24                      # 16.7 M samples: 4096 x 4096
FRAME_DTYPES: "dict[str, np.dtype[Any]]" = {"<u2": np.dtype("<u2"), "<f4": np.dtype("<f4"), "<f8": np.dtype("<f8")}
_DTYPE_KEYS = {np.uint16: "<u2", np.float32: "<f4", np.float64: "<f8"}
KINDS = ("frame", "record")
_SENSOR = re.compile(r"[A-Za-z0-9_-]{1,64}\Z")
# msgpack limits sized to the schema: the longest array is the 16-float pose, the
# largest map the header itself; strings are keys, ids and codec settings.
_UNPACK_LIMITS = dict(max_array_len=32, max_map_len=32, max_str_len=256, max_bin_len=0, max_ext_len=0)


#: A message's frames as they cross a socket: bytes, or any buffer of them (a
#: ``zmq.Frame``, an array's memory).
Parts = Sequence[Any]


class WireError(ValueError):
    """A message that does not follow the wire format; ``reason`` names the check."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


@dataclass
class Message:
    kind: str                  # "frame" or "record"
    sensor: str
    header: "dict[str, Any]"
    payload: bytes = field(repr=False)
    camera: Any = None         # the header's Camera, parsed once by unpack (None: no camera)

    @property
    def seq(self) -> int:
        return int(self.header["seq"])

    @property
    def capture_ns(self) -> int:
        return int(self.header["capture_ns"])

    @property
    def entered_ns(self) -> int:
        """When the frame entered the pipeline: the encoder's ``received_ns``, else
        (an older encoder) its capture time."""
        return int(self.header.get("received_ns", self.header["capture_ns"]))


def _check_sensor(sensor):
    if not isinstance(sensor, str) or not _SENSOR.match(sensor):
        raise WireError("bad_sensor", f"sensor id must match [A-Za-z0-9_-]{{1,64}}, got {sensor!r}")
    return sensor


def _pack(kind, header, payload):
    sensor = _check_sensor(header["sensor"])
    header["payload_crc32c"] = google_crc32c.value(payload)
    packed = msgpack.packb(header, use_bin_type=True)
    if len(packed) > MAX_HEADER_BYTES:
        raise WireError("header_too_large", f"header of {len(packed)} bytes exceeds {MAX_HEADER_BYTES}")
    return [f"{kind}.{sensor}".encode("ascii"), SIGNATURE, packed, payload]


def pack_frame(z: Any, *, sensor: str, seq: int, capture_ns: int, pitch_mm: "Sequence[float] | None" = None,
               camera: Any = None, pose: Any = None, **extra: Any) -> "list[bytes]":
    """Multipart frames of a depth frame ``z`` (uint16 mm, or float32/float64 mm);
    ``camera`` a :class:`~surfpatch.codec.Camera` or its config."""
    z = np.asarray(z)
    key = _DTYPE_KEYS.get(z.dtype.type)       # any byte order: converted to little-endian below
    if key is None or z.ndim != 2:
        raise WireError("bad_dtype", f"a frame is a 2-D uint16/float32/float64 array, got {z.dtype} {z.shape}")
    header = {"sensor": sensor, "seq": int(seq), "capture_ns": int(capture_ns), "shape": list(z.shape),
              "dtype": key, "units": "mm", **extra}
    if pitch_mm is not None:
        header["pitch_mm"] = [float(v) for v in pitch_mm]
    if camera is not None:
        header["camera"] = camera if isinstance(camera, dict) else camera.get_config()
    if pose is not None:
        header["pose"] = [float(v) for v in np.asarray(pose, dtype=float).ravel()]
    return _pack("frame", header, np.ascontiguousarray(z, dtype=FRAME_DTYPES[key]).tobytes())


def pack_record(text: "str | bytes", *, sensor: str, seq: int, capture_ns: int, shape: "Sequence[int]",
                codec: "dict[str, Any]", **extra: Any) -> "list[bytes]":
    """Multipart frames of an ASCII record."""
    payload = text.encode("ascii") if isinstance(text, str) else bytes(text)
    header = {"sensor": sensor, "seq": int(seq), "capture_ns": int(capture_ns), "shape": list(shape),
              "dtype": "ascii", "units": "mm", "codec": dict(codec), **extra}
    return _pack("record", header, payload)


def _expect(header, key, types, reason="bad_header"):
    value = header.get(key)
    if not isinstance(value, types) or isinstance(value, bool):
        raise WireError(reason, f"header field {key!r} is missing or not {types}")
    return value


def _envelope(parts):
    """(kind, sensor, packed header, payload) of a message's frames, its signature checked."""
    if len(parts) != MESSAGE_FRAMES:
        raise WireError("bad_parts", f"expected {MESSAGE_FRAMES} message frames, got {len(parts)}")
    topic, signature, packed = (bytes(p) for p in parts[:3])
    # A frame's payload stays the buffer it came in (a worker thread's is the main
    # thread's bytes): 600 KB copied once per frame is a tenth of an encode.
    payload = parts[3] if isinstance(parts[3], bytes) else memoryview(parts[3]).cast("B")
    if not signature.startswith(b"surfpatch/"):
        raise WireError("bad_signature", "not a surfpatch message (bad signature frame)")
    if signature != SIGNATURE:
        raise WireError("bad_version", f"unsupported protocol version {signature[10:20]!r}; "
                                       f"this reader speaks {PROTOCOL_MAJOR}")
    kind, _, sensor = topic.decode("ascii", "replace").partition(".")
    if kind not in KINDS:
        raise WireError("bad_topic", f"unknown topic {topic[:40]!r}")
    if len(packed) > MAX_HEADER_BYTES:
        raise WireError("header_too_large", f"header of {len(packed)} bytes exceeds {MAX_HEADER_BYTES}")
    return kind, sensor, packed, payload


def _header(packed, sensor):
    """The header map, within the limits, with its sensor, seq, capture time and shape checked."""
    try:
        header = msgpack.unpackb(packed, raw=False, strict_map_key=True, **_UNPACK_LIMITS)
    except Exception as exc:   # msgpack raises several types for malformed or oversize input
        raise WireError("bad_header", f"header is not valid msgpack within the limits: {type(exc).__name__}") from None
    if not isinstance(header, dict):
        raise WireError("bad_header", "header is not a map")
    _check_sensor(_expect(header, "sensor", str))
    if header["sensor"] != sensor:
        raise WireError("bad_topic", f"topic sensor {sensor!r} differs from header sensor {header['sensor']!r}")
    if _expect(header, "seq", int) < 0 or _expect(header, "capture_ns", int) < 0:
        raise WireError("bad_header", "seq and capture_ns must be non-negative")
    if "received_ns" in header and _expect(header, "received_ns", int) < 0:
        raise WireError("bad_header", "received_ns must be non-negative")
    shape = _expect(header, "shape", list)
    if len(shape) != 2 or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape):
        raise WireError("bad_shape", f"shape must be two positive integers, got {shape!r}")
    if shape[0] * shape[1] > MAX_SAMPLES:
        raise WireError("oversize", f"shape {shape[0]} x {shape[1]} exceeds {MAX_SAMPLES} samples")
    return header


def _check_payload(kind, header, payload, checksum=True):
    shape, dtype = header["shape"], _expect(header, "dtype", str)
    if kind == "frame":
        if dtype not in FRAME_DTYPES:
            raise WireError("bad_dtype", f"dtype {dtype[:16]!r} is not one of {', '.join(FRAME_DTYPES)}")
        expected = shape[0] * shape[1] * FRAME_DTYPES[dtype].itemsize
        if len(payload) != expected:
            raise WireError("size_mismatch", f"payload of {len(payload)} bytes, shape {shape[0]} x {shape[1]} "
                                             f"{dtype} needs {expected}")
    elif dtype != "ascii" or not isinstance(header.get("codec"), dict):
        raise WireError("bad_header", "a record header needs dtype 'ascii' and a codec map")
    if "payload_crc32c" in header:
        crc = _expect(header, "payload_crc32c", int)
        if checksum and google_crc32c.value(payload) != crc:
            raise WireError("bad_checksum", f"the {kind}'s payload does not match its header's CRC32C")


def _check_geometry(header):
    """The optional pitch, pose and intrinsics fields, when present, are numbers, and
    a camera is one of the frame's size; return that camera (or None)."""
    for key, length in (("pitch_mm", 2), ("pose", 16)):
        if key in header:
            value = header[key]
            if not (isinstance(value, list) and len(value) == length
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
                raise WireError("bad_header", f"header field {key!r} must be {length} numbers")
    if "intrinsics" in header:
        value = header["intrinsics"]
        if not (isinstance(value, dict) and all(isinstance(value.get(k), (int, float)) for k in ("fx", "fy", "cx", "cy"))):
            raise WireError("bad_header", "header field 'intrinsics' needs numbers fx, fy, cx, cy")
    return header_camera(header)


def header_camera(header: "dict[str, Any]") -> Any:
    """The :class:`~surfpatch.codec.Camera` of a validated header, or None: its
    ``camera``, or an older sender's ``intrinsics`` at the frame's size.  A camera
    that is not one (not finite, not positive, another size) is ``bad_camera``."""
    from surfpatch.codec import Camera, InputError
    rows, cols = header["shape"]
    config = header.get("camera")
    if config is None and "intrinsics" not in header:
        return None
    if config is None:
        config = {**{k: header["intrinsics"][k] for k in ("fx", "fy", "cx", "cy")}, "width": cols, "height": rows}
    try:
        camera = Camera.from_config(config)
        camera.check_shape((rows, cols))
    except InputError as exc:
        raise WireError("bad_camera", str(exc)) from None
    return camera


def unpack(parts: Parts, checksum: bool = True) -> Message:
    """Validate a received multipart message and return a :class:`Message`.
    ``checksum=False`` skips the payload's CRC32C (and only that): for a message this
    process has already unpacked once."""
    kind, sensor, packed, payload = _envelope(parts)
    header = _header(packed, sensor)
    _check_payload(kind, header, payload, checksum)
    return Message(kind, sensor, header, payload, _check_geometry(header))


def frame_array(message: Message) -> "np.ndarray[Any, Any]":
    """The depth frame of a validated frame message, as a read-only numpy array."""
    if message.kind != "frame":
        raise WireError("bad_topic", "not a frame message")
    dtype = FRAME_DTYPES[message.header["dtype"]]
    return np.frombuffer(message.payload, dtype=dtype).reshape(message.header["shape"])


# --------------------------------------------------------------------------- reliable delivery

DELIVERY_SIGNATURE = b"surfpatch-rel/1"
DELIVERY_KINDS = (b"start", b"rec", b"gap", b"hello", b"ack")
NO_SEQ = 2 ** 64 - 1                      # "nothing delivered yet" in hello / ack
START_BELOW = 1 << 63                     # start: "your position is beyond this spool" (wire table)
CONTROL_FRAMES = 3                        # an envelope's own frames; a rec adds MESSAGE_FRAMES
_DELIVERY = struct.Struct("<QQQ")
_OPTIONAL_FRAME = {b"hello": "name", b"gap": "reason"}       # a fourth frame these kinds may have
NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}\Z")    # a receiver's name
_COUNT = struct.Struct("<I")


@dataclass
class Delivery:
    kind: str                  # "start", "rec", "gap", "hello" or "ack"
    epoch: int
    seq: int
    extra: int
    parts: "list[bytes]" = field(default_factory=list, repr=False)      # rec: the record's four frames
    name: "str | None" = None           # hello: the name the receiver claims
    reason: "str | None" = None         # gap: why


def pack_delivery(kind: str, epoch: int, seq: int, extra: int = 0, parts: Parts = (), name: "str | None" = None,
                  reason: "str | None" = None) -> "list[Any]":
    """Frames of a delivery envelope (see the module doc)."""
    optional = name if kind == "hello" else reason if kind == "gap" else None
    tail = list(parts) + ([optional.encode("ascii")] if optional else [])
    return [DELIVERY_SIGNATURE, kind.encode("ascii"), _DELIVERY.pack(epoch, seq, extra)] + tail


def unpack_delivery(frames: Parts) -> Delivery:
    """The :class:`Delivery` of received envelope frames (a ROUTER's identity frame
    already removed); WireError for anything off."""
    if len(frames) < 3 or bytes(frames[0]) != DELIVERY_SIGNATURE:
        raise WireError("bad_signature", "not a surfpatch delivery message")
    kind = bytes(frames[1])
    if kind not in DELIVERY_KINDS:
        raise WireError("bad_kind", f"unknown delivery kind {kind[:16]!r}")
    expected = CONTROL_FRAMES + (MESSAGE_FRAMES if kind == b"rec" else 0)
    if len(frames) != expected and not (kind in _OPTIONAL_FRAME and len(frames) == expected + 1):
        raise WireError("bad_parts", f"a {kind.decode()} message has {expected} frames, got {len(frames)}")
    if len(frames[2]) != _DELIVERY.size:
        raise WireError("bad_header", f"delivery header of {len(frames[2])} bytes, expected {_DELIVERY.size}")
    epoch, seq, extra = _DELIVERY.unpack(bytes(frames[2]))
    if kind in _OPTIONAL_FRAME:
        words: "dict[str, Any]" = {}
        if len(frames) > expected:
            word = bytes(frames[expected]).decode("ascii", "replace")
            if not NAME.match(word):
                raise WireError("bad_header", f"a {kind.decode()}'s {_OPTIONAL_FRAME[kind]} must match "
                                              f"[A-Za-z0-9_.-]{{1,64}}, got {word[:70]!r}")
            words[_OPTIONAL_FRAME[kind]] = word
        return Delivery(kind.decode(), epoch, seq, extra, **words)
    return Delivery(kind.decode(), epoch, seq, extra, [bytes(f) for f in frames[3:]])


def pack_parts(parts: Parts) -> bytes:
    """One bytes object of a message's frames, for the spool."""
    out = [_COUNT.pack(len(parts))]
    for part in parts:
        out += [_COUNT.pack(len(part)), bytes(part)]
    return b"".join(out)


def unpack_parts(body: bytes, max_parts: int = 4) -> "list[bytes]":
    """The frames of :func:`pack_parts` bytes; WireError when they do not add up."""
    if len(body) < _COUNT.size:
        raise WireError("bad_parts", "spooled message too short")
    count = _COUNT.unpack_from(body)[0]
    if count > max_parts:
        raise WireError("bad_parts", f"spooled message has {count} frames, at most {max_parts}")
    parts, offset = [], _COUNT.size
    for _ in range(count):
        if offset + _COUNT.size > len(body):
            raise WireError("bad_parts", "spooled message cut short")
        size = _COUNT.unpack_from(body, offset)[0]
        offset += _COUNT.size
        if offset + size > len(body):
            raise WireError("bad_parts", "spooled message cut short")
        parts.append(body[offset:offset + size])
        offset += size
    if offset != len(body):
        raise WireError("bad_parts", "spooled message has trailing bytes")
    return parts
