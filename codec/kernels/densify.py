"""Densification kernels (:mod:`.densify`), compiled with numba.

One pass over the gaps writes the whole output grid: each plane row once, and each
gap's new rows over the *runs* of columns where they exist.  A column of a gap is
*linked* when both bounding planes are valid there (and, for a camera frame, their
depths differ by no more than the edge limit); a run is a maximal stretch of linked
columns with no depth edge along either plane between neighbours.  Outside the runs
the new rows are NaN.

Laplace on a run ``[a, b]``: the new rows at its two end columns are the linear
interpolation between the planes (the Dirichlet data there), and the interior
``a + 1 .. b - 1`` solves::

    (u[i-1,j] - 2 u[i,j] + u[i+1,j]) / dy^2 + (u[i,j-1] - 2 u[i,j] + u[i,j+1]) / dx^2 = 0

exactly, by a sine transform across the strip's ``m`` rows (the eigenvectors of the
second difference with Dirichlet ends), which leaves ``m`` independent tridiagonal
systems along the run with constant coefficients.  Their Thomas elimination factors
depend only on the distance from the run's start, so they are worked out once per
call for the widest run and shared by every run of every gap: O(m) work a new
sample for the solve, O(m) for the transforms, no matrix assembled.

Cubic: the 4-point Lagrange polynomial through the planes around the gap (stencil
shifted inward at the first and last gap), where all of them are valid (and, for a
camera frame, each neighbouring pair within the edge limit); else the linear
interpolation between the two bounding planes.

Directional: at each linked column j of a gap, every direction d = -D .. D (a line
from column j - d on the upper plane to j + d on the lower, through column j half-way)
is scored by how well the two planes agree along it, over the columns j - W .. j + W::

    cost_d = mean_w |top[j + w - d] - bottom[j + w + d]|

and a new sample at fraction t of the gap is the average, over the directions, of the
linear interpolation along each line through it (upper plane at column j - 2 d t, lower
at j + 2 d (1 - t), each read linearly between its two neighbours), weighted by
``1 / (cost_d + eps)^S`` with ``eps = EPS_PER_MM * (|top[j]| + |bottom[j]|)``.  A
direction is left out where any sample it reads is invalid, outside the grid, or (in a
camera frame) across a depth edge from its neighbour or its partner on the other plane;
the vertical one (d = 0) is always in.  Where the planes agree along an oblique line (a
silhouette, a ridge, the side of a nose crossing the gap at a slant) the new rows follow
it instead of averaging across it; on a plane every line gives the same value, so the
fill is exact there.  The new samples are exactly where Laplace puts them.
"""

import numpy as np
from numba import njit

LAPLACE, CUBIC, DIRECTIONAL = 0, 1, 2
#: The directional fill's window (W columns each way).
WINDOW = 1
#: Its cost floor, per mm of depth: below about 0.1 mm at 500 mm two lines count as
#: equally good, so noise does not pick one.
EPS_PER_MM = 1e-4
#: Multiply-adds may be fused (FMA) and loops vectorised; nothing that assumes the
#: absence of NaN, which marks every invalid sample.
_FAST = {"contract"}


