"""The compact profile's coarse-to-fine walk, compiled with numba.

Both directions visit the same samples in the same order: step by step (see
``compact._step_arrays``: each step halves the stride along one axis), and within a step
the new samples in row-major order.  For each new sample, from its two neighbours
``a`` and ``b`` on the coarser lattice (``b`` may be outside the grid):

* mask: the validity it is *expected* to have is ``a or b`` valid (intra) or the
  reference frame's validity (delta).  When both neighbours agree with that
  expectation the sample is *certain*, and whether it is an exception goes to the
  ``certain`` flags; otherwise to the ``uncertain`` flags;
* value (valid samples only): predicted as the mean of ``a`` and ``b`` when both are
  valid (or both invalid: then their filled-in predictions), else the valid one; in
  a delta frame a sample valid in the reference is predicted as the reference value.
  The residual goes to a context chosen from the bit length of ``|a - b|`` (or of
  ``|reference - spatial prediction|``) and the stride;
* an invalid sample takes its prediction as its value, so later steps always have
  two numbers to work with.

One loop per direction instead of a few dozen numpy passes per step: the walk is
sequential in nature (each step reads the one before), and a compiled loop keeps a
640 x 480 frame in a few milliseconds.  Work arrays come from the caller
(``compact._work``) and are reused frame after frame: on this kind of machine the
first touch of freshly allocated memory cost as much as the walk itself.
"""

import numpy as np
from numba import njit

from .compact import _NO_NEIGHBOUR as NO_NEIGHBOUR
from .compact import _ONE_SIDED as ONE_SIDED
from .compact import _SPATIAL as SPATIAL
from .compact import _SPREAD as SPREAD
from .compact import _TEMPORAL as TEMPORAL


_BIT_LENGTH = np.array([int(v).bit_length() for v in range(1024)], np.int64)


@njit(cache=True, inline="always")
def _bit_class(d, top):
    """min(bit length of |d|, top), top <= 10."""
    if d < 0:
        d = -d
    return min(_BIT_LENGTH[d], top) if d < 1024 else top


@njit(cache=True, inline="always")
def _visit(axis, half, rows, cols, r, c):
    """Coordinates of the neighbours before and after, and whether after exists."""
    if axis == 1:
        return r, c - half, r, c + half, c + half < cols
    return r - half, c, r + half, c, r + half < rows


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


@njit(cache=True)
def encode_walk(image, valid, axes, halves, strides, ref_index, ref_valid, delta, residual_base, temporal_base,
                filled, contexts, residuals, certain_flags, uncertain_flags):
    """(contexts, residuals, certain flags, uncertain flags) in walk order, as views of
    the work buffers passed in (``filled`` like ``image``, the others rows * cols long)."""
    rows, cols = image.shape
    filled[0, 0] = image[0, 0] if valid[0, 0] else 0
    n_res = n_certain = n_uncertain = 0
    for step in range(axes.size):
        axis, half, stride = axes[step], halves[step], strides[step]
        stride_class = 0 if half == 1 else (1 if half == 2 else 2)
        if axis == 1:
            r0, dr, c0, dc = 0, stride, half, stride
        else:
            r0, dr, c0, dc = half, stride, 0, half
        base = residual_base + SPATIAL * stride_class
        temporal = temporal_base + TEMPORAL * stride_class
        for r in range(r0, rows, dr):
            for c in range(c0, cols, dc):
                ar, ac, br, bc, has_b = _visit(axis, half, rows, cols, r, c)
                a = filled[ar, ac]
                va = valid[ar, ac]
                if has_b:
                    b = filled[br, bc]
                    vb = valid[br, bc]
                else:
                    b = a
                    vb = False
                expected = ref_valid[r, c] if delta else (va or vb)
                certain = va == vb and va == expected
                has_ref = delta and ref_valid[r, c]
                prediction, cls = _predict(a, va, b, vb, base, has_ref, ref_index[r, c] if has_ref else 0,
                                           temporal)
                tv = valid[r, c]
                if certain:
                    certain_flags[n_certain] = tv != expected
                    n_certain += 1
                else:
                    uncertain_flags[n_uncertain] = tv != expected
                    n_uncertain += 1
                if tv:
                    contexts[n_res] = cls
                    residuals[n_res] = image[r, c] - prediction
                    n_res += 1
                    filled[r, c] = image[r, c]
                else:
                    filled[r, c] = prediction
    return contexts[:n_res], residuals[:n_res], certain_flags[:n_certain], uncertain_flags[:n_uncertain]


@njit(cache=True)
def group_by_context(contexts, values, n_contexts):
    """``values`` regrouped context by context, walk order kept within each; and the
    count of each context.  A counting sort: one pass to count, one to place."""
    counts = np.zeros(n_contexts, np.int64)
    for i in range(contexts.size):
        counts[contexts[i]] += 1
    start = np.zeros(n_contexts, np.int64)
    for k in range(1, n_contexts):
        start[k] = start[k - 1] + counts[k - 1]
    out = np.empty(values.size, np.int64)
    for i in range(contexts.size):
        k = contexts[i]
        out[start[k]] = values[i]
        start[k] += 1
    return out, counts


