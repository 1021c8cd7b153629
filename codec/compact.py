"""The compact profile: error-bounded, entropy-coded records that stay ASCII.

A compact record is two lines of text::

    surfpatch-compact/2 mode=bound shape=480x640 k1=1.0 k2=1.0 max_error=1.0 relative_error=0.0 unit=1.0 frame=key bytes=35382 crc32=939c9678
    <payload: the binary payload in RFC 1924 base 85>

The first line names the format and version and every codec setting; ``bytes`` is
the length of the binary payload and ``crc32`` the CRC-32 of the header line before
it followed by the payload, so a truncated or corrupted record (settings included)
is rejected, never decoded to a wrong grid.  Optional header words
are ``origin=x,y`` and ``pose=<16 numbers>`` (only when not the defaults) and, for a
temporal frame, ``frame=delta ref=<crc32 of the reference frame's payload>``.

**Error-bounded mode** (``mode=bound``).  Every valid sample decodes within
``max(max_error, relative_error * |z|)`` millimetres of the input, by construction:

1. *Levels.*  The distinct input values (in integer ``unit``\\ s: 1 mm for integer-mm
   frames, ``max_error / 8`` otherwise) are covered greedily by the fewest
   reconstruction levels that keep every value within its bound, each at the
   count-weighted mean of the values it covers (more levels where the fewest would
   leave a larger RMSE than a uniform quantiser's: :func:`._walk.cover_levels`); each
   sample becomes the index of its nearest level.  With bound 0 the levels are the distinct
   values themselves, a per-frame dictionary: a Kinect frame has a few hundred.
2. *Walk* (:mod:`._walk`).  The index image is coded coarse to fine, like an
   integer lifting scheme without the update step: each step halves the stride along
   one axis, and each new sample is predicted from its two neighbours on the coarser
   lattice (their mean when both are valid, the valid one otherwise).  The mask is
   coded in the same walk, before the value: a sample's validity against what its
   neighbours foretell (exceptions where they agree are sent as gaps, the rest bit
   by bit).  Residuals are coded in contexts of how much the two neighbours differ
   and of the stride, so a flat wall and a depth edge get different models.  Every
   context depends only on the coarser lattice, so the decoder knows each sample's
   context when the walk reaches it and decodes its token there.
3. *Entropy coding* (:mod:`.entropy`).  The payload is two sections: the *head*
   (first sample and levels, mask exception gaps, the other mask flags), coded
   stream by stream, then the residuals in walk order.

Invalid samples stay invalid: the mask round-trips exactly.

**Temporal frames** (``frame=delta``): the same walk, but a sample that was valid in
the reference frame (the previous decoded frame of the same sensor) is predicted
from the reference value instead, in contexts of how far the reference is from the
spatial prediction; a sample's expected validity is the reference's.  A key frame
is sent every ``key_interval`` frames and whenever the stream cannot vouch for the
reference, so a lost record costs at most one group.

**Transform mode** (``mode=dft|dct|dwt``): the paper's per-row transforms, kept
coefficients and Q rule (:mod:`.quality`), with every coefficient quantised to the
same decimal the paper record prints (``precision``) and entropy-coded in contexts
of its frequency instead of written as text.  It decodes to exactly the grid the
paper record decodes to, at a fraction of the size.
"""

import functools
import threading
import zlib
from dataclasses import dataclass

import numpy as np

from .entropy import (MAX_MAGNITUDE, MAX_TOKENS, armour, dearmour, encode_section, join_sections, pack_streams,
                      read_section, split_sections, unpack_streams)
from .errors import InputError, RecordError
from .grid import Grid, fill_row_gaps, row_spans
from .quality import check_q, dct_kept, dft_kept, dft_terms, dwt_kept
from .records import MAX_SAMPLES, TRANSFORMS, record_lines, resolve_precision, row_coefficients, row_samples

__all__ = ["FORMAT", "CompactHeader", "encode_compact", "decode_compact", "parse_compact_header", "seal_record",
           "TemporalEncoder", "TemporalDecoder", "MAX_LEVELS", "warm_up"]

FORMAT = "surfpatch-compact/2"
#: Earlier compact formats, and why this version does not read them.
_RETIRED_FORMATS = {"surfpatch-compact/1": "the format of surfpatch 0.1 (residuals grouped by context, one rANS "
                                           "state), which this version no longer reads"}
MAX_LEVELS = 2 ** 24
_FLOAT_UNIT_FRACTION = 8       # a non-integer grid is counted in units of max_error / 8

# Context layout of a bound-mode payload.  Stride classes: 0 = neighbours 1 sample
# away, 1 = 2 samples, 2 = further.
_STRIDES = 3
_SPREAD = 11                   # residual classes by bit length of |a - b|, 0..10
_ONE_SIDED = _SPREAD           # only one neighbour valid
_NO_NEIGHBOUR = _SPREAD + 1
_SPATIAL = _SPREAD + 2         # residual contexts per stride class
_TEMPORAL = 11                 # temporal classes by bit length of |reference - spatial|
# The head section's streams.
_CTX_LEVELS = 0               # first sample and levels
_CTX_SURPRISES = 1            # gaps between mask exceptions where both neighbours agreed
_CTX_UNCERTAIN = 2            # the same exception flags, bit by bit, where they did not
_HEAD_CONTEXTS = 3