@njit(cache=True, nogil=True, fastmath=_FAST)
def densify_kernel(z, m, method, dy, dx, edge_per_mm, bridge, weights, reach, sharpness, out):
    """Fill ``out`` ((n - 1)(m + 1) + 1, cols) from the planes ``z`` (n, cols), NaN
    invalid: plane row r at output row r (m + 1) as it is, and the new rows between.
    ``bridge``: the new rows see each plane with its holes inside its valid span
    filled linearly (the paper profile's reading).  ``edge_per_mm`` > 0: two depths
    z1, z2 are *linked* only if ``|z1 - z2| <= edge_per_mm * (z1 + z2)`` (no depth
    edge between them); 0: whenever both are valid.  ``weights`` (3, m, P) are the
    cubic's Lagrange weights by the gap's offset in its stencil of P planes (P = 2:
    linear only).  ``reach`` (D) and ``sharpness`` (S): the directional fill's."""
    n, cols = z.shape
    planes = _bridged(z) if bridge else z
    if method == LAPLACE:
        tables = _sine_tables(m, dy, dx, cols)
        spectrum = np.empty((cols, m))
    if method == DIRECTIONAL:
        weights_d, sums = np.empty((2 * reach + 1, cols)), np.empty((3, cols))
    linked = np.empty(cols, dtype=np.bool_)
    joined = np.empty(cols, dtype=np.bool_)      # column j and j + 1 in one run, or a cubic's stencil usable
    for g in range(n - 1):
        base = g * (m + 1)
        out[base] = z[g]
        top, bottom = planes[g], planes[g + 1]
        if method != CUBIC or edge_per_mm > 0.0:
            _link(top, bottom, edge_per_mm, linked)
        if method == CUBIC:
            _cubic_gap(planes, g, m, weights, edge_per_mm, linked, joined, out)
            continue
        if method == DIRECTIONAL:
            _directional_gap(top, bottom, linked, edge_per_mm, m, base, reach, sharpness, weights_d, sums, out)
            continue
        _linear_gap(top, bottom, linked, edge_per_mm, m, base, out)
        _along(top, bottom, linked, edge_per_mm, joined)
        a = 0
        while a < cols:
            if not linked[a]:
                a += 1
                continue
            b = a
            while joined[b]:
                b += 1
            if b - a >= 2:
                _laplace_run(top, bottom, a, b, m, base, tables, spectrum, out)
            a = b + 1
    out[(n - 1) * (m + 1)] = z[n - 1]


@njit(cache=True, inline="always")
def _limit(z1, z2, edge_per_mm):
    """The largest step between two linked depths; a NaN depth fails any test against it."""
    return edge_per_mm * (z1 + z2) if edge_per_mm > 0.0 else np.inf


@njit(cache=True, inline="always")
def _link(top, bottom, edge_per_mm, linked):
    """Which columns of a gap get new samples (branch-free: NaN compares false)."""
    for j in range(top.shape[0]):
        linked[j] = abs(top[j] - bottom[j]) <= _limit(top[j], bottom[j], edge_per_mm)


@njit(cache=True, inline="always")
def _along(top, bottom, linked, edge_per_mm, joined):
    """``joined[j]``: columns j and j + 1 are in one run (both linked, and no depth
    edge between them along either plane); False at the last column."""
    cols = top.shape[0]
    for j in range(cols - 1):
        joined[j] = (linked[j] & linked[j + 1]
                     & (abs(top[j] - top[j + 1]) <= _limit(top[j], top[j + 1], edge_per_mm))
                     & (abs(bottom[j] - bottom[j + 1]) <= _limit(bottom[j], bottom[j + 1], edge_per_mm)))
    joined[cols - 1] = False


@njit(cache=True)
def _bridged(z):
    """``grid.fill_row_gaps``, the same arithmetic: each hole inside a row's valid
    span is the linear interpolation between the valid samples either side."""
    filled = z.copy()
    n, cols = z.shape
    for r in range(n):
        left = -1
        for c in range(cols):
            if np.isnan(z[r, c]):
                continue
            if left >= 0 and c > left + 1:
                for h in range(left + 1, c):
                    t = (h - left) / (c - left)
                    filled[r, h] = (1 - t) * z[r, left] + t * z[r, c]
            left = c
    return filled


@njit(cache=True, inline="always")
def _linear_gap(top, bottom, linked, edge_per_mm, m, base, out):
    """Every new row of a gap: the linear interpolation where linked, NaN elsewhere
    (the Laplace runs then overwrite their interiors).  Without the edge test,
    linked is both valid, and the interpolation is NaN exactly where it is not."""
    for i in range(m):
        t = (i + 1) / (m + 1)
        row = out[base + 1 + i]
        if edge_per_mm > 0.0:
            for j in range(top.shape[0]):
                value = (1 - t) * top[j] + t * bottom[j]
                row[j] = value if linked[j] else np.nan
        else:
            for j in range(top.shape[0]):
                row[j] = (1 - t) * top[j] + t * bottom[j]


