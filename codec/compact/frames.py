"""One compact frame: :func:`encode_compact` and :func:`decode_compact`."""

import numpy as np

from ..errors import RecordError
from ..grid import Grid
from ..records import MAX_SAMPLES, TRANSFORMS
from .bound import MAX_DEPTH_MM, decode_bound, check_effort, encode_bound
from .header import VERSION, split_record
from .transform import decode_transform, encode_transform

__all__ = ["encode_compact", "decode_compact"]


def encode_compact(grid, max_error_mm=0.0, relative_error=0.0, transform=None, q=100, precision=None,
                   effort="fast", version=VERSION):
    """Compact record text of ``grid``: error-bounded, or with ``transform`` the
    paper's transform with entropy-coded coefficients.

    ``effort`` (bound mode): ``fast``, real-time, or ``max``, contexts learned for
    the frame (:mod:`.contexts`).  ``version``: the format to write, 3 or (for
    readers that predate 3) 2, which has only effort fast."""
    effort, version = check_effort(effort, version)
    if transform is None:
        return encode_bound(grid, max_error_mm, relative_error, effort=effort, version=version)[0]
    if transform not in TRANSFORMS:
        raise ValueError(f"unknown transform {transform!r}: choose one of {', '.join(TRANSFORMS)}")
    return encode_transform(grid, transform, q, precision, version)


def decode_compact(text, source="record", max_samples=MAX_SAMPLES, reference=None):
    """Grid of a compact record; RecordError for anything malformed.

    A ``frame=delta`` record needs ``reference``, the previous decoded z array
    (use :class:`TemporalDecoder` for a stream, which keeps it for you).
    """
    header, payload = split_record(text, source, max_samples)
    return decode_parts(header, payload, reference, source)


def decode_parts(header, payload, reference, source, reference_integral=False):
    if header.mode == "bound":
        if header.frame == "delta" and reference is None:
            raise RecordError("a delta frame needs its reference frame", 1, source)
        z = decode_bound(header, payload, reference if header.frame == "delta" else None, source,
                          reference_integral)
    else:
        z = decode_transform(header, payload, source)
        if np.nanmax(np.abs(z), initial=0.0) > MAX_DEPTH_MM:      # (a re-sealed header's coefficients)
            raise RecordError(f"the record decodes to depths beyond {MAX_DEPTH_MM:g} mm", None, source)
    return Grid.decoded(z, header.k1_mm, header.k2_mm, header.origin_mm, header.pose, header.camera)