@njit(cache=True)
def decode_walk(shape, first_value, first_valid, axes, halves, strides, residual, residual_start, residual_len,
                certain_flags, certain_needed, uncertain_flags, ref_index, ref_valid, delta, residual_base,
                temporal_base, levels, unit, filled_buffer, valid_buffer):
    """(z in mm, NaN = invalid; status): status 0 = every value used exactly;
    1 = a context ran out of values; 2 = the mask flags ran out; 3 = values left over;
    4 = a sample indexes a level that does not exist.

    ``certain_flags`` is padded past any count a grid this size can use; the last
    exception in it is at ``certain_needed - 1``.  ``filled_buffer`` and
    ``valid_buffer`` are work arrays of the grid's shape (their contents do not matter:
    every sample is written before it is read)."""
    rows, cols = shape
    filled, valid = filled_buffer, valid_buffer
    filled[0, 0] = first_value
    valid[0, 0] = first_valid
    used = np.zeros(residual_len.size, np.int64)
    n_certain = n_uncertain = 0
    for step in range(axes.size):
        axis, half, stride = axes[step], halves[step], strides[step]
        stride_class = 0 if half == 1 else (1 if half == 2 else 2)
        if axis == 1:
            r0, dr, c0, dc = 0, stride, half, stride
        else:
            r0, dr, c0, dc = half, stride, 0, half
        base = residual_base + SPATIAL * stride_class
        temporal = temporal_base + TEMPORAL * stride_class
        for r in range(r0, rows, dr):
            for c in range(c0, cols, dc):
                ar, ac, br, bc, has_b = _visit(axis, half, rows, cols, r, c)
                a = filled[ar, ac]
                va = valid[ar, ac]
                if has_b:
                    b = filled[br, bc]
                    vb = valid[br, bc]
                else:
                    b = a
                    vb = False
                expected = ref_valid[r, c] if delta else (va or vb)
                certain = va == vb and va == expected
                has_ref = delta and ref_valid[r, c]
                prediction, cls = _predict(a, va, b, vb, base, has_ref, ref_index[r, c] if has_ref else 0,
                                           temporal)
                if certain:
                    if n_certain >= certain_flags.size:
                        return filled[:0, :0].astype(np.float64), 2
                    tv = expected != certain_flags[n_certain]
                    n_certain += 1
                else:
                    if n_uncertain >= uncertain_flags.size:
                        return filled[:0, :0].astype(np.float64), 2
                    tv = expected != uncertain_flags[n_uncertain]
                    n_uncertain += 1
                valid[r, c] = tv
                if tv:
                    if used[cls] >= residual_len[cls]:
                        return filled[:0, :0].astype(np.float64), 1
                    filled[r, c] = prediction + residual[residual_start[cls] + used[cls]]
                    used[cls] += 1
                else:
                    filled[r, c] = prediction
    z = np.full((rows, cols), np.nan)
    if n_certain < certain_needed or n_uncertain != uncertain_flags.size:
        return z, 3
    for k in range(used.size):
        if used[k] != residual_len[k]:
            return z, 3
    for r in range(rows):
        for c in range(cols):
            if valid[r, c]:
                index = filled[r, c]
                if index < 0 or index >= levels.size:
                    return z, 4
                z[r, c] = levels[index] * unit
    return z, 0


@njit(cache=True)
def scan(z):
    """(valid mask, every valid value an integer below 2**44, min, max, count)."""
    rows, cols = z.shape
    valid = np.zeros((rows, cols), np.bool_)
    integral = True
    low, high = np.inf, -np.inf
    count = 0
    for r in range(rows):
        for c in range(cols):
            v = z[r, c]
            if v == v:
                valid[r, c] = True
                count += 1
                if v < low:
                    low = v
                if v > high:
                    high = v
                if integral and (v != np.floor(v) or abs(v) >= 2.0 ** 44):
                    integral = False
    return valid, integral, low, high, count


@njit(cache=True)
def histogram_present(z, valid, low, span):
    present = np.zeros(span, np.bool_)
    rows, cols = z.shape
    for r in range(rows):
        for c in range(cols):
            if valid[r, c]:
                present[np.int64(z[r, c]) - low] = True
    return present


@njit(cache=True)
def assign_levels(z, valid, table, low):
    """Index image: each valid integer sample's entry in ``table`` (value - low)."""
    rows, cols = z.shape
    image = np.zeros((rows, cols), np.int64)
    for r in range(rows):
        for c in range(cols):
            if valid[r, c]:
                image[r, c] = table[np.int64(z[r, c]) - low]
    return image