@njit(cache=True)
def _sine_tables(m, dy, dx, width):
    """What every run's solve shares, for runs of up to ``width`` columns.

    ``sine`` (m, m): the orthonormal sine transform across the strip, which turns
    the strip's equations into one tridiagonal system per mode along the run.  For
    each mode, by the distance from the run's start, the Thomas elimination's
    ``above`` and ``below`` (what the planes above and below weigh in the step:
    the transform's first and last column / dy^2 / pivot), ``gains`` (what the
    previous column's value weighs: 1 / dx^2 / pivot) and ``couplings`` (what is
    left after elimination), each (width, m)."""
    sine = np.empty((m, m))
    norm = np.sqrt(2.0 / (m + 1))
    for k in range(m):
        for i in range(m):
            sine[k, i] = norm * np.sin(np.pi * (k + 1) * (i + 1) / (m + 1))
    scale_y, scale_x = 1.0 / (dy * dy), 1.0 / (dx * dx)
    above, below = np.empty((width, m)), np.empty((width, m))
    gains, couplings = np.empty((width, m)), np.empty((width, m))
    for k in range(m):
        diag = 4.0 * np.sin(np.pi * (k + 1) / (2.0 * (m + 1))) ** 2 * scale_y + 2.0 * scale_x
        c = 0.0
        for j in range(width):
            inverse = 1.0 / (diag + scale_x * c)
            above[j, k] = sine[k, 0] * scale_y * inverse
            below[j, k] = sine[k, m - 1] * scale_y * inverse
            gains[j, k] = scale_x * inverse
            c = -scale_x * inverse
            couplings[j, k] = c
    return sine, above, below, gains, couplings


@njit(cache=True, inline="always")
def _laplace_run(top, bottom, a, b, m, base, tables, spectrum, out):
    """Solve the interior columns a + 1 .. b - 1 of one run; its end columns (``out``'s
    linear rows there) are the Dirichlet data.  In the sine basis each end enters one
    right-hand side; the left one is the elimination's starting value, since a step is
    ``above * top + below * bottom + gain * previous``.  Each step is a chain of
    dependent multiply-adds: modes go two at a time, so two chains overlap in the
    processor (measured: one at a time took 1.6 times as long at m = 3, and four at a
    time 3 times as long at m = 1)."""
    sine, above, below, gains, couplings = tables
    width = b - a - 1
    last = width - 1
    for k in range(m):                           # the left end: the starting values
        left = 0.0
        for i in range(m):
            left += sine[k, i] * out[base + 1 + i, a]
        spectrum[0, k] = left
    for k0 in range(0, m, 2):
        if k0 + 1 < m:
            k1 = k0 + 1
            s0, s1 = spectrum[0, k0], spectrum[0, k1]
            for j in range(width):
                z_top, z_bottom = top[a + 1 + j], bottom[a + 1 + j]
                s0 = above[j, k0] * z_top + below[j, k0] * z_bottom + gains[j, k0] * s0
                s1 = above[j, k1] * z_top + below[j, k1] * z_bottom + gains[j, k1] * s1
                spectrum[j, k0], spectrum[j, k1] = s0, s1
        else:
            s0 = spectrum[0, k0]
            for j in range(width):
                s0 = above[j, k0] * top[a + 1 + j] + below[j, k0] * bottom[a + 1 + j] + gains[j, k0] * s0
                spectrum[j, k0] = s0
    for k in range(m):                           # the right end enters the last step only
        right = 0.0
        for i in range(m):
            right += sine[k, i] * out[base + 1 + i, b]
        spectrum[last, k] += right * gains[last, k]
    for k0 in range(0, m, 2):
        if k0 + 1 < m:
            k1 = k0 + 1
            s0, s1 = spectrum[last, k0], spectrum[last, k1]
            for j in range(last - 1, -1, -1):
                s0 = spectrum[j, k0] - couplings[j, k0] * s0
                s1 = spectrum[j, k1] - couplings[j, k1] * s1
                spectrum[j, k0], spectrum[j, k1] = s0, s1
        else:
            s0 = spectrum[last, k0]
            for j in range(last - 1, -1, -1):
                s0 = spectrum[j, k0] - couplings[j, k0] * s0
                spectrum[j, k0] = s0
    for i in range(m):                           # back from the sine basis
        row = out[base + 1 + i]
        for j in range(width):
            value = 0.0
            for k in range(m):
                value += sine[i, k] * spectrum[j, k]
            row[a + 1 + j] = value


