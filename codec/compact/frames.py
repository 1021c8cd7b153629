"""One compact frame: :func:`encode_compact` and :func:`decode_compact`."""

import numpy as np

from ..errors import RecordError
from ..grid import Grid
from ..hints import FloatArray
from ..params import CODEC_PARAMS
from ..records import MAX_SAMPLES
from .bound import MAX_DEPTH_MM, check_effort, decode_bound, encode_bound
from .header import VERSION, CompactHeader, split_record
from .transform import decode_transform, encode_transform

__all__ = ["encode_compact", "decode_compact"]


def encode_compact(grid: Grid, max_error_mm: float = 0.0, relative_error: float = 0.0, transform: "str | None" = None,
                   q: int = 100, precision: "int | None" = None, effort: str = "fast", version: int = VERSION) -> str:
    """Compact record text of ``grid``: error-bounded, or with ``transform`` the
    paper's transform with entropy-coded coefficients.

    ``effort`` (bound mode): ``fast``, real-time, or ``max``, contexts learned for
    the frame (:mod:`.contexts`).  ``version``: the format to write, 3 or (for
    readers that predate 3) 2, which has only effort fast."""
    effort, version = check_effort(effort, version)
    if transform is None:
        return encode_bound(grid, max_error_mm, relative_error, effort=effort, version=version)[0]
    CODEC_PARAMS["transform"].check(transform)
    return encode_transform(grid, transform, q, precision, version)


def decode_compact(text: str, source: str = "record", max_samples: int = MAX_SAMPLES,
                   reference: "FloatArray | None" = None) -> Grid:
    """Grid of a compact record; RecordError for anything malformed.

    A ``frame=delta`` record needs ``reference``, the previous decoded z array
    (use :class:`TemporalDecoder` for a stream, which keeps it for you).
    """
    header, payload = split_record(text, source, max_samples)
    return decode_parts(header, payload, reference, source)


def decode_parts(header: CompactHeader, payload: bytes, reference: "FloatArray | None", source: str,
                 reference_integral: bool = False) -> Grid:
    if header.mode == "bound":
        if header.frame == "delta" and reference is None:
            raise RecordError("a delta frame needs its reference frame", 1, source)
        z = decode_bound(header, payload, reference if header.frame == "delta" else None, source,
                          reference_integral)
    else:
        z = decode_transform(header, payload, source)
        if np.nanmax(np.abs(z), initial=0.0) > MAX_DEPTH_MM:      # (a re-sealed header's coefficients)
            raise RecordError(f"the record decodes to depths beyond {MAX_DEPTH_MM:g} mm", None, source)
    pose = np.eye(4) if header.pose is None else header.pose
    return Grid.decoded(z, header.k1_mm, header.k2_mm, header.origin_mm, pose, header.camera)
