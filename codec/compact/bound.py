"""Error-bounded mode (``mode=bound``): the coarse-to-fine walk over level indices.

The index image is coded coarse to fine (:mod:`.kernels.walk`); the payload is the head
section (first sample, levels, mask streams), at effort max the context tree
(:mod:`.contexts`), and then the residual section in walk order (:mod:`..entropy`).
A delta frame predicts from its reference frame.
"""

import functools
import zlib

import numpy as np

from .kernels import quantiser, walk
from .entropy import (MAX_TOKENS, Section, encode_section, join_sections, pack_streams, read_section, split_sections,
                       unpack_streams)
from ..errors import InputError, RecordError
from ..grid import Grid
from ..hints import BoolArray, FloatArray, IntArray
from ..params import CODEC_PARAMS
from .contexts import learn_contexts, read_contexts
from .header import VERSION, VERSIONS, CompactHeader, header_for, seal_record
from .levels import REFERENCE_TABLE_SPAN, MAX_LEVELS, nearest_level, quantise, work_array

#: A delta frame's reference as the walks take it: each sample's nearest level index, and its mask.
Reference = tuple[IntArray, BoolArray]

# The head section's streams.
_CTX_LEVELS = 0               # first sample and levels
_CTX_SURPRISES = 1            # gaps between mask exceptions where both neighbours agreed (in format
                              # 3 as the signed value whose zigzag is the gap: see _gap_stream)
_CTX_UNCERTAIN = 2            # the same exception flags, bit by bit, where they did not: one
                              # stream in format 2, one per walk.FLAG_CONTEXTS context in 3


def _gap_stream(gaps: IntArray, version: int) -> IntArray:
    """The head's stream of mask exception gaps.  A stream is of signed values, each
    zigzagged to a token; a gap is never negative, so format 3 sends the value whose
    zigzag is the gap, and a large gap loses no raw bit to a sign it cannot have."""
    if version < 3:
        return gaps
    return np.where(gaps & 1, -((gaps + 1) >> 1), gaps >> 1)


def _gaps_of(stream: IntArray, version: int) -> IntArray:
    """The gaps of a head's gap stream (:func:`_gap_stream` undone)."""
    if version < 3:
        return stream
    return (stream << 1) ^ (stream >> 63)


def _flag_streams(uncertain: IntArray, version: int) -> "list[IntArray]":
    """The head's streams of uncertain mask flags (the walk's flag + 2 x context)."""
    if version < 3:
        return [uncertain & 1]
    contexts = (uncertain >> 1).astype(np.uint8)          # 8-bit keys: numpy's stable sort is a radix sort
    counts = np.bincount(contexts, minlength=walk.FLAG_CONTEXTS)
    ordered = (uncertain & 1)[np.argsort(contexts, kind="stable")]
    return np.split(ordered, np.cumsum(counts)[:-1])


@functools.lru_cache(maxsize=32)
def step_arrays(rows: int, cols: int) -> "tuple[IntArray, IntArray]":
    """(axis, half stride) of each step of the walk, coarse to fine: each step halves
    the stride along columns (axis 1), then along rows (axis 0)."""
    axes: "list[int]" = []
    halves: "list[int]" = []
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


def rank_in_context(context: IntArray, n_contexts: int) -> "tuple[IntArray, IntArray]":
    """Position of each element among the earlier elements of its own context."""
    counts = np.bincount(context, minlength=n_contexts)
    order = np.argsort(context.astype(np.uint16), kind="stable")     # a radix sort for 16-bit keys
    rank = np.empty_like(order)
    rank[order] = np.arange(context.size) - np.repeat(np.cumsum(counts) - counts, counts)
    return rank, counts


def _reference_arrays(reference: "Reference | None") -> "tuple[IntArray, BoolArray] | tuple[None, None]":
    """The walks' reference arguments: None and None for a key frame (see :mod:`.kernels.walk`)."""
    if reference is None:
        return None, None
    ref_index, ref_valid = reference
    return np.ascontiguousarray(ref_index, np.int32), np.ascontiguousarray(ref_valid)