@njit(cache=True, inline="always")
def _cubic_gap(planes, g, m, weights, edge_per_mm, linked, usable, out):
    """The new rows of gap g: the Lagrange polynomial where its whole stencil is
    linked plane to plane, the linear interpolation where only the two bounding
    planes are, NaN elsewhere.  Without the edge test, linked is valid: the
    polynomial is NaN exactly where a plane of the stencil is invalid, and the
    interpolation where a bounding plane is, so no flag is needed."""
    n, cols = planes.shape
    points = weights.shape[2]
    start = min(max(g - 1, 0), n - points)
    offset = g - start
    base = g * (m + 1)
    top, bottom = planes[g], planes[g + 1]
    p0, p1 = planes[start], planes[start + 1]
    p2 = planes[start + 2] if points > 2 else p1
    p3 = planes[start + 3] if points > 3 else p1
    if edge_per_mm > 0.0:
        for j in range(cols):
            usable[j] = linked[j] & (abs(p0[j] - p1[j]) <= edge_per_mm * (p0[j] + p1[j])) \
                & (abs(p1[j] - p2[j]) <= edge_per_mm * (p1[j] + p2[j])) \
                & (abs(p2[j] - p3[j]) <= edge_per_mm * (p2[j] + p3[j]))
    for i in range(m):
        t = (i + 1) / (m + 1)
        row = out[base + 1 + i]
        w0, w1 = weights[offset, i, 0], weights[offset, i, 1]
        w2 = weights[offset, i, 2] if points > 2 else 0.0
        w3 = weights[offset, i, 3] if points > 3 else 0.0
        if edge_per_mm > 0.0:
            for j in range(cols):
                value = w0 * p0[j] + w1 * p1[j] + w2 * p2[j] + w3 * p3[j]
                linear = (1 - t) * top[j] + t * bottom[j]
                value = value if usable[j] else linear
                row[j] = value if linked[j] else np.nan
        else:
            for j in range(cols):
                value = w0 * p0[j] + w1 * p1[j] + w2 * p2[j] + w3 * p3[j]
                row[j] = (1 - t) * top[j] + t * bottom[j] if np.isnan(value) else value


@njit(cache=True, inline="always")
def _sharpened(cost, sharpness):
    """``1 / cost^sharpness`` by multiplications."""
    weight = 1.0
    for _ in range(sharpness):
        weight *= cost
    return 1.0 / weight


@njit(cache=True, inline="always")
def _direction_weights(top, bottom, linked, reach, sharpness, weights, steps):
    """``weights[k, j]``: what direction d = k - reach weighs at column j (0: left out).
    ``steps`` (cols): scratch for |top[u - d] - bottom[u + d]| along the row, NaN where
    either is invalid or outside the grid; a window of 2 WINDOW + 1 of them is the cost
    (the vertical's over its valid ones, any other's only if all are valid)."""
    cols = top.shape[0]
    for k in range(2 * reach + 1):
        d = k - reach
        for u in range(cols):
            steps[u] = abs(top[u - d] - bottom[u + d]) if 0 <= u - d < cols and 0 <= u + d < cols else np.nan
        for j in range(cols):
            total, terms = 0.0, 0
            if d == 0:
                for u in range(max(0, j - WINDOW), min(cols, j + WINDOW + 1)):
                    if steps[u] == steps[u]:
                        total += steps[u]
                        terms += 1
            elif WINDOW <= j < cols - WINDOW:
                for u in range(j - WINDOW, j + WINDOW + 1):
                    total += steps[u]            # NaN when any is: then no weight
                terms = 2 * WINDOW + 1
            eps = EPS_PER_MM * (abs(top[j]) + abs(bottom[j])) + 1e-12
            weight = _sharpened(total / terms + eps, sharpness) if terms > 0 and linked[j] else 0.0
            weights[k, j] = weight if weight == weight else 0.0


