"""The compact profile's quantiser kernels, compiled with numba: a frame's values to
reconstruction levels (integer frames through a table of every uint16 value, float
frames by covering the sorted values), the level image back to depth, and a delta
frame's reference as levels of the current frame (:mod:`..levels` drives them)."""

import numpy as np
from numba import njit

TABLE_SPAN = 65536


@njit(cache=True, nogil=True)
def scan(z_grid, valid_grid, image_grid):
    """Fill ``valid_grid`` (not NaN) and ``image_grid`` (each valid value as an
    integer, TABLE_SPAN for an invalid sample); return (count of valid samples, whether every valid value
    is an integer in [0, TABLE_SPAN), their min, their max).  Min and max are only
    meaningful when they fit; :func:`value_range` covers the other frames.

    Written without branches, so LLVM vectorises it: the earlier version, which also
    marked the values present, took three times as long."""
    z, valid, image = z_grid.ravel(), valid_grid.ravel(), image_grid.ravel()
    count = misfits = 0
    low, high = np.int32(TABLE_SPAN - 1), np.int32(0)
    for k in range(z.size):
        v = z[k]
        ok = v == v
        valid[k] = ok
        w = v if ok else 0.0
        in_range = (w >= 0.0) & (w < TABLE_SPAN)
        iv = np.int32(w) if in_range else np.int32(0)
        misfits |= np.int32(np.float64(iv) != w) | np.int32(not in_range)
        image[k] = iv if ok else np.int32(TABLE_SPAN)
        count += np.int32(ok)
        low = min(low, iv if ok else np.int32(TABLE_SPAN - 1))
        high = max(high, iv)
    return count, misfits == 0, low, high


@njit(cache=True, nogil=True)
def scan_depth(depth_grid, valid_grid, image_grid):
    """:func:`scan` of a uint16 depth frame (0 = invalid): every value fits, so it
    returns (count, low, high), and it reads 2 bytes a sample where a float64 frame
    takes 8 and its conversion another pass."""
    depth, valid, image = depth_grid.ravel(), valid_grid.ravel(), image_grid.ravel()
    count = 0
    low, high = np.int32(TABLE_SPAN - 1), np.int32(0)
    for k in range(depth.size):
        v = np.int32(depth[k])
        ok = v != 0
        valid[k] = ok
        image[k] = v if ok else np.int32(TABLE_SPAN)
        count += np.int32(ok)
        low = min(low, v if ok else np.int32(TABLE_SPAN - 1))
        high = max(high, v)
    return count, low, high


@njit(cache=True, nogil=True)
def mark_present(image_grid, present):
    """Set ``present[v]`` for the value v of every sample of an image :func:`scan`
    fitted (TABLE_SPAN + 1 long: invalid samples mark the last entry).  No branch
    and an unsigned index: three times faster than testing the mask."""
    image = image_grid.ravel()
    for k in range(image.size):
        present[np.uint64(image[k])] = True


@njit(cache=True, nogil=True)
def value_range(z_grid, valid_grid):
    """(every valid value an integer below 2**44, min, max) of a frame that
    :func:`scan` could not fit."""
    z, valid = z_grid.ravel(), valid_grid.ravel()
    integral = True
    low, high = np.inf, -np.inf
    for k in range(z.size):
        if valid[k]:
            v = z[k]
            low = min(low, v)
            high = max(high, v)
            if integral and (v != np.floor(v) or abs(v) >= 2.0 ** 44):
                integral = False
    return integral, low, high


@njit(cache=True, nogil=True)
def histogram(z, valid, low, span):
    """How many valid samples take each integer value low .. low + span - 1."""
    counts = np.zeros(span, np.int64)
    rows, cols = z.shape
    for r in range(rows):
        for c in range(cols):
            if valid[r, c]:
                counts[np.int64(z[r, c]) - low] += 1
    return counts


@njit(cache=True, nogil=True)
def count_values(image_grid, counts):
    """Add one to ``counts[v]`` for the value v of every sample of an image :func:`scan`
    fitted (TABLE_SPAN + 1 long: invalid samples count in the last entry); the lossy
    levels are placed by these counts (:func:`cover_levels`)."""
    image = image_grid.ravel()
    for k in range(image.size):
        counts[np.uint64(image[k])] += 1