def _walk_encode(image: IntArray, valid: BoolArray, table: IntArray, low: int,
                 reference: "Reference | None" = None, learned: bool = False,
                 version: int = VERSION) -> "tuple[list[bytes], IntArray, IntArray]":
    """(residual sections, mask exception gaps, uncertain mask flags) of an image
    from :func:`quantise` (and its reference index image and mask, if delta): the
    residual section, after the context tree's with ``learned`` contexts (effort max).

    The walk writes each invalid sample's prediction into ``image`` (a copy would
    cost a pass over the frame) and each valid sample's level index: afterwards it
    is the index image, though only its valid samples mean anything."""
    residual_base, temporal_base, n_contexts = walk.layout(reference is not None)
    ref_index, ref_valid = _reference_arrays(reference)
    n = image.size
    symbols = work_array("symbols", n, np.uint16)
    raw, nbits = work_array("raw", n, np.int64), work_array("nbits", n, np.uint8)
    exceptions, uncertain = work_array("exceptions", n, np.int64), work_array("uncertain", n, np.int64)
    histogram = np.zeros((n_contexts, MAX_TOKENS), np.int64)
    tokens, cells = (work_array("tokens", image.shape, np.uint8), work_array("cells", n, np.uint32)) if learned else (None, None)
    n_res, n_raw, n_exceptions, n_uncertain = walk.encode_walk(
        image, valid, *step_arrays(*image.shape), ref_index, ref_valid,
        residual_base, temporal_base, symbols, raw, nbits, histogram, exceptions, uncertain, table, low,
        tokens, cells)
    sections: "list[bytes]" = []
    if learned:
        assert cells is not None                          # made above for a learned walk
        tree, cell_contexts, n_contexts = learn_contexts(cells[:n_res], symbols[:n_res])
        symbols[:n_res] += (cell_contexts[cells[:n_res]] * MAX_TOKENS).astype(np.uint16)
        histogram = np.bincount(symbols[:n_res], minlength=n_contexts * MAX_TOKENS).reshape(n_contexts, MAX_TOKENS)
        sections.append(tree)
    sections.append(encode_section(symbols, raw, nbits, n_res, n_raw, histogram, work_array("words", n + 4, np.uint16),
                                   total_only=version >= 3))
    gaps = np.diff(exceptions[:n_exceptions], prepend=-1) - 1
    return sections, gaps, uncertain[:n_uncertain]


def _walk_decode(section: Section, gaps: IntArray, flag_streams: "list[IntArray]", shape: "tuple[int, int]",
                 first_value: int, first_valid: bool, reference: "Reference | None", levels: IntArray, unit: float,
                 source: str, cell_contexts: "IntArray | None" = None) -> FloatArray:
    """z in mm (NaN = invalid) of a residual section and the head's mask streams;
    ``cell_contexts`` is the context of every cell with learned contexts."""
    residual_base, temporal_base, _ = walk.layout(reference is not None)
    rows, cols = shape
    bits = np.concatenate(flag_streams)
    flag_starts = np.concatenate([[0], np.cumsum([len(f) for f in flag_streams])]).astype(np.int64)
    if gaps.size > rows * cols or bits.size > rows * cols or np.any(gaps < 0) or np.any((bits != 0) & (bits != 1)):
        raise RecordError("the payload's mask is malformed", None, source)
    exceptions = np.cumsum(gaps + 1) - 1
    ref_index, ref_valid = _reference_arrays(reference)
    z = np.empty(shape)
    status = walk.decode_walk(
        (rows, cols), int(first_value), bool(first_valid), *step_arrays(rows, cols), exceptions, bits, flag_starts,
        ref_index, ref_valid, residual_base, temporal_base, levels, float(unit), section.counts,
        section.freq, section.cum, section.symbol, section.words, section.raw,
        work_array("filled", shape, np.int32), work_array("decoded valid", shape, bool), z,
        None if cell_contexts is None else work_array("decoded tokens", shape, np.uint8), cell_contexts)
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


