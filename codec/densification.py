"""Densification (section 2.5): new rows between every two adjacent decoded planes.

Between planes r and r+1 (``k1`` apart) ``m`` new rows are inserted, so the output
grid has ``(D1 - 1)(m + 1) + 1`` rows spaced ``k1 / (m + 1)``; plane r lands on
output row ``r (m + 1)`` with its own samples (densification fills no hole in a
plane).  Where the new rows exist depends on what the grid is:

* **a grid without a camera** (a mesh resampled by structured planes, a range grid,
  an orthographic frame): the paper profile's reading (paper notes).  Holes inside a
  plane's valid span [v1, v2] are bridged linearly first, and a new row exists over
  the overlap of its two planes' spans.
* **a pinhole frame** (a grid with a camera): nothing is bridged.  A new sample
  exists only where the samples above and below it are both valid and no farther
  apart in depth than the limit the meshes use (:data:`.meshtext.EDGE_FOOTPRINTS`
  pixel footprints at their mean depth, ``20 z / f``), and the new rows of a gap are
  solved separately on each side of a depth edge along either plane: the surface
  between a person and the wall behind stays a hole.

``laplace``: the discrete Laplace equation on each strip with the true spacings
dy = k1 / (m + 1) across rows and dx = k2 along them::

    (u[i-1,j] - 2 u[i,j] + u[i+1,j]) / dy^2 + (u[i,j-1] - 2 u[i,j] + u[i,j+1]) / dx^2 = 0

with Dirichlet data: the two planes above and below, and at the two ends of each new
row the values interpolated linearly between the planes' end samples.  Solved
exactly (to rounding) by a sine transform across the strip and a tridiagonal solve
along it (:mod:`.kernels.densify`): O(m) work a new sample, no iteration.

``cubic``: the paper's proposed improvement, a cubic (4-point Lagrange) polynomial
through 4 consecutive planes, evaluated column by column at the new rows.  The
stencil is centred on the gap and shifted inward at the first and last gap; where one
of the outer planes is invalid at a column (or, in a pinhole frame, across a depth
edge from its neighbour), that column falls back to the linear interpolation
between the two bounding planes.

``directional`` (ours): at each column the new rows follow the direction along which the
two planes agree best, a weighted average over the lines from column j - d above to
j + d below (d = -4 .. 4), each weighted by 1 / (mean disagreement over 3 columns + a
floor)^4 (:mod:`.kernels.densify` has the definition).  Where a silhouette, a ridge or
the side of a nose crosses a gap at a slant, the new rows follow it instead of
averaging across it; on planes it is exact, and where the surface varies across the rows
only it is the linear interpolation.  Its new samples are exactly Laplace's (the same
links and edges), so the two are compared sample for sample.  On every real input but one
it has the lowest error of the three (``results/densifiers.md``); Laplace stays the
default because on the Azure Kinect room frame the cubic is lower.

All three run in one compiled pass (``nogil``: a receiver's worker threads densify on
every core) whose working memory beyond the output grid is one strip's spectrum
(``m`` x columns) and, without a camera, one bridged copy of the planes.
"""

import numpy as np

from .kernels.densify import CUBIC, DIRECTIONAL, LAPLACE, densify_kernel
from .camera import Camera
from .grid import Grid
from .hints import FloatArray
from .meshtext import EDGE_FOOTPRINTS
from .names import METHODS

__all__ = ["METHODS", "densify", "output_rows", "edge_per_mm", "PITCH_RANGE_MM", "DIRECTIONAL_REACH",
           "DIRECTIONAL_SHARPNESS", "warm_up"]

#: Spacings the stencil can weigh: 1 / pitch^2 times depths and sums of them stay
#: far inside float64 (a hostile header's 1e-300 mm overflowed the old solve).
PITCH_RANGE_MM = (1e-100, 1e100)
_KERNEL_METHODS = {"laplace": LAPLACE, "cubic": CUBIC, "directional": DIRECTIONAL}


def output_rows(rows: int, m: int) -> int:
    """Rows of a grid of ``rows`` planes densified with ``m`` new rows per gap."""
    return rows if m <= 0 or rows < 2 else (rows - 1) * (m + 1) + 1