def _layout(delta):
    """(first spatial, first temporal context, number of contexts) of the residual section."""
    temporal = _SPATIAL * _STRIDES
    return 0, temporal, temporal + (_TEMPORAL * _STRIDES if delta else 0)


# --------------------------------------------------------------------------- header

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
    ref: int = None
    q: int = None
    precision: int = None
    origin_mm: tuple = (0.0, 0.0)
    pose: np.ndarray = None

    def dumps(self):
        words = [FORMAT, f"mode={self.mode}", f"shape={self.rows}x{self.cols}",
                 f"k1={self.k1_mm!r}", f"k2={self.k2_mm!r}"]
        if self.mode == "bound":
            words += [f"max_error={self.max_error_mm!r}", f"relative_error={self.relative_error!r}",
                      f"unit={self.unit_mm!r}", f"frame={self.frame}"]
            if self.frame == "delta":
                words.append(f"ref={self.ref:08x}")
        else:
            words += [f"q={self.q}", f"precision={self.precision}"]
        if tuple(self.origin_mm) != (0.0, 0.0):
            words.append("origin=" + ",".join(repr(float(v)) for v in self.origin_mm))
        if self.pose is not None and not np.array_equal(self.pose, np.eye(4)):
            words.append("pose=" + ",".join(repr(float(v)) for v in np.ravel(self.pose)))
        words += [f"bytes={self.payload_bytes}", f"crc32={self.crc32:08x}"]
        return " ".join(words)


def _positive(value, name, source):
    if not (np.isfinite(value) and value > 0):
        raise RecordError(f"header {name}={value!r} is not a positive number", 1, source)
    return value


def parse_compact_header(line, source="record", max_samples=MAX_SAMPLES):
    """The :class:`CompactHeader` of a compact record's first line."""
    words = line.split(" ")
    if words and words[0] in _RETIRED_FORMATS:
        raise RecordError(f"{words[0]} is {_RETIRED_FORMATS[words[0]]}: re-encode the frame with this version",
                          1, source)
    if words[0].startswith("surfpatch-compact/") and words[0] != FORMAT:
        raise RecordError(f"{words[0][:40]} is not a compact format this version reads (it reads {FORMAT}): "
                          "decode it with the surfpatch that wrote it", 1, source)
    if not words or words[0] != FORMAT:
        found = words[0][:40] if words and words[0] else "nothing"
        raise RecordError(f"not a compact record: expected {FORMAT!r} first, found {found!r}", 1, source)
    fields = {}
    for word in words[1:]:
        key, sep, value = word.partition("=")
        if not sep or not value or key in fields:
            raise RecordError(f"header word {word[:40]!r} is not a single key=value", 1, source)
        fields[key] = value

    def take(key, parse, default=None):
        if key not in fields:
            if default is not None:
                return default
            raise RecordError(f"header has no {key}=", 1, source)
        text = fields.pop(key)
        try:
            return parse(text)
        except (ValueError, OverflowError):
            raise RecordError(f"header {key}={text[:40]!r} is not valid", 1, source) from None

    def floats(text, count):
        values = tuple(float(v) for v in text.split(","))
        if len(values) != count or not all(np.isfinite(values)):
            raise ValueError(text)
        return values

    mode = take("mode", str)
    if mode not in ("bound",) + TRANSFORMS:
        raise RecordError(f"header mode={mode!r} is not one of bound, {', '.join(TRANSFORMS)}", 1, source)
    def shape(text):
        rows, cols = (int(v) for v in text.split("x"))      # anything but two numbers: ValueError
        return rows, cols

    rows, cols = take("shape", shape)
    if rows < 1 or cols < 1:
        raise RecordError(f"header shape={rows}x{cols} is empty", 1, source)
    if rows * cols > max_samples:
        raise RecordError(f"header shape={rows}x{cols} exceeds the {max_samples}-sample limit", 1, source)
    header = CompactHeader(mode, rows, cols, _positive(take("k1", float), "k1", source),
                           _positive(take("k2", float), "k2", source), 0, 0)
    if mode == "bound":
        header.max_error_mm = take("max_error", float)
        header.relative_error = take("relative_error", float)
        header.unit_mm = _positive(take("unit", float), "unit", source)
        if not (np.isfinite(header.max_error_mm) and header.max_error_mm >= 0
                and 0 <= header.relative_error < 1):
            raise RecordError("header max_error / relative_error out of range", 1, source)
        header.frame = take("frame", str)
        if header.frame not in ("key", "delta"):
            raise RecordError(f"header frame={header.frame!r} is not key or delta", 1, source)
        if header.frame == "delta":
            header.ref = take("ref", lambda t: int(t, 16))
    else:
        header.q = take("q", lambda t: check_q(int(t)))
        header.precision = take("precision", int)
        if not 0 <= header.precision <= 12:
            raise RecordError(f"header precision={header.precision} is not 0..12", 1, source)
    header.origin_mm = take("origin", lambda t: floats(t, 2), (0.0, 0.0))
    header.pose = take("pose", lambda t: np.array(floats(t, 16)).reshape(4, 4), np.eye(4))
    header.payload_bytes = take("bytes", int)
    header.crc32 = take("crc32", lambda t: int(t, 16))
    if fields:
        raise RecordError(f"header has unknown words: {', '.join(sorted(fields))}", 1, source)
    if not 0 < header.payload_bytes <= 16 * rows * cols + 4096:
        raise RecordError(f"header bytes={header.payload_bytes} is impossible for {rows}x{cols}", 1, source)
    return header


