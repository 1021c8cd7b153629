"""The compact profile's coarse-to-fine walk, compiled with numba.

Both directions visit the same samples in the same order: step by step (see
``compact.bound.step_arrays``: each step halves the stride along one axis), and within a step
the new samples in row-major order.  For each new sample, from its two neighbours
``a`` and ``b`` on the coarser lattice (``b`` may be outside the grid):

* mask: the validity it is *expected* to have is ``a or b`` valid (intra) or the
  reference frame's validity (delta).  When both neighbours agree with that
  expectation the sample is *certain*, and only the ordinals of the certain samples
  that are exceptions are sent (as gaps, in the head section); every other sample's
  exception flag is sent as it is;
* value (valid samples only): predicted as the mean of ``a`` and ``b`` when both are
  valid (or both invalid: then their filled-in predictions), else the valid one; in
  a delta frame a sample valid in the reference is predicted as the reference value.
  The residual is coded with the context chosen from the bit length of ``|a - b|``
  (or of ``|reference - spatial prediction|``) and the stride, in walk order: the
  decoder knows a sample's context when it reaches it, so it decodes the token right
  there and nothing is regrouped by context in either direction;
* an invalid sample takes its prediction as its value, so later steps always have
  two numbers to work with.

One loop per direction instead of a few dozen numpy passes per step: the walk is
sequential in nature (each step reads the one before), and a compiled loop keeps a
640 x 480 frame in a few milliseconds.  Work arrays come from the caller
(``compact.levels.work_array``) and are reused frame after frame: on this kind of machine the
first touch of freshly allocated memory cost as much as the walk itself.
"""

import numpy as np
from numba import njit

from .rans import (DIRECT_TOKENS, LOW, MAX_TOKENS, PROB_BITS, PROB_SCALE, bit_length, join_value, read_bits,
                    split_value, start_states)

# Context layout of a bound-mode payload's residual section.  Stride classes: 0 =
# neighbours 1 sample away, 1 = 2 samples, 2 = further.  The walks decide each
# sample's context, so the layout lives here; the record format depends on it.
STRIDES = 3
SPREAD = 11                    # residual classes by bit length of |a - b|, 0..10
ONE_SIDED = SPREAD             # only one neighbour valid
NO_NEIGHBOUR = SPREAD + 1
SPATIAL = SPREAD + 2           # residual contexts per stride class
TEMPORAL = 11                  # temporal classes by bit length of |reference - spatial|


# Learned contexts (effort max, :mod:`.compact.contexts`): a sample's *cell* is the
# tuple (stride class, kind, west, north, neighbours, west sign, north sign), and a
# tree the encoder learns for the frame maps each cell to a context.  *kind* is the
# fixed context within its stride (spread classes 0..12, or SPATIAL + the temporal
# class); *west* and *north* are the token classes of the samples coded before it in
# the same step (along the row, and the previous row of the step), and their signs
# the signs of those samples' residuals (0 negative, 1 zero or unknown, 2 positive: a
# large residual's sign is in its raw bits, read after the step); *neighbours* the sum
# of its two predicting neighbours' token classes.  Everything a cell reads is
# decoded before the sample.  The signs save 0.1-1.1 % more on the real frames (most
# on the Azure Kinect's smooth surfaces: on a curved surface the mean of two
# neighbours errs the same way all along it).
KINDS = SPATIAL + TEMPORAL
TOKEN_CLASSES = 7
NEIGHBOUR_CLASSES = 8
SIGNS = 3
CELL_SHAPE = (STRIDES, KINDS, TOKEN_CLASSES, TOKEN_CLASSES, NEIGHBOUR_CLASSES, SIGNS, SIGNS)


@njit(cache=True, inline="always")
def _token_class(token):
    """The class of a token: 0, 1, 2-3, 4-7, 8-15, 16-17 (|residual| 8..31), the rest.
    Computed, not looked up: numba rebuilt a global table at every sample, which
    tripled the walk's time."""
    t = np.int64(token)
    return bit_length(t) if t < DIRECT_TOKENS else (5 if t < 18 else 6)


