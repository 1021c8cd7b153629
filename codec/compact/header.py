"""The compact record's text: its header line, its checksum and its two lines.

See :mod:`surfpatch.codec.compact` for the layout.  A record is refused with one
line (:class:`RecordError`) for anything that does not add up: an unknown or retired
format, a header word that is not ``key=value``, a value out of range, a payload whose
length or CRC-32 disagrees with the header.
"""

import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..camera import DISTORTION_MODELS, Camera
from .armour import armour, dearmour
from ..errors import InputError, RecordError
from ..grid import Grid
from ..hints import FloatArray
from ..names import COMPACT_FORMAT_PREFIX, EFFORTS
from ..quality import check_q
from ..records import MAX_SAMPLES, TRANSFORMS, record_lines

__all__ = ["FORMAT", "VERSION", "VERSIONS", "CompactHeader", "parse_compact_header", "seal_record"]

#: The version this surfpatch writes by default, and every version it reads, with
#: the base of each one's armour (:mod:`..armour`).
VERSION = 3
VERSIONS = {2: 85, 3: 91}
FORMAT = f"{COMPACT_FORMAT_PREFIX}{VERSION}"
#: Earlier compact formats, and why this version does not read them.
_RETIRED_FORMATS = {"surfpatch-compact/1": "the format of surfpatch 0.1 (residuals grouped by context, one rANS "
                                           "state), which this version no longer reads"}


@dataclass
class CompactHeader:
    mode: str
    rows: int
    cols: int
    k1_mm: float
    k2_mm: float
    payload_bytes: int
    crc32: int
    max_error_mm: float = 0.0
    relative_error: float = 0.0
    unit_mm: float = 1.0
    frame: str = "key"
    ref: "int | None" = None
    q: "int | None" = None
    precision: "int | None" = None
    origin_mm: "tuple[float, ...]" = (0.0, 0.0)
    pose: "FloatArray | None" = None
    camera: "Camera | None" = None
    version: int = VERSION
    effort: str = "fast"

    def dumps(self) -> str:
        words = [f"{COMPACT_FORMAT_PREFIX}{self.version}", f"mode={self.mode}", f"shape={self.rows}x{self.cols}",
                 f"k1={self.k1_mm!r}", f"k2={self.k2_mm!r}"]
        if self.mode == "bound":
            words += [f"max_error={self.max_error_mm!r}", f"relative_error={self.relative_error!r}",
                      f"unit={self.unit_mm!r}", f"frame={self.frame}"]
            if self.frame == "delta":
                words.append(f"ref={self.ref:08x}")
            if self.version >= 3:
                words.append(f"effort={self.effort}")
        else:
            words += [f"q={self.q}", f"precision={self.precision}"]
        if tuple(self.origin_mm) != (0.0, 0.0):
            words.append("origin=" + ",".join(repr(float(v)) for v in self.origin_mm))
        if self.pose is not None and not np.array_equal(self.pose, np.eye(4)):
            words.append("pose=" + ",".join(repr(float(v)) for v in np.ravel(self.pose)))
        words += _camera_words(self.camera)
        words += [f"bytes={self.payload_bytes}", f"crc32={self.crc32:08x}"]
        return " ".join(words)


def _camera_words(camera: "Camera | None") -> "list[str]":
    """The header words of a camera (none without one).  Floats as Python's repr, so
    they read back exactly; the image size is the record's shape."""
    if camera is None:
        return []
    words = ["camera=" + ",".join(repr(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))]
    if camera.distortion:
        words.append("distortion=" + ",".join(repr(v) for v in camera.distortion))
        if camera.distortion_model != "plumb_bob":
            words.append(f"distortion_model={camera.distortion_model}")
    if camera.depth_scale != 1000.0:
        words.append(f"depth_scale={camera.depth_scale!r}")
    if camera.frame_id:
        words.append(f"frame_id={camera.frame_id}")
    return words