def _checksum(header_text, payload):
    """CRC-32 of the header line before its crc32 word, then the binary payload:
    a changed setting is caught as surely as a changed payload byte."""
    return zlib.crc32(payload, zlib.crc32(header_text.rsplit(" crc32=", 1)[0].encode("ascii")))


def seal_record(header, payload):
    """Record text of a header and its binary payload, with length and checksum set."""
    header.payload_bytes = len(payload)
    header.crc32 = 0
    header.crc32 = _checksum(header.dumps(), payload)
    return header.dumps() + "\n" + armour(payload) + "\n"


def _split(text, source, max_samples):
    if not isinstance(text, str):
        raise RecordError("a record is text", None, source)
    if not text.isascii():
        bad = next(i for i, ch in enumerate(text) if ord(ch) > 127)
        raise RecordError(f"a compact record is ASCII; character {bad + 1} is not", None, source)
    lines = record_lines(text, source)
    header = parse_compact_header(lines[0], source, max_samples)      # an old format's reason comes first
    if len(lines) != 2:
        raise RecordError(f"a compact record has 2 lines, this one has {len(lines)}", None, source)
    expected = header.payload_bytes + (header.payload_bytes + 3) // 4
    if len(lines[1]) != expected:
        raise RecordError(f"payload has {len(lines[1])} characters, the header's bytes={header.payload_bytes} "
                          f"needs {expected}: the record is truncated or padded", 2, source)
    payload = dearmour(lines[1], source)
    checksum = _checksum(lines[0], payload)
    if checksum != header.crc32:
        raise RecordError(f"record CRC-32 is {checksum:08x}, the header says {header.crc32:08x}: "
                          "the record is corrupted", None, source)
    return header, payload


_WORK = threading.local()


def _work(name, shape, dtype):
    """A work array kept for the next frame of the same shape (per thread): fresh
    memory is slow to touch the first time, and a stream's frames share a shape."""
    pool = _WORK.__dict__.setdefault("pool", {})
    key = (name, shape, np.dtype(dtype).str)
    if key not in pool:
        if len(pool) > 64:
            pool.clear()
        pool[key] = np.empty(shape, dtype)
    return pool[key]


# --------------------------------------------------------------------------- levels

def _merges(max_error_units, relative_error, half, top):
    """Whether a bound can put two distinct values (integer units, the largest
    ``top``) on one level; when it cannot, the levels are the values themselves."""
    return max_error_units - half >= 1 or relative_error * (float(top) - half) - half >= 1


def _cover(values, counts, max_error_units, relative_error, half):
    """Fewest levels with every value within its bound of one: greedy from the bottom,
    each level at the count-weighted mean of the values it covers.

    ``values`` are sorted distinct integers and ``counts`` how many samples take each
    (None when the bound merges no values).  The bound b(u) never grows faster than
    u, so the values a level L covers above it end where u - L > b(u), at
    max(L + b_min, (L - half (1 + R)) / (1 - R)) (:func:`._walk.cover_levels`).
    """
    from . import _walk
    if not _merges(max_error_units, relative_error, half, values[-1]):
        if values.size > MAX_LEVELS:
            raise InputError(f"the grid has {values.size} distinct values; a record holds at most {MAX_LEVELS} "
                             "levels: give a larger max error")
        return values.copy()
    levels = _walk.cover_levels(np.ascontiguousarray(values, np.int64), np.ascontiguousarray(counts, np.int64),
                                float(max_error_units), float(relative_error), float(half), MAX_LEVELS + 1)
    if len(levels) > MAX_LEVELS:
        raise InputError(f"the bound needs more than {MAX_LEVELS} levels over this grid's range")
    return levels


def _nearest(levels, units):
    """Index of the level nearest to each value (the lower one on a tie)."""
    index = np.searchsorted(levels, units)
    if levels.size == 1:
        return np.zeros_like(index)
    index = np.clip(index, 1, levels.size - 1)
    return np.where(np.abs(units - levels[index - 1]) <= np.abs(levels[index] - units), index - 1, index)