@njit(cache=True, inline="always")
def _along_line(top, bottom, weights, d, t, edge_per_mm, total, weight):
    """Add direction d's reads at fraction t to ``total`` and ``weight``: the upper plane
    at column j - 2 d t, the lower at j + 2 d (1 - t), each linear between its two
    neighbour columns (the same fraction for every j), where both are valid, inside the
    grid and (edge test) linked to their neighbour and to each other.  Written out, not
    through a helper returning NaN: that took 12 times as long."""
    cols = top.shape[0]
    shift_top, shift_bottom = -2.0 * d * t, 2.0 * d * (1.0 - t)
    offset_top, offset_bottom = int(np.floor(shift_top)), int(np.floor(shift_bottom))
    frac_top, frac_bottom = shift_top - offset_top, shift_bottom - offset_bottom
    step_top, step_bottom = (1 if frac_top > 0.0 else 0), (1 if frac_bottom > 0.0 else 0)
    first = max(0, -offset_top, -offset_bottom)
    last = min(cols - 1 - offset_top - step_top, cols - 1 - offset_bottom - step_bottom)
    for j in range(first, last + 1):
        w = weights[j]
        if w == 0.0:
            continue
        a0, a1 = top[j + offset_top], top[j + offset_top + step_top]
        b0, b1 = bottom[j + offset_bottom], bottom[j + offset_bottom + step_bottom]
        a = (1.0 - frac_top) * a0 + frac_top * a1
        b = (1.0 - frac_bottom) * b0 + frac_bottom * b1
        if edge_per_mm > 0.0:
            usable = (abs(a0 - a1) <= edge_per_mm * (a0 + a1)) & (abs(b0 - b1) <= edge_per_mm * (b0 + b1)) \
                & (abs(a - b) <= edge_per_mm * (a + b))
        else:
            usable = (a == a) & (b == b)         # both valid (NaN is not equal to itself)
        if usable:
            total[j] += w * ((1 - t) * a + t * b)
            weight[j] += w


@njit(cache=True, nogil=True, fastmath=_FAST)
def _directional_gap(top, bottom, linked, edge_per_mm, m, base, reach, sharpness, weights, sums, out):
    """The new rows of one gap by the directional fill (module doc); NaN where not
    linked.  Direction by direction along whole rows: a line's reads sit at the same
    fraction of a column for every j (``weights``, ``sums``: scratch, (2 reach + 1,
    cols) and (3, cols))."""
    cols = top.shape[0]
    _direction_weights(top, bottom, linked, reach, sharpness, weights, sums[2])
    total, weight = sums[0], sums[1]
    for i in range(m):
        t = (i + 1) / (m + 1)
        row = out[base + 1 + i]
        for j in range(cols):
            total[j] = weights[reach, j] * ((1 - t) * top[j] + t * bottom[j])
            weight[j] = weights[reach, j]
        for k in range(2 * reach + 1):
            if k != reach:
                _along_line(top, bottom, weights[k], k - reach, t, edge_per_mm, total, weight)
        for j in range(cols):
            if linked[j]:
                row[j] = total[j] / weight[j] if weight[j] > 0.0 else (1 - t) * top[j] + t * bottom[j]
            else:
                row[j] = np.nan