@njit(cache=True, inline="always")
def _token_sign(token):
    """0, 1 or 2 for a residual below, at or above 0 (1 for a token with raw bits,
    whose sign the decoder reads only after the step).  Zigzag: odd is negative."""
    t = np.int64(token)
    if t == 0 or t >= DIRECT_TOKENS:
        return 1
    return 0 if t & 1 else 2


@njit(cache=True, inline="always")
def _cell(tokens, i, r, c, r0, c0, dr, dc, cols, off, inside, stride_class, kind):
    """The cell of sample i (row r, column c) of a step (see CELL_SHAPE)."""
    west_token = np.int64(tokens[i - np.uint64(dc)]) if c - dc >= c0 else 0
    north_token = np.int64(tokens[i - np.uint64(dr * cols)]) if r - dr >= r0 else 0
    near = _token_class(tokens[i - off]) + (_token_class(tokens[i + off]) if inside else 0)
    cell = (((stride_class * KINDS + kind) * TOKEN_CLASSES + _token_class(west_token)) * TOKEN_CLASSES
            + _token_class(north_token)) * NEIGHBOUR_CLASSES + min(near, NEIGHBOUR_CLASSES - 1)
    return (cell * SIGNS + _token_sign(west_token)) * SIGNS + _token_sign(north_token)


#: Contexts of the uncertain samples' mask flags (format 3): the validity of the
#: samples coded before it in the step, along the row and in the previous row of
#: the step (none, invalid, valid).  Measured on the real frames, the stride and the
#: expected validity on top of these cost more in tables than they saved.
FLAG_CONTEXTS = 9


@njit(cache=True, inline="always")
def _flag_context(valid, i, r, c, r0, c0, dr, dc, cols):
    """The context of an uncertain sample's mask flag (see FLAG_CONTEXTS)."""
    west = 1 + np.int64(valid[i - np.uint64(dc)]) if c - dc >= c0 else 0
    north = 1 + np.int64(valid[i - np.uint64(dr * cols)]) if r - dr >= r0 else 0
    return west * 3 + north


def layout(delta: bool) -> "tuple[int, int, int]":
    """(first spatial, first temporal context, number of contexts) of the residual section."""
    temporal = SPATIAL * STRIDES
    return 0, temporal, temporal + (TEMPORAL * STRIDES if delta else 0)


@njit(cache=True, inline="always")
def _bit_class(d, top):
    """min(bit length of |d|, top)."""
    return min(bit_length(abs(d)), top)


@njit(cache=True, inline="always")
def _predict(a, va, b, vb, base, has_ref, reference, temporal):
    """A sample's prediction and residual context, the same in both directions: from
    its neighbours, or in a delta frame from its reference value where it has one."""
    if va == vb:
        prediction = (a + b) >> 1
    elif va:
        prediction = a
    else:
        prediction = b
    if va and vb:
        cls = base + _bit_class(a - b, SPREAD - 1)
    elif va or vb:
        cls = base + ONE_SIDED
    else:
        cls = base + NO_NEIGHBOUR
    if has_ref:
        return reference, temporal + _bit_class(prediction - reference, TEMPORAL - 1)
    return prediction, cls


@njit(cache=True, inline="always")
def _step_layout(axis, half, rows, cols):
    """(first row, row step, first column, column step, neighbour offset in the
    flattened grid) of a step's new samples."""
    if axis == 1:
        return 0, 2 * half, half, 2 * half, half
    return half, 2 * half, 0, half, half * cols


# The loops below index the flattened grids with unsigned integers: numba then
# skips its negative-index wraparound, and with one loop body for both axes (the
# neighbours are -offset and +offset away) LLVM keeps the loop tight.  Together
# that made the walk three to five times faster than 2-D indexing.  Counters that
# index arrays are cast to unsigned at each use for the same reason.  A key frame
# passes None for the reference arrays: numba then compiles a walk without the
# reference reads (it prunes branches on a None argument), 15 % faster than one
# that tests a flag at every sample.  The two walks spell out the same neighbour
# reads rather than share a helper: a helper that takes the arrays costs numba
# reference counting on every sample.