def _within_bound(decoded, values, max_error_mm, relative_error):
    return bool(np.all(np.abs(decoded - values) <= np.maximum(max_error_mm, relative_error * np.abs(values))))


_NO_TABLE = np.zeros(0, np.int32)
_REFERENCE_TABLE_SPAN = 1 << 20        # level ranges a delta frame's reference is mapped through by table


def _integer_levels(counts, low, max_error_mm, relative_error):
    """(levels, level index of every value low .. low + counts.size - 1) of an integer
    frame, from how many samples take each value (or just whether any does: a bool
    array, enough when the bound merges no values).  A sample's error is its value's,
    so the bound is checked once per value."""
    distinct = np.flatnonzero(counts)
    levels = _cover(distinct + low, counts[distinct], max_error_mm, relative_error, 0.0)
    table = _nearest(levels, np.arange(low, low + counts.size)).astype(np.int32)
    if not _within_bound(levels[table[distinct]], distinct + low, max_error_mm, relative_error):
        raise AssertionError("error bound could not be met; this is a bug")
    return levels, table


def _quantise(z, max_error_mm, relative_error):
    """(unit_mm, levels, image, valid, table, low) for a grid, with the bound checked.

    ``image`` (int32) holds each valid sample's level index, or, when ``table`` is
    not empty, its value: its level index is then ``table[value - low]``, which the
    walk looks up as it reaches the sample (:func:`._walk.encode_walk`; a separate
    pass cost a tenth of the encode).  The image and mask are this thread's work
    arrays: they hold until its next frame of the same shape."""
    from . import _walk
    z = np.ascontiguousarray(z, np.float64)
    valid, image = _work("valid", z.shape, bool), _work("image", z.shape, np.int32)
    count, fits, low, high = _walk.scan(z, valid, image)
    if count == 0:
        image[:] = 0
        return 1.0, np.zeros(1, np.int64), image, valid, _NO_TABLE, 0
    if fits:
        # Integer-mm frames (a depth camera's): a table over the value range instead
        # of sorting; the walk looks each sample's level up in it.
        low, span = int(low), int(high - low) + 1
        if _merges(max_error_mm, relative_error, 0.0, high):
            # The levels are placed by how many samples take each value.
            counts = _work("counts", _walk.TABLE_SPAN + 1, np.int64)
            counts[low:low + span] = 0
            _walk.count_values(image, counts)
        else:
            counts = _work("present", _walk.TABLE_SPAN + 1, bool)
            counts[low:low + span] = False
            _walk.mark_present(image, counts)
        levels, table = _integer_levels(counts[low:low + span], low, max_error_mm, relative_error)
        return 1.0, levels, image, valid, table, low
    integral, low, high = _walk.value_range(z, valid)
    if integral and high - low < 4 * count + 65536:
        low, span = int(low), int(high - low) + 1
        levels, table = _integer_levels(_walk.histogram(z, valid, low, span), low, max_error_mm, relative_error)
        _walk.assign_levels(z, valid, table, low, image)
        return 1.0, levels, image, valid, _NO_TABLE, 0
    values = z[valid]
    image[:] = 0
    if integral:
        unit, half = 1.0, 0.0
    elif max_error_mm > 0:
        unit, half = max_error_mm / _FLOAT_UNIT_FRACTION, 0.5
    else:
        raise InputError("lossless compact coding (max error 0) needs integer-mm samples; "
                         "this grid has fractional values: give a max error above 0")
    for attempt in range(3):
        units = np.rint(values / unit)
        if np.abs(units).max() >= MAX_MAGNITUDE / 4:
            raise InputError(f"z values up to {np.abs(values).max():.6g} mm are too large for a "
                             f"max error of {max_error_mm} mm")
        units = units.astype(np.int64)
        levels = _cover(*np.unique(units, return_counts=True), max_error_mm / unit, relative_error, half)
        index = _nearest(levels, units)
        if _within_bound(levels[index] * unit, values, max_error_mm, relative_error):
            image[valid] = index
            return unit, levels, image, valid, _NO_TABLE, 0
        unit *= 1 - 1e-6          # floating-point rounding at a bin edge: a hair finer
    raise AssertionError("error bound could not be met; this is a bug")


# --------------------------------------------------------------------------- pyramid

@functools.lru_cache(maxsize=32)
def _step_arrays(rows, cols):
    """(axis, half stride) of each step of the walk, coarse to fine: each step halves
    the stride along columns (axis 1), then along rows (axis 0)."""
    axes, halves = [], []
    stride = 1
    while stride < max(rows, cols):
        stride *= 2
    while stride >= 2:
        half = stride // 2
        if half < cols:
            axes.append(1)
            halves.append(half)
        if half < rows:
            axes.append(0)
            halves.append(half)
        stride = half
    return np.array(axes, np.int64), np.array(halves, np.int64)