def _level_stream(levels: IntArray) -> IntArray:
    steps = np.diff(levels)
    return np.concatenate([levels[:1], steps[:1], np.diff(steps)]) if levels.size > 1 else levels.copy()


def _levels_from_stream(stream: IntArray, source: str) -> IntArray:
    if stream.size == 0:
        raise RecordError("the payload has no levels", None, source)
    if stream.size == 1:
        return stream.copy()
    steps = np.cumsum(np.concatenate([stream[1:2], stream[2:]]))
    if np.any(steps <= 0):
        raise RecordError("the payload's levels are not increasing", None, source)
    return np.concatenate([stream[:1], stream[0] + np.cumsum(steps)])


def _bound_payload(image: IntArray, valid: BoolArray, levels: IntArray, table: IntArray, low: int,
                   reference: "Reference | None" = None, learned: bool = False, version: int = VERSION) -> bytes:
    """Payload: the head section (first sample, levels, mask streams), then with
    ``learned`` contexts the context tree, then the residual section in walk order."""
    sections, gaps, uncertain = _walk_encode(image, valid, table, low, reference, learned, version)
    first = [int(valid[0, 0]), int(image[0, 0])]          # an index now (see _walk_encode)
    head = [np.concatenate([first, _level_stream(levels)]), _gap_stream(gaps, version),
            *_flag_streams(uncertain, version)]
    return join_sections([pack_streams(head)] + sections)


#: No decoded depth is farther than this (a billion km): what a record declares beyond is
#: hostile, and every later square and sum of depths stays far inside float64.
MAX_DEPTH_MM = 1e15


def decode_bound(header: CompactHeader, payload: bytes, reference: "FloatArray | None", source: str,
                 reference_integral: bool = False) -> FloatArray:
    delta = reference is not None
    rows, cols = header.rows, header.cols
    learned = header.effort == "max"
    head_bytes, *tree_bytes, section_bytes = split_sections(payload, 3 if learned else 2, source)
    n_flag_streams = walk.FLAG_CONTEXTS if header.version >= 3 else 1
    head, gaps, *flag_streams = unpack_streams(head_bytes, _CTX_UNCERTAIN + n_flag_streams,
                                               2 * rows * cols + MAX_LEVELS + 2, source)
    if head.size < 3 or head[0] not in (0, 1):
        raise RecordError("the payload's first sample is malformed", None, source)
    levels = _levels_from_stream(head[2:], source)
    with np.errstate(over="ignore", invalid="ignore"):
        # Every decoded depth is a level times the unit: a re-sealed header's unit of
        # 1e306 made infinite depths, which nothing downstream expects.
        if not np.all(np.abs(np.asarray(levels, dtype=np.float64) * header.unit_mm) <= MAX_DEPTH_MM):
            raise RecordError(f"the payload's levels at unit={header.unit_mm!r} are not depths (beyond "
                              f"{MAX_DEPTH_MM:g} mm)", 1, source)
    cell_contexts = None
    n_contexts = walk.layout(delta)[2]
    if learned:
        cell_contexts, n_contexts = read_contexts(tree_bytes[0], source)
    section = read_section(section_bytes, n_contexts, rows * cols, source, total_only=header.version >= 3)
    ref = None
    if reference is not None:
        ref = reference_index(reference, levels, header.unit_mm, (rows, cols), source, reference_integral)
    return _walk_decode(section, _gaps_of(gaps, header.version), flag_streams, (rows, cols), int(head[1]),
                        bool(head[0]), ref, levels, header.unit_mm, source, cell_contexts)