def _take_camera(header: CompactHeader, words: "_Words", source: str) -> "Camera | None":
    intrinsics = words.take("camera", _floats(4), ())
    distortion = words.take("distortion", _floats(*sorted(set(DISTORTION_MODELS.values()))), ())
    model = words.take("distortion_model", str, "plumb_bob")
    depth_scale = words.take("depth_scale", float, 1000.0)
    frame_id = words.take("frame_id", str, "")
    if not intrinsics:
        if distortion or depth_scale != 1000.0 or frame_id or model != "plumb_bob":
            raise RecordError("header has distortion, depth_scale or frame_id without camera=", 1, source)
        return None
    if model != "plumb_bob" and not distortion:
        raise RecordError(f"header has distortion_model={model} without distortion=", 1, source)
    try:
        fx, fy, cx, cy = intrinsics
        camera = Camera(fx, fy, cx, cy, header.cols, header.rows, distortion, frame_id, depth_scale, model)
    except InputError as exc:
        raise RecordError(f"header {exc}", 1, source) from None
    return camera


def _positive(value: float, name: str, source: str) -> float:
    if not (np.isfinite(value) and value > 0):
        raise RecordError(f"header {name}={value!r} is not a positive number", 1, source)
    return value


class _Words:
    """A header line's ``key=value`` words, taken one by one and parsed; what is left
    at the end is unknown."""

    def __init__(self, words: "list[str]", source: str) -> None:
        self.source = source
        self.fields: "dict[str, str]" = {}
        for word in words:
            key, sep, value = word.partition("=")
            if not sep or not value or key in self.fields:
                raise RecordError(f"header word {word[:40]!r} is not a single key=value", 1, source)
            self.fields[key] = value

    def take(self, key: str, parse: "Callable[[str], Any]", default: Any = None) -> Any:
        if key not in self.fields:
            if default is not None:
                return default
            raise RecordError(f"header has no {key}=", 1, self.source)
        text = self.fields.pop(key)
        try:
            return parse(text)
        except (ValueError, OverflowError):
            raise RecordError(f"header {key}={text[:40]!r} is not valid", 1, self.source) from None


def _floats(*counts: int) -> "Callable[[str], tuple[float, ...]]":
    def parse(text: str) -> "tuple[float, ...]":
        values = tuple(float(v) for v in text.split(","))
        if len(values) not in counts or not all(np.isfinite(values)):
            raise ValueError(text)
        return values
    return parse


def _hex32(text: str) -> int:
    """A 32-bit value as the header writes it, 8 lowercase hex digits: any other
    spelling of the same number is refused, so no changed character is ignored."""
    if len(text) != 8 or text.strip("0123456789abcdef"):
        raise ValueError(text)
    return int(text, 16)


def _shape(text: str) -> "tuple[int, int]":
    rows, cols = (int(v) for v in text.split("x"))      # anything but two numbers: ValueError
    return rows, cols


_READABLE = {f"{COMPACT_FORMAT_PREFIX}{version}": version for version in VERSIONS}


def _check_format(first: str, source: str) -> int:
    """The version of a first word this surfpatch reads; RecordError saying what any
    other first word is."""
    if first in _READABLE:
        return _READABLE[first]
    if first in _RETIRED_FORMATS:
        raise RecordError(f"{first} is {_RETIRED_FORMATS[first]}: re-encode the frame with this version", 1, source)
    readable = " and ".join(_READABLE)
    if first.startswith(COMPACT_FORMAT_PREFIX):
        raise RecordError(f"{first[:40]} is not a compact format this version reads (it reads {readable}): "
                          "decode it with the surfpatch that wrote it", 1, source)
    raise RecordError(f"not a compact record: expected {readable} first, found {first[:40] or 'nothing'!r}",
                      1, source)


def _take_bound(header: CompactHeader, words: "_Words", source: str) -> None:
    header.max_error_mm = words.take("max_error", float)
    header.relative_error = words.take("relative_error", float)
    header.unit_mm = _positive(words.take("unit", float), "unit", source)
    if not (np.isfinite(header.max_error_mm) and header.max_error_mm >= 0 and 0 <= header.relative_error < 1):
        raise RecordError("header max_error / relative_error out of range", 1, source)
    header.frame = words.take("frame", str)
    if header.frame not in ("key", "delta"):
        raise RecordError(f"header frame={header.frame!r} is not key or delta", 1, source)
    if header.frame == "delta":
        header.ref = words.take("ref", _hex32)
    if header.version >= 3:
        header.effort = words.take("effort", str)
        if header.effort not in EFFORTS:
            raise RecordError(f"header effort={header.effort[:40]!r} is not one of {', '.join(EFFORTS)}", 1, source)