def _rank_in_context(context, n_contexts):
    """Position of each element among the earlier elements of its own context."""
    counts = np.bincount(context, minlength=n_contexts)
    order = np.argsort(context.astype(np.uint16), kind="stable")     # a radix sort for 16-bit keys
    rank = np.empty_like(order)
    rank[order] = np.arange(context.size) - np.repeat(np.cumsum(counts) - counts, counts)
    return rank, counts


def _reference_arrays(reference):
    """The walks' reference arguments: None and None for a key frame (see :mod:`._walk`)."""
    if reference is None:
        return None, None
    ref_index, ref_valid = reference
    return np.ascontiguousarray(ref_index, np.int32), np.ascontiguousarray(ref_valid)


def _walk_encode(image, valid, table, low, reference=None):
    """(residual section bytes, mask exception gaps, uncertain mask flags) of an
    image from :func:`_quantise` (and its reference index image and mask, if delta).

    The walk writes each invalid sample's prediction into ``image`` (a copy would
    cost a pass over the frame) and each valid sample's level index: afterwards it
    is the index image, though only its valid samples mean anything."""
    from . import _walk
    residual_base, temporal_base, n_contexts = _layout(reference is not None)
    ref_index, ref_valid = _reference_arrays(reference)
    n = image.size
    symbols = _work("symbols", n, np.uint16)
    raw, nbits = _work("raw", n, np.int64), _work("nbits", n, np.uint8)
    exceptions, uncertain = _work("exceptions", n, np.int64), _work("uncertain", n, np.int64)
    histogram = np.zeros((n_contexts, MAX_TOKENS), np.int64)
    n_res, n_raw, n_exceptions, n_uncertain = _walk.encode_walk(
        image, valid, *_step_arrays(*image.shape), ref_index, ref_valid,
        residual_base, temporal_base, symbols, raw, nbits, histogram, exceptions, uncertain, table, low)
    section = encode_section(symbols, raw, nbits, n_res, n_raw, histogram, _work("words", n + 4, np.uint16))
    gaps = np.diff(exceptions[:n_exceptions], prepend=-1) - 1
    return section, gaps, uncertain[:n_uncertain]


def _walk_decode(section, gaps, bits, shape, first_value, first_valid, reference, levels, unit, source):
    """z in mm (NaN = invalid) of a residual section and the head's mask streams."""
    from . import _walk
    residual_base, temporal_base, n_contexts = _layout(reference is not None)
    rows, cols = shape
    if gaps.size > rows * cols or bits.size > rows * cols or np.any(gaps < 0) or np.any((bits != 0) & (bits != 1)):
        raise RecordError("the payload's mask is malformed", None, source)
    exceptions = np.cumsum(gaps + 1) - 1
    ref_index, ref_valid = _reference_arrays(reference)
    z = np.empty(shape)
    status = _walk.decode_walk(
        (rows, cols), int(first_value), bool(first_valid), *_step_arrays(rows, cols), exceptions, bits,
        ref_index, ref_valid, residual_base, temporal_base, levels, float(unit), section.counts,
        section.freq, section.cum, section.symbol, section.words, section.raw,
        _work("filled", shape, np.int32), _work("decoded valid", shape, bool), z)
    if status:
        raise RecordError(_DECODE_FAULTS[status], None, source)
    return z


_DECODE_FAULTS = {1: "the payload has fewer residuals than its mask needs",
                  2: "the payload's mask ends before the grid does",
                  3: "the payload has values left over after the last sample",
                  4: "the payload indexes a level it does not have",
                  5: "the payload's coded part is cut short",
                  6: "the payload's coded part is damaged",
                  7: "the payload's raw bits are cut short",
                  8: "the payload's raw bits are too long"}


# --------------------------------------------------------------------------- bound mode

def _level_stream(levels):
    steps = np.diff(levels)
    return np.concatenate([levels[:1], steps[:1], np.diff(steps)]) if levels.size > 1 else levels.copy()


def _levels_from_stream(stream, source):
    if stream.size == 0:
        raise RecordError("the payload has no levels", None, source)
    if stream.size == 1:
        return stream.copy()
    steps = np.cumsum(np.concatenate([stream[1:2], stream[2:]]))
    if np.any(steps <= 0):
        raise RecordError("the payload's levels are not increasing", None, source)
    return np.concatenate([stream[:1], stream[0] + np.cumsum(steps)])


def _bound_payload(image, valid, levels, table, low, reference=None):
    """Payload: the head section (first sample, levels, mask streams), then the
    residual section in walk order."""
    section, gaps, uncertain = _walk_encode(image, valid, table, low, reference)
    first = [int(valid[0, 0]), int(image[0, 0])]          # an index now (see _walk_encode)
    head = [np.concatenate([first, _level_stream(levels)]), gaps, uncertain]
    return join_sections([pack_streams(head), section])


