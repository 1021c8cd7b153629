"""Reconstruction levels: which values a bound-mode record can send.

The distinct input values, in integer units (1 mm for integer-mm frames,
``max_error / 8`` otherwise), are covered by levels that keep every value within its
bound (:func:`.kernels.quantiser.cover_levels`: the fewest, each at the count-weighted mean of
what it covers, more where the fewest would leave a larger RMSE than a uniform
quantiser's); each sample becomes the index of its nearest level.
"""

import threading

import numpy as np
import numpy.typing as npt

from .kernels import quantiser
from .entropy import MAX_MAGNITUDE
from ..errors import InputError
from ..grid import Grid
from ..hints import Array, BoolArray, FloatArray, IntArray

__all__ = ["MAX_LEVELS"]

MAX_LEVELS = 2 ** 24
_FLOAT_UNIT_FRACTION = 8       # a non-integer grid is counted in units of max_error / 8

_WORK = threading.local()


def work_array(name: str, shape: "int | tuple[int, ...]", dtype: "npt.DTypeLike") -> Array:
    """A work array kept for the next frame of the same shape (per thread): fresh
    memory is slow to touch the first time, and a stream's frames share a shape."""
    pool = _WORK.__dict__.setdefault("pool", {})
    key = (name, shape, np.dtype(dtype).str)
    if key not in pool:
        if len(pool) > 64:
            pool.clear()
        pool[key] = np.empty(shape, dtype)
    return pool[key]


def _merges(max_error_units: float, relative_error: float, half: float, top: int) -> bool:
    """Whether a bound can put two distinct values (integer units, the largest
    ``top``) on one level; when it cannot, the levels are the values themselves."""
    return max_error_units - half >= 1 or relative_error * (float(top) - half) - half >= 1


def _cover(values: IntArray, counts: "IntArray | None", max_error_units: float, relative_error: float,
           half: float) -> IntArray:
    """Fewest levels with every value within its bound of one: greedy from the bottom,
    each level at the count-weighted mean of the values it covers.

    ``values`` are sorted distinct integers and ``counts`` how many samples take each
    (None when the bound merges no values).  The bound b(u) never grows faster than
    u, so the values a level L covers above it end where u - L > b(u), at
    max(L + b_min, (L - half (1 + R)) / (1 - R)) (:func:`.kernels.quantiser.cover_levels`).
    """
    if not _merges(max_error_units, relative_error, half, values[-1]):
        if values.size > MAX_LEVELS:
            raise InputError(f"the grid has {values.size} distinct values; a record holds at most {MAX_LEVELS} "
                             "levels: give a larger max error")
        return values.copy()
    levels = quantiser.cover_levels(np.ascontiguousarray(values, np.int64), np.ascontiguousarray(counts, np.int64),
                                float(max_error_units), float(relative_error), float(half), MAX_LEVELS + 1)
    if len(levels) > MAX_LEVELS:
        raise InputError(f"the bound needs more than {MAX_LEVELS} levels over this grid's range")
    return levels


def nearest_level(levels: IntArray, units: "FloatArray | IntArray") -> IntArray:
    """Index of the level nearest to each value (the lower one on a tie)."""
    index = np.searchsorted(levels, units)
    if levels.size == 1:
        return np.zeros_like(index)
    index = np.clip(index, 1, levels.size - 1)
    return np.where(np.abs(units - levels[index - 1]) <= np.abs(levels[index] - units), index - 1, index)


def _within_bound(decoded: Array, values: Array, max_error_mm: float, relative_error: float) -> bool:
    return bool(np.all(np.abs(decoded - values) <= np.maximum(max_error_mm, relative_error * np.abs(values))))


_NO_TABLE = np.zeros(0, np.int32)
REFERENCE_TABLE_SPAN = 1 << 20        # level ranges a delta frame's reference is mapped through by table


def _integer_levels(counts: IntArray, low: int, max_error_mm: float,
                    relative_error: float) -> "tuple[IntArray, IntArray]":
    """(levels, level index of every value low .. low + counts.size - 1) of an integer
    frame, from how many samples take each value (or just whether any does: a bool
    array, enough when the bound merges no values).  A sample's error is its value's,
    so the bound is checked once per value."""
    distinct = np.flatnonzero(counts)
    levels = _cover(distinct + low, counts[distinct], max_error_mm, relative_error, 0.0)
    if levels.size == distinct.size:
        # Every value its own level: a value's index is its rank (the table is read
        # only at values the frame has), ten times faster than a search per value.
        table = (np.cumsum(counts != 0) - 1).astype(np.int32)
    else:
        table = nearest_level(levels, np.arange(low, low + counts.size)).astype(np.int32)
    if not _within_bound(levels[table[distinct]], distinct + low, max_error_mm, relative_error):
        raise AssertionError("error bound could not be met; this is a bug")
    return levels, table


def quantise(grid: Grid, max_error_mm: float,
             relative_error: float) -> "tuple[float, IntArray, IntArray, BoolArray, IntArray, int]":
    """(unit_mm, levels, image, valid, table, low) for a grid, with the bound checked.

    ``image`` (int32) holds each valid sample's level index, or, when ``table`` is
    not empty, its value: its level index is then ``table[value - low]``, which the
    walk looks up as it reaches the sample (:func:`.kernels.walk.encode_walk`; a separate
    pass cost a tenth of the encode).  The image and mask are this thread's work
    arrays: they hold until its next frame of the same shape."""
    valid, image = work_array("valid", grid.shape, bool), work_array("image", grid.shape, np.int32)
    if grid.depth_mm is not None:                      # a depth camera's integers, as they came
        count, low, high = quantiser.scan_depth(np.ascontiguousarray(grid.depth_mm), valid, image)
        fits = True
    else:
        z = np.ascontiguousarray(grid.z_mm, np.float64)
        count, fits, low, high = quantiser.scan(z, valid, image)
    if count == 0:
        image[:] = 0
        return 1.0, np.zeros(1, np.int64), image, valid, _NO_TABLE, 0
    if fits:
        # Integer-mm frames (a depth camera's): a table over the value range instead
        # of sorting; the walk looks each sample's level up in it.
        low, span = int(low), int(high - low) + 1
        if _merges(max_error_mm, relative_error, 0.0, high):
            # The levels are placed by how many samples take each value.
            counts = work_array("counts", quantiser.TABLE_SPAN + 1, np.int64)
            counts[low:low + span] = 0
            quantiser.count_values(image, counts)
        else:
            counts = work_array("present", quantiser.TABLE_SPAN + 1, bool)
            counts[low:low + span] = False
            quantiser.mark_present(image, counts)
        levels, table = _integer_levels(counts[low:low + span], low, max_error_mm, relative_error)
        return 1.0, levels, image, valid, table, low
    integral, low, high = quantiser.value_range(z, valid)
    if integral and high - low < 4 * count + 65536:
        low, span = int(low), int(high - low) + 1
        levels, table = _integer_levels(quantiser.histogram(z, valid, low, span), low, max_error_mm, relative_error)
        quantiser.assign_levels(z, valid, table, low, image)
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
        distinct, counts = np.unique(units, return_counts=True)
        levels = _cover(distinct, counts, max_error_mm / unit, relative_error, half)
        index = nearest_level(levels, units)
        if _within_bound(levels[index] * unit, values, max_error_mm, relative_error):
            image[valid] = index
            return unit, levels, image, valid, _NO_TABLE, 0
        unit *= 1 - 1e-6          # floating-point rounding at a bin edge: a hair finer
    raise AssertionError("error bound could not be met; this is a bug")