@njit(cache=True, nogil=True)
def assign_levels(z_grid, valid_grid, table, low, image_grid):
    """Fill ``image_grid`` with each valid integer sample's entry in ``table`` (at
    value - low), 0 elsewhere: for integer frames :func:`scan` could not write (values
    outside the table)."""
    z, valid, image = z_grid.ravel(), valid_grid.ravel(), image_grid.ravel()
    for k in range(image.size):
        i = np.uint64(k)
        image[i] = table[np.uint64(np.int64(z[i]) - low)] if valid[i] else 0


@njit(cache=True, inline="always")
def _level_step(value, absolute, relative_error, half):
    """How far (in units) a level may lie from ``value``, either side, floored."""
    return max(absolute, np.int64(np.floor(relative_error * (value - half) - half)))


@njit(cache=True, nogil=True)
def _cover_greedy(values, counts, absolute, relative_error, half, limit, levels):
    """Fewest levels, greedy from the bottom; fills ``levels``, returns (how many, their
    squared error in units**2 weighted by ``counts``).

    The greedy pass fixes which values each level covers: from the lowest value not
    yet covered, everything the highest admissible level would reach.  The level
    itself is then placed at the rounded mean of the values it covers, weighted by
    how many samples take each, and clipped to the range where it still covers every
    one of them: the level of least squared error for those samples.  A level that
    covers one value is that value (error 0), and a full run of 2e + 1 values is
    coded as a centred uniform quantiser codes it.  Placing it at the edge of the
    range instead (lowest value + bound) moved every sample of a sparse frame by the
    whole bound."""
    n = start = 0
    squared = np.float64(0.0)
    while start < values.size and n < limit:
        low = values[start]
        highest = low + _level_step(low, absolute, relative_error, half)
        top = highest + absolute
        if relative_error:
            top = max(top, np.int64(np.floor((highest - half * (1 + relative_error)) / (1 - relative_error)
                                             - 1e-9)))
        end = start
        while end < values.size and values[end] <= top:
            end += 1
        level, error = _placed_level(values, counts, start, end, absolute, relative_error, half)
        levels[n] = level
        squared += error
        n += 1
        start = end
    return n, squared


@njit(cache=True, inline="always")
def _placed_level(values, counts, start, end, absolute, relative_error, half):
    """(level, squared error) of the count-weighted level over values[start:end]."""
    low, last = values[start], values[end - 1]
    weight = moment = np.float64(0.0)
    for k in range(start, end):
        weight += counts[k]
        moment += np.float64(counts[k]) * np.float64(values[k] - low)
    level = low + np.int64(np.floor(moment / weight + 0.5)) if weight > 0 else low
    lowest = max(low, last - _level_step(last, absolute, relative_error, half))
    level = min(max(level, lowest), min(low + _level_step(low, absolute, relative_error, half), last))
    error = np.float64(0.0)
    for k in range(start, end):
        d = np.float64(values[k] - level)
        error += np.float64(counts[k]) * d * d
    return level, error


@njit(cache=True, nogil=True)
def _cover_lagrangian(values, steps, sums, cost, levels):
    """The partition of least (squared error + ``cost`` x levels), by dynamic
    programming over the sorted values (a group is any run one level can cover);
    fills ``levels`` and returns (how many, their squared error).  ``steps`` is each
    value's :func:`_level_step`; ``sums`` are the prefix sums of the counts, and of
    the counts times the values (less the first) and their squares, so a group's
    level and error cost O(1)."""
    n = values.size
    base = values[0]
    total = np.zeros(n + 1)
    best = np.zeros(n + 1, np.int64)
    back = np.zeros(n + 1, np.int64)
    placed = np.zeros(n + 1, np.int64)
    squared = np.zeros(n + 1)
    for i in range(1, n + 1):
        last = values[i - 1]
        lowest = last - steps[i - 1]
        total[i] = np.inf
        j = i - 1
        while j >= 0:
            low = values[j]
            highest = min(low + steps[j], last)
            if highest < lowest:
                break
            weight = sums[0, i] - sums[0, j]
            moment = sums[1, i] - sums[1, j]
            level = base + np.int64(np.floor(moment / weight + 0.5)) if weight > 0 else low
            level = min(max(level, max(lowest, low)), highest)
            x = np.float64(level - base)
            error = max(sums[2, i] - sums[2, j] - 2.0 * x * moment + x * x * weight, 0.0)
            candidate = total[j] + error + cost
            if candidate < total[i] or (candidate == total[i] and best[j] + 1 < best[i]):
                total[i], best[i], back[i], placed[i] = candidate, best[j] + 1, j, level
                squared[i] = squared[j] + error
            j -= 1
    count = best[n]
    i = n
    for k in range(count - 1, -1, -1):
        levels[k] = placed[i]
        i = back[i]
    return count, squared[n]