def reference_index(reference_z: FloatArray, levels: IntArray, unit: float, shape: "tuple[int, int]", source: str,
                    integral: bool = False) -> "Reference":
    """Index of the current level nearest to each reference value (the lower one on
    a tie), and the reference mask.

    ``integral`` says the reference holds integers (it is a frame decoded in 1 mm
    units: the temporal coders know).  Then, in 1 mm units again, a table over the
    level range and a compiled pass (:func:`.kernels.quantiser.reference_index`) give the same
    indices as :func:`nearest_level`, ten times faster; any other reference takes
    :func:`nearest_level`."""
    if reference_z.shape != shape:
        raise RecordError(f"the reference frame is {reference_z.shape[0]}x{reference_z.shape[1]}, "
                          f"this frame {shape[0]}x{shape[1]}", 1, source)
    low, high = int(levels[0]), int(levels[-1])
    if integral and unit == 1.0 and high - low < REFERENCE_TABLE_SPAN:
        table = nearest_level(levels, np.arange(low, high + 1)).astype(np.int32)
        index, ref_valid = work_array("ref index", shape, np.int32), work_array("ref valid", shape, bool)
        quantiser.reference_index(np.ascontiguousarray(reference_z, np.float64), float(low), table, index, ref_valid)
        return index, ref_valid
    ref_valid = ~np.isnan(reference_z)
    return nearest_level(levels, np.where(ref_valid, reference_z, 0.0) / unit).astype(np.int32), ref_valid


def check_bound(max_error_mm: float, relative_error: float) -> "tuple[float, float]":
    """``(max_error_mm, relative_error)`` as floats, checked by their declarations
    (:data:`..params.CODEC_PARAMS`; ValueError naming the bad one)."""
    return (float(CODEC_PARAMS["max-error"].check(max_error_mm, "max error")),
            float(CODEC_PARAMS["relative-error"].check(relative_error, "relative error")))


def check_effort(effort: str, version: int = VERSION) -> "tuple[str, int]":
    """``effort`` and ``version`` checked: a version this surfpatch writes, and an
    effort it has (format 2 has only the fixed contexts of ``fast``)."""
    if version not in VERSIONS:
        raise ValueError(f"compact format version {version!r} is not one this surfpatch writes: "
                         f"{', '.join(map(str, VERSIONS))}")
    CODEC_PARAMS["effort"].check(effort)
    if version == 2 and effort != "fast":
        raise ValueError(f"format 2 has only effort fast, not {effort!r}: write format 3 for it")
    return effort, version


def encode_bound(grid: Grid, max_error_mm: float, relative_error: float, reference: "FloatArray | None" = None,
                 reference_crc: "int | None" = None, reconstruct: bool = False, reference_integral: bool = False,
                 effort: str = "fast", version: int = VERSION) -> "tuple[str, FloatArray | None, int, float]":
    """(record text, reconstructed z or None, payload CRC, unit) in bound mode."""
    max_error_mm, relative_error = check_bound(max_error_mm, relative_error)
    effort, version = check_effort(effort, version)
    unit, levels, image, valid, table, low = quantise(grid, max_error_mm, relative_error)
    if np.abs(np.asarray(levels, dtype=np.float64)).max(initial=0.0) * unit > MAX_DEPTH_MM:
        raise InputError(f"z values beyond {MAX_DEPTH_MM:g} mm cannot be coded (no decoder takes them)")
    header = header_for(grid, "bound", max_error_mm=max_error_mm, relative_error=relative_error, unit_mm=unit,
                         effort=effort, version=version)
    ref = None
    if reference is not None:
        ref = reference_index(reference, levels, unit, grid.shape, "reference", reference_integral)
        header.frame, header.ref = "delta", reference_crc
    payload = _bound_payload(image, valid, levels, table, low, ref, effort == "max", version)
    z = None
    if reconstruct:
        z = np.empty(grid.shape)
        quantiser.reconstruct(image, valid, levels, float(unit), z)
    return seal_record(header, payload), z, zlib.crc32(payload), unit
