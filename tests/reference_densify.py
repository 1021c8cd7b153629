"""The densifier as 0.5.0 shipped it (banded Cholesky over every strip), kept as the
oracle the compiled kernel is checked against on grids without a camera: same
equation, same output to rounding.  Not product code: only the tests import it."""

import numpy as np
from scipy.linalg import solveh_banded

from surfpatch.codec.grid import fill_row_gaps, row_spans
from surfpatch.codec.names import METHODS


STRIP_SAMPLES = 1 << 18


def output_rows(rows, m):
    """Rows of a grid of ``rows`` planes densified with ``m`` new rows per gap."""
    return rows if m <= 0 or rows < 2 else (rows - 1) * (m + 1) + 1


def densify(grid, m, method="laplace"):
    """Insert ``m`` rows between adjacent planes of ``grid``; returns a new Grid."""
    if method not in METHODS:
        raise ValueError(f"unknown densification method {method!r}: choose one of {', '.join(METHODS)}")
    m = int(m)
    if m < 0:
        raise ValueError(f"the number of new rows per gap must be >= 0, got {m}")
    if m == 0 or grid.shape[0] < 2:
        return grid.replace()
    planes = fill_row_gaps(grid.z_mm)
    first, last = row_spans(~np.isnan(planes))
    # The overlap of each pair of adjacent planes' spans, per gap.
    lo = np.maximum(first[:-1], first[1:])
    hi = np.minimum(last[:-1], last[1:])
    exists = (first[:-1] >= 0) & (first[1:] >= 0) & (lo <= hi)
    gaps, cols = planes.shape[0] - 1, planes.shape[1]
    dense = np.empty((gaps * (m + 1) + 1, cols))
    # In strips of gaps: every gap's new rows depend on its own planes only (and the
    # cubic's on two more), so peak memory is the output and one strip's work.
    step = max(1, STRIP_SAMPLES // ((m + 1) * cols))
    for g0 in range(0, gaps, step):
        g1 = min(gaps, g0 + step)
        if method == "laplace":
            new_rows = _laplace_gaps(planes[g0:g1 + 1], lo[g0:g1], hi[g0:g1], exists[g0:g1], m,
                                     grid.k1_mm / (m + 1), grid.k2_mm)
        else:
            new_rows = _cubic_gaps(planes, lo, hi, exists, m, g0, g1)
        block = dense[g0 * (m + 1):g1 * (m + 1)].reshape(g1 - g0, m + 1, cols)
        block[:, 0] = planes[g0:g1]
        block[:, 1:] = new_rows
    dense[-1] = planes[-1]
    # Plane rows keep the input's own validity (densification fills no hole in a plane).
    dense[::m + 1][np.isnan(grid.z_mm)] = np.nan
    camera = None if grid.camera is None else grid.camera.rows_scaled(m + 1, dense.shape[0])
    return grid.replace(z_mm=dense, k1_mm=grid.k1_mm / (m + 1), camera=camera)


def _linear_new_rows(top, bottom, m):
    """(gaps, m, cols) values interpolated linearly between top and bottom planes."""
    t = (np.arange(1, m + 1) / (m + 1))[None, :, None]
    return (1 - t) * top[:, None, :] + t * bottom[:, None, :]


def _span_mask(lo, hi, exists, cols):
    j = np.arange(cols)
    return exists[:, None] & (j >= lo[:, None]) & (j <= hi[:, None])


def _laplace_gaps(planes, lo, hi, exists, m, dy, dx):
    top, bottom = planes[:-1], planes[1:]
    gaps, cols = top.shape
    # Start from the linear interpolation: it is exact at the overlap's two end columns
    # (the Dirichlet data there) and is what spans of one or two columns get.
    out = _linear_new_rows(top, bottom, m)
    inside = _span_mask(lo, hi, exists, cols)
    out[~np.broadcast_to(inside[:, None, :], out.shape)] = np.nan
    solvable = exists & (hi - lo >= 2)
    if solvable.any():
        g = np.nonzero(solvable)[0]
        left = out[g, :, lo[g]]    # (strips, m): Dirichlet values at the left end
        right = out[g, :, hi[g]]
        # Interior columns lo+1 .. hi-1 of every strip, as (strip, column) pairs.
        widths = hi[g] - lo[g] - 1
        strip = np.repeat(np.arange(g.size), widths)
        offsets = np.arange(widths.sum()) - np.repeat(np.cumsum(widths) - widths, widths)
        col = lo[g][strip] + 1 + offsets
        solution = laplace_strips(top[g[strip], col], bottom[g[strip], col], left, right,
                                  strip, widths, dy, dx)
        out[g[strip], :, col] = solution
    return out


def laplace_strips(top, bottom, left, right, strip, widths, dy, dx):
    """Solve the Dirichlet Laplace problem on many strips of m rows at once.

    ``top`` and ``bottom`` hold, for every interior column of every strip (in strip
    order), the boundary values above and below; ``strip`` says which strip each column
    belongs to and ``widths`` how many interior columns each strip has.  ``left`` and
    ``right`` (strips, m) are the boundary values beyond the first and last interior
    column.  Returns the (columns, m) solution.
    """
    m = left.shape[1]
    n_cols = top.shape[0]
    inv_dy2, inv_dx2 = 1.0 / dy ** 2, 1.0 / dx ** 2
    ends = np.cumsum(widths)
    first_col = np.zeros(n_cols, dtype=bool)
    first_col[ends - widths] = True
    last_col = np.zeros(n_cols, dtype=bool)
    last_col[ends - 1] = True

    # Right-hand side: every known neighbour moved across, per (column, row-in-strip).
    rhs = np.zeros((n_cols, m))
    rhs[:, 0] += top * inv_dy2
    rhs[:, -1] += bottom * inv_dy2
    rhs[first_col] += left * inv_dx2
    rhs[last_col] += right * inv_dx2

    # Upper banded form: ab[m - d, j] holds A[j - d, j].
    size = n_cols * m
    ab = np.zeros((m + 1, size))
    ab[m] = 2 * inv_dy2 + 2 * inv_dx2
    if m >= 2:
        # Coupling to the row below in the same column; none from a column's last row
        # to the next column's first.
        down = np.full((n_cols, m), -inv_dy2)
        down[:, 0] = 0.0
        ab[m - 1] += down.ravel()
    # Coupling to the same row of the next column, except across a strip boundary.
    across = np.where(first_col, 0.0, -inv_dx2)
    ab[0, m:] += np.repeat(across[1:], m)
    if size == 1:       # scipy's ptsv refuses a 1 x 1 system: 0.5.0 failed such a record (ValueError)
        return (rhs.ravel() / ab[m]).reshape(n_cols, m)
    solution = solveh_banded(ab, rhs.ravel(), check_finite=False)
    return solution.reshape(n_cols, m)


def _cubic_gaps(planes, lo, hi, exists, m, g0, g1):
    """New rows of gaps ``g0 .. g1 - 1`` (a stencil reaches the planes around them)."""
    n_planes, cols = planes.shape
    top, bottom = planes[g0:g1], planes[g0 + 1:g1 + 1]
    lo, hi, exists = lo[g0:g1], hi[g0:g1], exists[g0:g1]
    out = _linear_new_rows(top, bottom, m)
    points = min(4, n_planes)
    if points > 2:
        gap = np.arange(g0, g1)
        start = np.clip(gap - 1, 0, n_planes - points)           # (gaps,)
        stencil = start[:, None] + np.arange(points)               # (gaps, points)
        target = gap[:, None] + np.arange(1, m + 1) / (m + 1)      # (gaps, m)
        nodes = stencil[:, None, :].astype(float)                  # (gaps, 1, points)
        # Lagrange weights w_p(t) = prod_{q != p} (t - x_q) / (x_p - x_q).
        weights = np.ones((g1 - g0, m, points))
        for p in range(points):
            for q in range(points):
                if p != q:
                    weights[..., p] *= (target - nodes[..., q]) / (nodes[..., p] - nodes[..., q])
        values = np.einsum("gip,gpc->gic", weights, planes[stencil])
        usable = ~np.isnan(values)
        out[usable] = values[usable]
    inside = _span_mask(lo, hi, exists, cols)
    out[~np.broadcast_to(inside[:, None, :], out.shape)] = np.nan
    return out