def edge_per_mm(camera: "Camera | None") -> float:
    """The depth-edge limit of a pinhole frame as a factor of the two depths' sum: a
    step ``|z1 - z2|`` over ``edge_per_mm(camera) * (z1 + z2)`` is an edge, which is
    :data:`.meshtext.EDGE_FOOTPRINTS` pixel footprints at the mean depth (the meshes'
    limit).  0 (no limit) for a grid without a camera."""
    return 0.0 if camera is None else EDGE_FOOTPRINTS / (2.0 * min(camera.fx, camera.fy))


#: The directional fill's reach (D: directions -D .. D columns) and sharpness (S: how
#: strongly the best-agreeing direction wins), chosen by leave-one-out over the real
#: inputs (``benchmarks/densifiers.py``, ``results/densifiers.md``).
DIRECTIONAL_REACH, DIRECTIONAL_SHARPNESS = 4, 4
REACH_RANGE, SHARPNESS_RANGE = (0, 16), (1, 8)


def densify(grid: Grid, m: int, method: str = "laplace", *, reach: int = DIRECTIONAL_REACH,
            sharpness: int = DIRECTIONAL_SHARPNESS) -> Grid:
    """Insert ``m`` rows between adjacent planes of ``grid``; returns a new Grid.
    ``reach`` and ``sharpness`` tune the ``directional`` method (module doc)."""
    if method not in METHODS:
        raise ValueError(f"unknown densification method {method!r}: choose one of {', '.join(METHODS)}")
    m, reach, sharpness = int(m), int(reach), int(sharpness)
    if not (REACH_RANGE[0] <= reach <= REACH_RANGE[1] and SHARPNESS_RANGE[0] <= sharpness <= SHARPNESS_RANGE[1]):
        raise ValueError(f"densify: reach {reach} and sharpness {sharpness} must be within "
                         f"{REACH_RANGE[0]}..{REACH_RANGE[1]} and {SHARPNESS_RANGE[0]}..{SHARPNESS_RANGE[1]}")
    if m < 0:
        raise ValueError(f"the number of new rows per gap must be >= 0, got {m}")
    if m == 0 or grid.shape[0] < 2:
        return grid.replace()
    dy, dx = grid.k1_mm / (m + 1), grid.k2_mm
    if not (PITCH_RANGE_MM[0] <= min(dy, dx) and max(dy, dx) <= PITCH_RANGE_MM[1]):
        raise ValueError(f"densify: a pitch of {grid.k1_mm:g} x {grid.k2_mm:g} mm (new rows {dy:g} mm apart) is "
                         f"outside {PITCH_RANGE_MM[0]:g} .. {PITCH_RANGE_MM[1]:g} mm, where the Laplace stencil's "
                         "weights 1 / pitch^2 stay finite")
    z = np.ascontiguousarray(grid.z_mm, dtype=np.float64)
    dense = np.empty((output_rows(z.shape[0], m), z.shape[1]))
    densify_kernel(z, m, _KERNEL_METHODS[method], dy, dx, edge_per_mm(grid.camera),
                   grid.camera is None, _cubic_weights(m, z.shape[0]), reach, sharpness, dense)
    camera = None if grid.camera is None else grid.camera.rows_scaled(m + 1, dense.shape[0])
    # The kernel writes finite values or NaN only: the grid takes its array as it is.
    return Grid.decoded(dense, grid.k1_mm / (m + 1), grid.k2_mm, grid.origin_mm, grid.pose, camera)


def warm_up() -> None:
    """Load (or compile) the kernel: one call compiles it for every method, m and grid."""
    densify(Grid(np.array([[500.0, 501.0, np.nan], [502.0, 503.0, 504.0]])), 1, "directional")


def _cubic_weights(m: int, planes: int) -> FloatArray:
    """(3, m, P) Lagrange weights of the new rows of a gap through the P = min(4,
    planes) planes of its stencil, by the gap's offset in the stencil (0 at the first
    gap, 1 inside, P - 2 at the last): w_p(t) = prod_{q != p} (t - q) / (p - q)."""
    points = min(4, planes)
    target = np.arange(3)[:, None] + np.arange(1, m + 1)[None, :] / (m + 1)      # (offset, m)
    weights = np.ones((3, m, points))
    for p in range(points):
        for q in range(points):
            if p != q:
                weights[..., p] *= (target - q) / (p - q)
    return weights
