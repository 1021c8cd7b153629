"""Transform mode (``mode=dft|dct|dwt``): the paper's per-row transforms with
entropy-coded coefficients.

Every coefficient is quantised to the decimal the paper record prints
(``precision``) and coded in contexts of its frequency, so a record decodes to
exactly the grid the paper record decodes to, at a fraction of its size.
"""

import numpy as np

from .entropy import MAX_MAGNITUDE, pack_streams, unpack_streams
from ..errors import InputError, RecordError
from ..grid import Grid, fill_row_gaps, row_spans
from ..hints import BoolArray, FloatArray, IntArray
from ..quality import check_q, dct_kept, dft_kept, dft_terms, dwt_kept
from ..records import resolve_precision, row_coefficients, row_samples
from .bound import rank_in_context
from .header import VERSION, CompactHeader, header_for, seal_record

_FREQ_CLASSES = 12


def _coefficient_layout(transform: str, n: int, q: int) -> "tuple[IntArray, BoolArray]":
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


def _coefficient_contexts(transform: str, lengths: IntArray, q: int) -> IntArray:
    parts = []
    for n in lengths.tolist():
        freq, sine = _coefficient_layout(transform, n, q)
        parts.append(3 + np.minimum(np.frexp(freq.astype(np.float64))[1], _FREQ_CLASSES - 1)
                     + _FREQ_CLASSES * sine)
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def encode_transform(grid: Grid, transform: str, q: int, precision: "int | None", version: int = VERSION) -> str:
    q = check_q(q)
    precision = resolve_precision(transform, precision)
    z = fill_row_gaps(grid.z_mm)
    first, last = row_spans(~np.isnan(z))
    present = np.nonzero(first >= 0)[0]
    lengths = last[present] - first[present] + 1
    scale = 10.0 ** precision
    rows_units: "list[IntArray]" = [np.zeros(0, np.int64)] * present.size     # each row's, set below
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
    header = header_for(grid, transform, q=q, precision=precision, version=version)
    return seal_record(header, payload)


def decode_transform(header: CompactHeader, payload: bytes, source: str) -> FloatArray:
    rows, cols = header.rows, header.cols
    q, precision = header.q, header.precision
    assert q is not None and precision is not None        # a transform header's words (parse_compact_header)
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
    contexts = _coefficient_contexts(header.mode, lengths, q)
    counts = np.bincount(contexts, minlength=n_contexts)
    if any(streams[c].size != counts[c] for c in range(3, n_contexts)):
        raise RecordError("the payload's coefficient counts do not match its row spans", None, source)
    rank, _ = rank_in_context(contexts, n_contexts)
    offsets = np.concatenate([[0], np.cumsum([s.size for s in streams[3:]])[:-1]])
    flat = np.concatenate(streams[3:]) if contexts.size else np.zeros(0, np.int64)
    coefficients = flat[offsets[contexts - 3] + rank] if contexts.size else flat
    sizes = np.array([_coefficient_layout(header.mode, n, q)[0].size for n in lengths.tolist()], np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    if starts.size:
        coefficients[starts] = np.cumsum(coefficients[starts])
    values = coefficients / 10.0 ** precision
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
