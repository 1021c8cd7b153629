"""Record files: a record on disk, its JSON sidecar, and telling what a file holds.

``surfpatch encode`` writes ``RECORD`` and ``RECORD.json``; ``surfpatch decode``
reads them back.  Both go through these functions, so a Python user can do the
same without copying the command line::

    >>> save_record("scan.dct", record, codec, source="scan.png", origin_mm=grid.origin_mm, pose=grid.pose)
    >>> grid = load_record("scan.dct")

The sidecar is ``{"codec": <codec config>, "source", "origin_mm", "pose"}``, and
``"camera"`` for a pinhole frame (a paper record cannot hold it; a compact one also
carries it in its header).  A
compact record says everything about itself in its first line, so it needs no
sidecar; a paper record needs its transform from ``transform=``, the sidecar or its
suffix (``.dft``, ``.dct``, ``.dwt``), in that order.

A file that is not a record is refused with one line that says what it is instead:
empty, binary (a PNG or TIFF frame, say), larger than :data:`MAX_RECORD_BYTES`, a
compact record of a format this version does not read, or text that is neither kind.
"""

import json
from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import Any

from .camera import Camera
from .codecs import Codec, record_codec, registered_codecs
from .errors import InputError, RecordError
from .grid import Grid
from .hints import FloatArray
from .names import COMPACT_SUFFIX, RECORD_SUFFIXES

__all__ = ["MAX_RECORD_BYTES", "RECORD_SUFFIXES", "COMPACT_SUFFIX", "sidecar_path", "save_record", "record_text",
           "read_record_text", "load_record", "decode_record_text"]

#: A paper record of a 640 x 480 frame is about 2.3 MB; nothing sane is 50 times that.
MAX_RECORD_BYTES = 128 * 2 ** 20
_MAGIC = {b"\x89PNG": "a PNG image", b"II*\x00": "a TIFF image", b"MM\x00*": "a TIFF image",
          b"\x93NUMPY": "a NumPy array", b"PK\x03\x04": "a zip archive (.npz?)", b"ply\n": "a PLY file",
          b"ply\r\n": "a PLY file"}


def sidecar_path(record_path: "str | PathLike[str]") -> Path:
    """``RECORD.json``, the sidecar beside ``record_path``."""
    return Path(f"{record_path}.json")


def save_record(path: "str | PathLike[str]", record: str, codec: "Codec | dict[str, Any]", *,
                source: object = None, origin_mm: "Sequence[float]" = (0.0, 0.0),
                pose: "Sequence[Sequence[float]] | FloatArray | None" = None,
                camera: "Camera | None" = None) -> None:
    """Write record text to ``path`` and its sidecar (``codec``: the codec object or
    its config) beside it."""
    config = codec.get_config() if isinstance(codec, Codec) else dict(codec)
    path = Path(path)
    path.write_text(record)
    sidecar: "dict[str, Any]" = {"codec": config, "source": None if source is None else str(source),
               "origin_mm": [float(v) for v in origin_mm],
               "pose": None if pose is None else [[float(v) for v in row] for row in pose]}
    if camera is not None:
        sidecar["camera"] = camera.get_config()       # a paper record cannot hold it
    sidecar_path(path).write_text(json.dumps(sidecar, indent=2) + "\n")


def read_record_text(path: "str | PathLike[str]") -> str:
    """The text of a record file, refused with one line when it cannot be one."""
    path = Path(path)
    if path.is_dir():
        raise RecordError("is a folder, not a record", None, str(path))
    if not path.is_file():
        raise RecordError("no such file" if not path.exists() else "not a regular file", None, str(path))
    if path.stat().st_size > MAX_RECORD_BYTES:
        raise RecordError(f"larger than the {MAX_RECORD_BYTES // 2 ** 20} MiB a record may be", None, str(path))
    return record_text(path.read_bytes(), str(path))


def record_text(data: bytes, source: str, what: str = "file") -> str:
    """The text of a record's bytes (a file's, or a pipe's, at most
    MAX_RECORD_BYTES + 1 of them read), refused with one line when it cannot be one."""
    if len(data) > MAX_RECORD_BYTES:
        raise RecordError(f"larger than the {MAX_RECORD_BYTES // 2 ** 20} MiB a record may be", None, source)
    if not data:
        raise RecordError(f"empty {what}, not a record", None, source)
    for magic, what in _MAGIC.items():
        if data.startswith(magic):
            raise RecordError(f"{what}, not a record (encode it first: surfpatch encode)", None, source)
    try:
        return data.decode("ascii")
    except UnicodeDecodeError as exc:
        raise RecordError(f"not ASCII text (byte {exc.start}), so not a record", None, source) from None


def _read_sidecar(record_path: "str | PathLike[str]") -> "tuple[dict[str, Any], tuple[float, ...], Any, Camera | None] | None":
    """(codec config, origin_mm, pose, camera) from the sidecar, or None when there is none."""
    path = sidecar_path(record_path)
    if not path.is_file():
        return None
    try:
        sidecar = json.loads(path.read_text())
        config = sidecar["codec"]
        codec_id = config["id"]
        origin = tuple(float(v) for v in (sidecar.get("origin_mm") or (0.0, 0.0)))
        pose = sidecar.get("pose")
        if not isinstance(codec_id, str) or len(origin) != 2:
            raise ValueError("codec id or origin_mm malformed")
        camera = None if sidecar.get("camera") is None else Camera.from_config(sidecar["camera"])
    except (ValueError, KeyError, TypeError, InputError) as exc:
        raise RecordError(f"not a surfpatch sidecar ({exc})", None, str(path)) from None
    return config, origin, pose, camera


def load_record(path: "str | PathLike[str]", transform: "str | None" = None,
                max_samples: "int | None" = None) -> Grid:
    """The :class:`~surfpatch.codec.Grid` a record file decodes to, in the input's own
    coordinates when its sidecar says where the patch was.

    The codec that claims the record's first line decodes it (the registry:
    :func:`~.codecs.record_codec`), told its sidecar's config, the file's name and
    ``transform`` (a paper record's transform, when neither the sidecar nor the
    suffix names it; it must agree with them when they do)."""
    source = str(path)
    text = read_record_text(path)
    sidecar = _read_sidecar(path)
    return decode_record_text(text, source, transform, max_samples, sidecar, Path(path).name)


def decode_record_text(text: str, source: str, transform: "str | None" = None, max_samples: "int | None" = None,
                       sidecar: "Any" = None, name: str = "") -> Grid:
    """The :class:`~surfpatch.codec.Grid` of a record's text from anywhere (a pipe: no
    sidecar, no file name, so a paper record needs ``transform``), as :func:`load_record`."""
    from .records import MAX_SAMPLES
    limit = MAX_SAMPLES if max_samples is None else max_samples
    reader = record_codec(text, source)
    config = sidecar[0] if sidecar else None
    if config is not None and not issubclass(registered_codecs().get(config["id"], type(None)), reader):
        raise RecordError(f"its sidecar {sidecar_path(source).name} describes a {config['id']} record, but this is "
                          f"a {reader.kind} one ({reader.header_help})", None, source)
    codec = reader.for_record(text, source, config=config, name=name, transform=transform)
    grid = codec.decode(text, source, max_samples=limit)
    if sidecar is not None and not reader.header_places:
        grid = grid.replace(origin_mm=sidecar[1], pose=grid.pose if sidecar[2] is None else sidecar[2],
                            camera=sidecar[3])
    return grid