#: Bisection steps on the cost of a level, geometric from 1e-3 to the fewest levels'
#: error: 10 find it within about 2 %.  Each is a pass over the distinct values.
_COST_STEPS = 10


@njit(cache=True, nogil=True)
def cover_levels(values, counts, max_error_units, relative_error, half, limit):
    """Levels over sorted distinct ``values`` (see ``compact.levels._cover``): every value
    within its bound of one, the fewest levels whose squared error is no worse than
    a uniform quantiser's at the same bound, each placed at the count-weighted mean
    of what it covers.  Stops after ``limit`` levels.

    A uniform quantiser of 2b + 1 integer steps has a mean squared error of
    ((2b + 1)**2 - 1) / 12 on densely spread values.  The fewest levels reach it
    on most frames; on values spread on a lattice (a Kinect's disparity steps 2 or
    3 mm apart) they do not, and a Lagrangian search over the cost of a level then
    adds the levels that bring it there, as few as it can."""
    absolute = np.int64(np.floor(max_error_units - half))
    allowed = np.float64(0.0)
    for k in range(values.size):
        b = np.float64(2 * _level_step(values[k], absolute, relative_error, half) + 1)
        allowed += np.float64(counts[k]) * (b * b - 1.0) / 12.0
    levels = np.empty(min(values.size, limit), np.int64)
    n, squared = _cover_greedy(values, counts, absolute, relative_error, half, limit, levels)
    if squared <= allowed or n >= limit:
        return levels[:n]
    # Bisect (geometrically) on the cost of a level: near 0 a level per value (no
    # error); at the greedy pass's whole squared error no split pays, which gives
    # the fewest levels.
    steps = np.empty(values.size, np.int64)
    sums = np.zeros((3, values.size + 1))
    for k in range(values.size):
        steps[k] = _level_step(values[k], absolute, relative_error, half)
        c, x = np.float64(counts[k]), np.float64(values[k] - values[0])
        sums[0, k + 1] = sums[0, k] + c
        sums[1, k + 1] = sums[1, k] + c * x
        sums[2, k + 1] = sums[2, k] + c * x * x
    trial = np.empty(values.size, np.int64)
    low_cost, high_cost = 1e-3, squared + 1.0
    fewest = n                      # levels of the best partition known to miss the target
    best = np.empty(0, np.int64)
    for _ in range(_COST_STEPS):
        cost = np.sqrt(low_cost * high_cost)
        m, error = _cover_lagrangian(values, steps, sums, cost, trial)
        if error <= allowed:
            low_cost = cost
            best = trial[:m].copy()
            if m <= fewest + 1:
                break               # one level more than a partition that misses: none fewer meets it
        else:
            high_cost = cost
            fewest = max(fewest, m)
    if best.size == 0:
        m, _ = _cover_lagrangian(values, steps, sums, 0.0, trial)
        best = trial[:m].copy()
    return best[:limit]


@njit(cache=True, nogil=True)
def reconstruct(image_grid, valid_grid, levels, unit, z_grid):
    """Fill ``z_grid`` with each valid sample's level (``levels[index] * unit`` mm,
    the decoder's value), NaN elsewhere: the encoder's copy of the decoded frame."""
    image, valid, z = image_grid.ravel(), valid_grid.ravel(), z_grid.ravel()
    for k in range(z.size):
        z[k] = np.float64(levels[np.uint64(image[k])]) * unit if valid[k] else np.nan


@njit(cache=True, nogil=True)
def reference_index(reference_grid, low, table, index_grid, valid_grid):
    """Level index of every valid sample of an integer reference (``index_grid``) and
    the reference mask (``valid_grid``), for a delta frame in 1 mm units.

    ``table`` is the nearest level of every integer ``low .. low + table.size - 1``,
    the current frame's level range: a value in it is looked up, and one below or
    above takes the first or last level (the nearest, as no level lies beyond).
    Invalid samples get index 0: the walks read a reference index only where the
    reference is valid."""
    z, index, valid = reference_grid.ravel(), index_grid.ravel(), valid_grid.ravel()
    last = np.float64(table.size - 1)
    for k in range(z.size):
        v = z[k]
        ok = v == v
        valid[k] = ok
        offset = min(max((v if ok else low) - low, 0.0), last)
        index[k] = table[np.uint64(np.int64(offset))]