def _take_transform(header: CompactHeader, words: "_Words", source: str) -> None:
    header.q = words.take("q", lambda t: check_q(int(t)))
    header.precision = words.take("precision", int)
    if not 0 <= header.precision <= 12:
        raise RecordError(f"header precision={header.precision} is not 0..12", 1, source)


def parse_compact_header(line: str, source: str = "record", max_samples: int = MAX_SAMPLES) -> CompactHeader:
    """The :class:`CompactHeader` of a compact record's first line."""
    first, *rest = line.split(" ")
    version = _check_format(first, source)
    if rest and not rest[-1].startswith("crc32=") and any(word.startswith("crc32=") for word in rest):
        # The checksum covers the line up to " crc32=": a word after it would be believed unchecked.
        raise RecordError("header has words after crc32=, which its checksum does not cover", 1, source)
    words = _Words(rest, source)
    mode = words.take("mode", str)
    if mode not in ("bound",) + TRANSFORMS:
        raise RecordError(f"header mode={mode!r} is not one of bound, {', '.join(TRANSFORMS)}", 1, source)
    rows, cols = words.take("shape", _shape)
    if rows < 1 or cols < 1:
        raise RecordError(f"header shape={rows}x{cols} is empty", 1, source)
    if rows * cols > max_samples:
        raise RecordError(f"header shape={rows}x{cols} exceeds the {max_samples}-sample limit", 1, source)
    header = CompactHeader(mode, rows, cols, _positive(words.take("k1", float), "k1", source),
                           _positive(words.take("k2", float), "k2", source), 0, 0, version=version)
    (_take_bound if mode == "bound" else _take_transform)(header, words, source)
    header.origin_mm = words.take("origin", _floats(2), (0.0, 0.0))
    header.pose = words.take("pose", lambda t: np.array(_floats(16)(t)).reshape(4, 4), np.eye(4))
    header.camera = _take_camera(header, words, source)
    header.payload_bytes = words.take("bytes", int)
    header.crc32 = words.take("crc32", _hex32)
    if words.fields:
        raise RecordError(f"header has unknown words: {', '.join(sorted(words.fields))}", 1, source)
    if not 0 < header.payload_bytes <= 16 * rows * cols + 4096:
        raise RecordError(f"header bytes={header.payload_bytes} is impossible for {rows}x{cols}", 1, source)
    return header


def _checksum(header_text: str, payload: bytes) -> int:
    """CRC-32 of the header line before its crc32 word, then the binary payload:
    a changed setting is caught as surely as a changed payload byte."""
    return zlib.crc32(payload, zlib.crc32(header_text.rsplit(" crc32=", 1)[0].encode("ascii")))


def seal_record(header: CompactHeader, payload: bytes) -> str:
    """Record text of a header and its binary payload, with length and checksum set."""
    header.payload_bytes = len(payload)
    header.crc32 = 0
    header.crc32 = _checksum(header.dumps(), payload)
    return header.dumps() + "\n" + armour(payload, VERSIONS[header.version]) + "\n"


def split_record(text: object, source: str, max_samples: int) -> "tuple[CompactHeader, bytes]":
    if not isinstance(text, str):
        raise RecordError("a record is text", None, source)
    if not text.isascii():
        bad = next(i for i, ch in enumerate(text) if ord(ch) > 127)
        raise RecordError(f"a compact record is ASCII; character {bad + 1} is not", None, source)
    lines = record_lines(text, source)
    header = parse_compact_header(lines[0], source, max_samples)      # an old format's reason comes first
    if len(lines) != 2:
        raise RecordError(f"a compact record has 2 lines, this one has {len(lines)}", None, source)
    payload = dearmour(lines[1], VERSIONS[header.version], header.payload_bytes, source)
    checksum = _checksum(lines[0], payload)
    if checksum != header.crc32:
        raise RecordError(f"record CRC-32 is {checksum:08x}, the header says {header.crc32:08x}: "
                          "the record is corrupted", None, source)
    return header, payload


def header_for(grid: Grid, mode: str, **fields: Any) -> CompactHeader:
    return CompactHeader(mode, grid.shape[0], grid.shape[1], grid.k1_mm, grid.k2_mm, 0, 0,
                         origin_mm=grid.origin_mm, pose=grid.pose, camera=grid.camera, **fields)
