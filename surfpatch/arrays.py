"""The compact profile as an array codec, in imagecodecs' style: arrays in, bytes out.

::

    >>> data = compact_encode(depth_uint16, max_error=1.0)     # bytes: the ASCII record
    >>> compact_check(data)
    True
    >>> z = compact_decode(data)                               # float64 mm, NaN = invalid
    >>> compact_decode(data, out=np.empty_like(depth_uint16))  # uint16 mm, 0 = invalid

An array is one depth frame: (H, W), or (1, H, W) (a chunk of a stack of frames).
``uint16`` counts mm with 0 invalid, as a depth camera sends it, and is coded as the
integers it is; a float array counts mm with NaN (or an infinity) invalid.  Every valid
sample decodes within ``max(max_error, relative_error * z)`` of its value and the
invalid set comes back exactly.  Decoding into a uint16 ``out`` writes whole mm and 0
for invalid samples: an integer frame's levels are whole mm, so that costs no error.
The numcodecs and zarr codecs (:mod:`surfpatch.storage`) are built on these three.
"""

import numpy as np

__all__ = ["compact_encode", "compact_decode", "compact_check", "frame_of", "store_settings", "STORE_SETTINGS",
           "MAX_SAMPLES"]

#: The compact codec's settings a chunk store's config holds (numcodecs', zarr's), by
#: their Python names (:attr:`surfpatch.codec.params.Param.key`).
STORE_SETTINGS = ("max_error", "relative_error", "effort")


def store_settings(owner, **given):
    """The settings of a numcodecs or zarr config, each checked by the codec's
    declaration of it (:data:`surfpatch.codec.params.CODEC_PARAMS`, the check every front
    door shares) and the rest at their defaults; ``owner`` names the codec in errors."""
    from surfpatch.codec.params import CODEC_PARAMS
    params = {p.key: p for p in CODEC_PARAMS.values() if p.key in STORE_SETTINGS}
    unknown = sorted(set(given) - set(params))
    if unknown:
        raise TypeError(f"{owner} has no setting {unknown[0]!r}: its settings are {', '.join(STORE_SETTINGS)}")
    return {key: params[key].check(given.get(key, params[key].default), f"{owner} {key}") for key in STORE_SETTINGS}


def frame_of(array):
    """The (H, W) frame of an (H, W) or (1, H, W) array; ValueError for any other shape."""
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 2:
        raise ValueError(f"a compact record holds one depth frame, (H, W) or (1, H, W); got shape {array.shape}: "
                         "chunk a stack of frames one frame deep")
    return array


def compact_encode(array, max_error=0.0, relative_error=0.0, pitch_mm=(1.0, 1.0), camera=None, effort="fast"):
    """The compact record (ASCII bytes) of one depth frame; ``effort`` is ``fast``
    (real-time) or ``max`` (smaller, slower to encode)."""
    from surfpatch.codec import CompactCodec, Grid
    grid = Grid.of_frame(frame_of(array), *pitch_mm, camera=camera)
    return CompactCodec(max_error, relative_error, effort=effort).encode(grid).encode("ascii")


#: The most samples a chunk decodes to without an ``out`` that says its size (the
#: receiver's default budget): a 230-byte chunk declaring 8192 x 8192 took 1.3 GB.
MAX_SAMPLES = 1 << 24


def compact_decode(data, out=None, dtype=None, max_samples=MAX_SAMPLES):
    """The frame of a compact record: float64 mm with NaN; or of ``dtype``; or written
    into ``out`` (uint16: 0 = invalid; float: NaN) of the frame's size, which is
    returned.  What the record declares is held to ``out``'s size, or to
    ``max_samples``, before anything is decoded (ValueError)."""
    from surfpatch.codec import RecordError, record_codec
    try:
        text = bytes(data).decode("ascii")
    except UnicodeDecodeError:
        raise RecordError("a compact record is ASCII; these bytes are not", None, "array") from None
    reader = record_codec(text, "array")                  # the registry: the codec that claims the record
    if reader.kind != "compact":
        raise RecordError(f"a chunk holds a compact record, and this is a {reader.kind} one", None, "array")
    rows, cols = reader.declared_shape(text.split("\n", 1)[0], "array")
    limit = np.asarray(out).size if out is not None else max_samples
    if rows * cols > limit or (out is not None and rows * cols != limit):
        raise ValueError(f"the chunk's record declares {rows} x {cols} samples; "
                         + (f"out holds {limit}" if out is not None else f"more than the {limit} allowed"))
    z = reader.for_record(text, "array").decode(text, "array", max_samples=limit).z_mm
    if out is None and dtype is None:
        return z
    if out is None:
        out = np.empty(z.shape, dtype)
    target = np.asarray(out)
    if target.size != z.size:
        raise ValueError(f"out holds {target.size} samples, the record {z.shape[0]} x {z.shape[1]}")
    view = target.reshape(z.shape)
    if target.dtype == np.uint16:
        valid = ~np.isnan(z)
        if np.any(valid & ((z < 1) | (z > 65535))):
            raise ValueError("the record has depths outside 1..65535 mm: decode into a float array")
        view[...] = np.where(valid, np.rint(z), 0)
    elif target.dtype.kind == "f":
        view[...] = z
    else:
        raise ValueError(f"out must be uint16 or float, got {target.dtype}")
    return out


def compact_check(data):
    """Whether ``data`` begins as a compact record does (its format word)."""
    from surfpatch.codec.names import COMPACT_FORMAT_PREFIX
    head = bytes(memoryview(data)[:len(COMPACT_FORMAT_PREFIX) + 8])
    return head.startswith(COMPACT_FORMAT_PREFIX.encode("ascii"))