def _bound_decode(header, payload, reference, source, reference_integral=False):
    delta = reference is not None
    rows, cols = header.rows, header.cols
    head_bytes, section_bytes = split_sections(payload, 2, source)
    head, gaps, bits = unpack_streams(head_bytes, _HEAD_CONTEXTS, 2 * rows * cols + MAX_LEVELS + 2, source)
    if head.size < 3 or head[0] not in (0, 1):
        raise RecordError("the payload's first sample is malformed", None, source)
    levels = _levels_from_stream(head[2:], source)
    section = read_section(section_bytes, _layout(delta)[2], rows * cols, source)
    ref = None
    if delta:
        ref = _reference_index(reference, levels, header.unit_mm, (rows, cols), source, reference_integral)
    return _walk_decode(section, gaps, bits, (rows, cols), int(head[1]), bool(head[0]), ref, levels,
                        header.unit_mm, source)


def _reference_index(reference_z, levels, unit, shape, source, integral=False):
    """Index of the current level nearest to each reference value (the lower one on
    a tie), and the reference mask.

    ``integral`` says the reference holds integers (it is a frame decoded in 1 mm
    units: the temporal coders know).  Then, in 1 mm units again, a table over the
    level range and a compiled pass (:func:`._walk.reference_index`) give the same
    indices as :func:`_nearest`, ten times faster; any other reference takes
    :func:`_nearest`."""
    from . import _walk
    if reference_z.shape != shape:
        raise RecordError(f"the reference frame is {reference_z.shape[0]}x{reference_z.shape[1]}, "
                          f"this frame {shape[0]}x{shape[1]}", 1, source)
    low, high = int(levels[0]), int(levels[-1])
    if integral and unit == 1.0 and high - low < _REFERENCE_TABLE_SPAN:
        table = _nearest(levels, np.arange(low, high + 1)).astype(np.int32)
        index, ref_valid = _work("ref index", shape, np.int32), _work("ref valid", shape, bool)
        _walk.reference_index(np.ascontiguousarray(reference_z, np.float64), float(low), table, index, ref_valid)
        return index, ref_valid
    ref_valid = ~np.isnan(reference_z)
    return _nearest(levels, np.where(ref_valid, reference_z, 0.0) / unit).astype(np.int32), ref_valid


def _check_bound(max_error_mm, relative_error):
    max_error_mm = float(max_error_mm)
    relative_error = float(relative_error)
    if not (np.isfinite(max_error_mm) and max_error_mm >= 0):
        raise ValueError(f"max error must be a number of millimetres >= 0, got {max_error_mm}")
    if not 0 <= relative_error < 1:
        raise ValueError(f"relative error must be in [0, 1), got {relative_error}")
    return max_error_mm, relative_error


def _header_for(grid, mode, **fields):
    return CompactHeader(mode, grid.shape[0], grid.shape[1], grid.k1_mm, grid.k2_mm, 0, 0,
                         origin_mm=grid.origin_mm, pose=grid.pose, **fields)


def _encode_bound(grid, max_error_mm, relative_error, reference=None, reference_crc=None, reconstruct=False,
                  reference_integral=False):
    """(record text, reconstructed z or None, payload CRC, unit) in bound mode."""
    max_error_mm, relative_error = _check_bound(max_error_mm, relative_error)
    unit, levels, image, valid, table, low = _quantise(grid.z_mm, max_error_mm, relative_error)
    header = _header_for(grid, "bound", max_error_mm=max_error_mm, relative_error=relative_error, unit_mm=unit)
    ref = None
    if reference is not None:
        ref = _reference_index(reference, levels, unit, grid.shape, "reference", reference_integral)
        header.frame, header.ref = "delta", reference_crc
    payload = _bound_payload(image, valid, levels, table, low, ref)
    z = None
    if reconstruct:
        from . import _walk
        z = np.empty(grid.shape)
        _walk.reconstruct(image, valid, levels, float(unit), z)
    return seal_record(header, payload), z, zlib.crc32(payload), unit


# --------------------------------------------------------------------------- transform mode

_FREQ_CLASSES = 12