@njit(cache=True, nogil=True)
def encode_walk(filled_grid, valid_grid, axes, halves, ref_index_grid, ref_valid_grid, residual_base,
                temporal_base, symbols, raw, nbits, histogram, exceptions, uncertain_flags, table, low,
                tokens_grid=None, cells=None):
    """Walk an index image, tokenising each valid sample's residual as it goes.

    ``filled_grid`` is the index image; the walk overwrites its invalid samples with
    their predictions.  With a non-empty ``table`` it holds values instead (as
    :func:`scan` wrote them), and the walk turns each valid sample into its level
    index, ``table[value - low]``, as it reaches it: a separate pass over the frame
    cost a tenth of the encode time.  ``ref_index_grid`` and ``ref_valid_grid`` are
    the reference's level indices and mask in a delta frame, None in a key frame.
    The walk fills the work arrays passed in: ``symbols`` (context *
    MAX_TOKENS + token of each valid sample, in walk order, for
    :func:`.rans.rans_encode`); ``raw`` and ``nbits`` (one entry per token that has
    raw bits, for :func:`.rans.pack_bits`); ``histogram`` (zeroed by the caller)
    counts each context's tokens; ``exceptions`` gets the ordinal, among the certain
    samples, of each one whose validity is not the expected one; ``uncertain_flags``
    the validity-is-unexpected flag of every uncertain sample, plus twice its
    context (:func:`_flag_context`).
    With ``tokens_grid`` (a uint8 work array of the grid's shape) the contexts are
    learned (effort max): ``symbols`` gets each sample's bare token and ``cells`` its
    cell (see CELL_SHAPE), ``histogram`` is left alone, and the caller maps the
    cells to contexts once it has learned them.
    Returns (valid samples, tokens with raw bits, exceptions, uncertain samples)."""
    rows, cols = filled_grid.shape
    filled, valid = filled_grid.ravel(), valid_grid.ravel()
    if tokens_grid is not None:
        tokens = tokens_grid.ravel()
        tokens[0] = 0
    if ref_index_grid is not None:
        ref_index, ref_valid = ref_index_grid.ravel(), ref_valid_grid.ravel()
    counts = histogram.ravel()              # indexed by symbol
    mapped = table.size > 0
    if not valid[0]:
        filled[0] = 0
    elif mapped:
        filled[0] = table[np.uint64(filled[0] - low)]
    n_res = n_raw = n_exceptions = n_certain = n_uncertain = 0
    for step in range(axes.size):
        axis, half = axes[step], halves[step]
        r0, dr, c0, dc, offset = _step_layout(axis, half, rows, cols)
        stride_class = 0 if half == 1 else (1 if half == 2 else 2)
        base = residual_base + SPATIAL * stride_class
        temporal = temporal_base + TEMPORAL * stride_class
        off = np.uint64(offset)
        for r in range(r0, rows, dr):
            row = np.uint64(r * cols)
            limit = row + np.uint64(cols) if axis == 1 else np.uint64(rows * cols)
            for c in range(c0, cols, dc):
                i = row + np.uint64(c)
                a = np.int64(filled[i - off])
                va = valid[i - off]
                inside = i + off < limit
                if inside:
                    b = np.int64(filled[i + off])
                    vb = valid[i + off]
                else:
                    b = a
                    vb = False
                if ref_index_grid is None:
                    expected = va or vb
                    prediction, cls = _predict(a, va, b, vb, base, False, 0, temporal)
                    kind = cls - base
                else:
                    expected = ref_valid[i]
                    prediction, cls = _predict(a, va, b, vb, base, expected, ref_index[i] if expected else 0, temporal)
                    kind = SPATIAL + cls - temporal if expected else cls - base
                tv = valid[i]
                if va == vb and va == expected:
                    if tv != expected:
                        exceptions[np.uint64(n_exceptions)] = n_certain
                        n_exceptions += 1
                    n_certain += 1
                else:
                    uncertain_flags[np.uint64(n_uncertain)] = np.int64(tv != expected) + 2 * _flag_context(
                        valid, i, r, c, r0, c0, dr, dc, cols)
                    n_uncertain += 1
                if tv:
                    value = np.int64(filled[i])
                    if mapped:
                        value = np.int64(table[np.uint64(value - low)])
                        filled[i] = value
                    token, k, bits = split_value(value - prediction)
                    if tokens_grid is None:
                        symbol = cls * MAX_TOKENS + token
                        symbols[np.uint64(n_res)] = symbol
                        counts[np.uint64(symbol)] += 1
                    else:
                        cells[np.uint64(n_res)] = _cell(tokens, i, r, c, r0, c0, dr, dc, cols, off, inside,
                                                        stride_class, kind)
                        symbols[np.uint64(n_res)] = token
                        tokens[i] = token
                    n_res += 1
                    if k:
                        raw[np.uint64(n_raw)] = bits
                        nbits[np.uint64(n_raw)] = k
                        n_raw += 1
                else:
                    filled[i] = prediction
                    if tokens_grid is not None:
                        tokens[i] = 0
    return n_res, n_raw, n_exceptions, n_uncertain