def _coefficient_layout(transform, n, q):
    """(frequency, is_sine) of each stored coefficient of a row of n samples, in order."""
    if transform == "dct":
        k = np.arange(dct_kept(n, q))
        return k, np.zeros(k.size, bool)
    if transform == "dwt":
        k = np.arange(dwt_kept(n, q))
        return k, np.zeros(k.size, bool)
    m, kept = dft_terms(n), dft_kept(n, q)
    freq = np.concatenate([[0, n // 2], np.arange(1, m + 1), np.arange(1, kept + 1)])
    sine = np.concatenate([np.zeros(m + 2, bool), np.ones(kept, bool)])
    return freq, sine


def _coefficient_contexts(transform, lengths, q):
    parts = []
    for n in lengths.tolist():
        freq, sine = _coefficient_layout(transform, n, q)
        parts.append(3 + np.minimum(np.frexp(freq.astype(np.float64))[1], _FREQ_CLASSES - 1)
                     + _FREQ_CLASSES * sine)
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def _encode_transform(grid, transform, q, precision):
    q = check_q(q)
    precision = resolve_precision(transform, precision)
    z = fill_row_gaps(grid.z_mm)
    first, last = row_spans(~np.isnan(z))
    present = np.nonzero(first >= 0)[0]
    lengths = last[present] - first[present] + 1
    scale = 10.0 ** precision
    rows_units = [None] * present.size
    for n in np.unique(lengths):
        members = np.nonzero(lengths == n)[0]
        rows = present[members]
        segments = z[rows[:, None], first[rows, None] + np.arange(n)]
        units = np.rint(row_coefficients(transform, segments, q) * scale)
        if units.size and np.abs(units).max() >= MAX_MAGNITUDE:
            raise InputError(f"coefficients too large for {precision} decimals")
        for i, row_units in zip(members.tolist(), units.astype(np.int64)):
            rows_units[i] = row_units
    coefficients = np.concatenate(rows_units) if rows_units else np.zeros(0, np.int64)
    contexts = _coefficient_contexts(transform, lengths, q)
    # The first coefficient of each row (its mean, in effect) is sent as the change
    # from the row before.
    starts = np.concatenate([[0], np.cumsum([r.size for r in rows_units])[:-1]]).astype(np.int64)
    if starts.size:
        coefficients[starts] = np.diff(coefficients[starts], prepend=0)
    n_contexts = 3 + 2 * _FREQ_CLASSES
    order = np.argsort(contexts, kind="stable")
    counts = np.bincount(contexts, minlength=n_contexts)
    streams = np.split(coefficients[order], np.cumsum(counts)[:-1])
    v1 = np.where(first >= 0, first + 1, 0)
    streams[0] = np.diff(v1, prepend=0)
    streams[1] = np.diff(lengths, prepend=0)
    streams[2] = np.zeros(0, np.int64)
    payload = pack_streams(streams)
    header = _header_for(grid, transform, q=q, precision=precision)
    return seal_record(header, payload)


def _decode_transform(header, payload, source):
    rows, cols = header.rows, header.cols
    n_contexts = 3 + 2 * _FREQ_CLASSES
    streams = unpack_streams(payload, n_contexts, 4 * rows * cols + 2 * rows, source)
    if streams[0].size != rows:
        raise RecordError(f"the payload has {streams[0].size} row spans for {rows} rows", None, source)
    v1 = np.cumsum(streams[0])
    present = np.nonzero(v1 != 0)[0]
    if streams[1].size != present.size:
        raise RecordError("the payload's row lengths do not match its spans", None, source)
    lengths = np.cumsum(streams[1])
    first = v1[present] - 1
    if np.any(first < 0) or np.any(lengths < 1) or np.any(first + lengths > cols):
        raise RecordError(f"the payload has a row span outside 1..{cols}", None, source)
    contexts = _coefficient_contexts(header.mode, lengths, header.q)
    counts = np.bincount(contexts, minlength=n_contexts)
    if any(streams[c].size != counts[c] for c in range(3, n_contexts)):
        raise RecordError("the payload's coefficient counts do not match its row spans", None, source)
    rank, _ = _rank_in_context(contexts, n_contexts)
    offsets = np.concatenate([[0], np.cumsum([s.size for s in streams[3:]])[:-1]])
    flat = np.concatenate(streams[3:]) if contexts.size else np.zeros(0, np.int64)
    coefficients = flat[offsets[contexts - 3] + rank] if contexts.size else flat
    sizes = np.array([_coefficient_layout(header.mode, n, header.q)[0].size for n in lengths.tolist()], np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    if starts.size:
        coefficients[starts] = np.cumsum(coefficients[starts])
    values = coefficients / 10.0 ** header.precision
    z = np.full((rows, cols), np.nan)
    for n in np.unique(lengths):
        members = np.nonzero(lengths == n)[0]
        block = np.stack([values[starts[i]:starts[i] + sizes[i]] for i in members.tolist()])
        segments = row_samples(header.mode, block, int(n))
        if not np.all(np.isfinite(segments)):
            raise RecordError("coefficients overflow: a decoded row is not finite", None, source)
        rows_here = present[members]
        z[rows_here[:, None], first[members, None] + np.arange(n)] = segments
    return z


# --------------------------------------------------------------------------- API

def encode_compact(grid, max_error_mm=0.0, relative_error=0.0, transform=None, q=100, precision=None):
    """Compact record text of ``grid``: error-bounded, or with ``transform`` the
    paper's transform with entropy-coded coefficients."""
    if transform is None:
        return _encode_bound(grid, max_error_mm, relative_error)[0]
    if transform not in TRANSFORMS:
        raise ValueError(f"unknown transform {transform!r}: choose one of {', '.join(TRANSFORMS)}")
    return _encode_transform(grid, transform, q, precision)


def decode_compact(text, source="record", max_samples=MAX_SAMPLES, reference=None):
    """Grid of a compact record; RecordError for anything malformed.

    A ``frame=delta`` record needs ``reference``, the previous decoded z array
    (use :class:`TemporalDecoder` for a stream, which keeps it for you).
    """
    header, payload = _split(text, source, max_samples)
    return _decode(header, payload, reference, source)


def _decode(header, payload, reference, source, reference_integral=False):
    if header.mode == "bound":
        if header.frame == "delta" and reference is None:
            raise RecordError("a delta frame needs its reference frame", 1, source)
        z = _bound_decode(header, payload, reference if header.frame == "delta" else None, source,
                          reference_integral)
    else:
        z = _decode_transform(header, payload, source)
    return Grid.decoded(z, header.k1_mm, header.k2_mm, header.origin_mm, header.pose)


def warm_up():
    """Load (or, the first time, compile: several seconds) the compiled kernels, so
    the first real frame is not the slow one.  The daemons call it before READY."""
    grid = Grid(np.array([[500.0, 501.0, np.nan], [502.0, 503.0, 504.0]]))
    encoder, decoder = TemporalEncoder(1.0, key_interval=2), TemporalDecoder()
    for _ in range(2):
        decoder.decode(encoder.encode(grid))


class TemporalEncoder:
    """Bound-mode frames of one sensor, each coded against the previous one.

    A key frame starts every ``key_interval`` frames, after :meth:`reset` (call it on
    a sequence gap) and whenever the shape or pitch changes.  A delta frame larger
    than the group's key frame (the scene moved) is coded as a key frame too, and the
    smaller of the two is sent.  After a delta frame loses that way, the next 1, then
    2, 4, ... frames (at most ``key_interval``) are key frames without a delta try, so
    a scene that keeps moving costs one coding per frame instead of two; a delta frame
    that wins resets the wait to 1.
    """

    def __init__(self, max_error_mm=0.0, relative_error=0.0, key_interval=30):
        self.max_error_mm, self.relative_error = _check_bound(max_error_mm, relative_error)
        if int(key_interval) < 1:
            raise ValueError(f"key interval must be at least 1 frame, got {key_interval}")
        self.key_interval = int(key_interval)
        self.reset()

    def reset(self):
        self._reference = None
        self._since_key = 0
        self._key_bytes = 0
        self._skip = 0              # key frames still to send before the next delta try
        self._wait = 1              # key frames to send after the next lost delta try

    def encode(self, grid):
        """Record text of the next frame."""
        ref = self._reference
        usable = (ref is not None and self._since_key < self.key_interval
                  and ref[0].shape == grid.shape and ref[2] == (grid.k1_mm, grid.k2_mm))
        if usable and self._skip:
            self._skip -= 1
            usable = False
        text = None
        if usable:
            text, z, crc, unit = _encode_bound(grid, self.max_error_mm, self.relative_error, ref[0], ref[1], True,
                                               ref[3])
            if len(text) > self._key_bytes:
                # Bigger than the last key frame (the scene moved): see if a key frame is smaller.
                key = _encode_bound(grid, self.max_error_mm, self.relative_error, reconstruct=True)
                if len(key[0]) <= len(text):
                    text, z, crc, unit = key
                    usable = False
                    self._skip, self._wait = self._wait, min(2 * self._wait, self.key_interval)
            if usable:
                self._wait = 1
        if text is None:
            text, z, crc, unit = _encode_bound(grid, self.max_error_mm, self.relative_error, reconstruct=True)
        if usable:
            self._since_key += 1
        else:
            self._since_key, self._key_bytes = 1, len(text)
        self._reference = (z, crc, (grid.k1_mm, grid.k2_mm), unit == 1.0)   # 1 mm units: integer values
        return text


class TemporalDecoder:
    """Decodes one sensor's stream of compact records, keeping the reference frame.

    A delta frame whose reference is not the last frame decoded (a record was lost)
    raises RecordError; decoding resumes at the next key frame.
    """

    def __init__(self, max_samples=MAX_SAMPLES):
        self.max_samples = max_samples
        self.reset()

    def reset(self):
        self._reference = None

    def decode(self, text, source="record"):
        try:
            header, payload = _split(text, source, self.max_samples)
            reference, integral = None, False
            if header.mode == "bound" and header.frame == "delta":
                if self._reference is None or self._reference[1] != header.ref:
                    raise RecordError(f"delta frame against reference {header.ref:08x}, which was not the last "
                                      "frame decoded (a record was lost): waiting for the next key frame",
                                      1, source)
                reference, integral = self._reference[0], self._reference[2]
            grid = _decode(header, payload, reference, source, integral)
        except RecordError:
            self._reference = None
            raise
        # A bound-mode frame in 1 mm units decodes to integers, which lets the next
        # delta frame map its reference by table (see _reference_index).
        self._reference = (grid.z_mm, zlib.crc32(payload), header.mode == "bound" and header.unit_mm == 1.0)
        return grid