@njit(cache=True, nogil=True)
def decode_walk(shape, first_value, first_valid, axes, halves, exceptions, uncertain_flags, flag_starts,
                ref_index_grid, ref_valid_grid, residual_base, temporal_base, levels, unit, counts, freq, cum, symbol,
                words, raw, filled_grid, valid_grid, z_grid, tokens_grid=None, cell_contexts=None):
    """Fill ``z_grid`` (mm, NaN = invalid) from a residual section, decoding each
    sample's token with the context the walk gives it; returns a status: 0 = every
    value used exactly; 1 = the section has fewer values than the walk used (its
    per-context counts are only summed: the walk, not the counts, gives each value
    its context); 2 = the mask flags ran out;
    3 = values or mask flags left over; 4 = a sample indexes a level that does not
    exist; 5 = the coded words ran out; 6 = the coded words are damaged (left over, or
    a wrong final state); 7 = the raw bits ran out; 8 = raw bits left over.

    ``exceptions`` are the ordinals among the certain samples of those whose
    validity is not the expected one, increasing.  ``uncertain_flags`` are the
    uncertain samples' flags grouped by context, context k's from
    ``flag_starts[k]`` to ``flag_starts[k + 1]``; with two starts (format 2) all
    are in one context, in walk order.  ``filled_grid`` and
    ``valid_grid`` are work arrays of the grid's shape (every sample is written
    before it is read), and so is ``tokens_grid`` (uint8) in a record with learned
    contexts, whose ``cell_contexts`` gives each cell's context (see CELL_SHAPE)."""
    rows, cols = shape
    filled, valid, z = filled_grid.ravel(), valid_grid.ravel(), z_grid.ravel()
    if tokens_grid is not None:
        tokens = tokens_grid.ravel()
        tokens[0] = 0
    if ref_index_grid is not None:
        ref_index, ref_valid = ref_index_grid.ravel(), ref_valid_grid.ravel()
    slot_symbol, width = symbol.ravel(), freq.shape[1]
    frequency, start = freq.ravel(), cum.ravel()
    if first_valid and not 0 <= first_value < levels.size:
        return 4
    levels_mm = levels * unit
    n_levels = np.uint64(levels.size)
    filled[0] = first_value
    valid[0] = first_valid
    z[0] = levels_mm[first_value] if first_valid else np.nan
    n_decoded = 0                  # checked against the section's count at the end
    n_exceptions = n_certain = n_uncertain = 0
    flag_cursor = flag_starts[:-1].copy()
    next_exception = exceptions[0] if exceptions.size else -1
    x, x_next, pos = start_states(words)
    bit_pos = 0
    acc = np.uint64(0)
    acc_filled = 0
    slot_mask = PROB_SCALE - 1
    escaped = np.empty(filled.size, np.int64)     # position << 6 | token; only touched where used
    n_escaped = 0
    for step in range(axes.size):
        axis, half = axes[step], halves[step]
        r0, dr, c0, dc, offset = _step_layout(axis, half, rows, cols)
        stride_class = 0 if half == 1 else (1 if half == 2 else 2)
        base = residual_base + SPATIAL * stride_class
        temporal = temporal_base + TEMPORAL * stride_class
        off = np.uint64(offset)
        for r in range(r0, rows, dr):
            row = np.uint64(r * cols)
            limit = row + np.uint64(cols) if axis == 1 else np.uint64(rows * cols)
            for c in range(c0, cols, dc):
                i = row + np.uint64(c)
                a = np.int64(filled[i - off])
                va = valid[i - off]
                inside = i + off < limit
                if inside:
                    b = np.int64(filled[i + off])
                    vb = valid[i + off]
                else:
                    b = a
                    vb = False
                if ref_index_grid is None:
                    expected = va or vb
                    prediction, cls = _predict(a, va, b, vb, base, False, 0, temporal)
                    kind = cls - base
                else:
                    expected = ref_valid[i]
                    prediction, cls = _predict(a, va, b, vb, base, expected, ref_index[i] if expected else 0, temporal)
                    kind = SPATIAL + cls - temporal if expected else cls - base
                if va == vb and va == expected:
                    surprise = next_exception == n_certain
                    if surprise:
                        n_exceptions += 1
                        next_exception = exceptions[np.uint64(n_exceptions)] if n_exceptions < exceptions.size else -1
                    n_certain += 1
                else:
                    context = 0
                    if flag_starts.size > 2:
                        context = _flag_context(valid, i, r, c, r0, c0, dr, dc, cols)
                    at = flag_cursor[context]
                    if at >= flag_starts[context + 1]:
                        return 2
                    surprise = uncertain_flags[np.uint64(at)] != 0
                    flag_cursor[context] = at + 1
                    n_uncertain += 1
                tv = expected != surprise
                valid[i] = tv
                if not tv:
                    filled[i] = prediction
                    z[i] = np.nan
                    if tokens_grid is not None:
                        tokens[i] = 0
                    continue
                n_decoded += 1
                if tokens_grid is not None:
                    cls = cell_contexts[np.uint64(_cell(tokens, i, r, c, r0, c0, dr, dc, cols, off, inside,
                                                        stride_class, kind))]
                slot = x & slot_mask
                token = slot_symbol[np.uint64(cls * PROB_SCALE + slot)]
                entry = np.uint64(cls * width + token)
                x = frequency[entry] * (x >> PROB_BITS) + slot - start[entry]
                if x < LOW:
                    if pos >= words.size:
                        return 5
                    x = (x << 16) | np.int64(words[np.uint64(pos)])
                    pos += 1
                x, x_next = x_next, x                   # the other state decodes the next token
                if tokens_grid is not None:
                    tokens[i] = token
                if token >= DIRECT_TOKENS:
                    # A token with raw bits is finished after the step (no sample of
                    # a step reads another), so the bit reader stays out of this loop.
                    escaped[np.uint64(n_escaped)] = (np.int64(i) << 6) | token
                    n_escaped += 1
                    filled[i] = prediction
                    continue
                index = prediction + join_value(token, 0)
                if np.uint64(index) >= n_levels:       # a negative index too
                    return 4
                filled[i] = index
                z[i] = levels_mm[np.uint64(index)]
        for e in range(n_escaped):
            i = np.uint64(escaped[e] >> 6)
            token = escaped[e] & 63
            bits, bit_pos, acc, acc_filled, ok = read_bits(raw, bit_pos, acc, acc_filled, token - 12)
            if not ok:
                return 7
            index = np.int64(filled[i]) + join_value(token, bits)
            if np.uint64(index) >= n_levels:
                return 4
            filled[i] = index
            z[i] = levels_mm[np.uint64(index)]
        n_escaped = 0
    if n_exceptions != exceptions.size or n_uncertain != uncertain_flags.size:
        return 3
    total = counts.sum()
    if n_decoded > total:
        return 1
    if n_decoded < total:
        return 3
    if pos != words.size or x != LOW or x_next != LOW:
        return 6
    if bit_pos != raw.size or acc != np.uint64(0):
        return 8
    return 0


#: Values a depth camera's uint16 frames take: the integer frames :func:`scan` fits.
