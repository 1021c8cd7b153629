"""Section 2.5 densification: Laplace against its equation and a direct solve, cubic
against cubics, both against 0.5.0's solver, the directional fill against its
definition, and no bridging in pinhole frames."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import reference_densify
from support import shared
from surfpatch.codec import METHODS, Camera, Grid, densify
from surfpatch.codec.densification import output_rows
from surfpatch.codec.grid import fill_row_gaps, row_spans


def _dense_and_sparse(u, rows, cols, k1, k2, m):
    x = np.arange(cols) * k2
    y = np.arange((rows - 1) * (m + 1) + 1) * k1 / (m + 1)
    X, Y = np.meshgrid(x, y)
    dense = u(X, Y)
    return dense, Grid(dense[::m + 1], k1, k2)


def _residual(grid, out, m, dy, dx):
    """The 5-point Laplace residual at every sample with four neighbours, the plane
    rows as the solve saw them (holes inside a span bridged)."""
    u = out.z_mm.copy()
    u[::m + 1] = fill_row_gaps(grid.z_mm)
    return ((u[:-2, 1:-1] - 2 * u[1:-1, 1:-1] + u[2:, 1:-1]) / dy ** 2
            + (u[1:-1, :-2] - 2 * u[1:-1, 1:-1] + u[1:-1, 2:]) / dx ** 2)


def _solved(grid, m):
    """Mask (of the residual's shape) of the new samples the Laplace solve owns:
    rows between planes, columns strictly inside the overlap of the two planes'
    spans (the run's end columns are Dirichlet data)."""
    first, last = row_spans(~np.isnan(grid.z_mm))
    rows, cols = output_rows(grid.shape[0], m), grid.shape[1]
    mask = np.zeros((rows, cols), dtype=bool)
    for g in range(grid.shape[0] - 1):
        lo, hi = max(first[g], first[g + 1]), min(last[g], last[g + 1])
        if first[g] >= 0 and first[g + 1] >= 0 and hi - lo >= 2:
            mask[g * (m + 1) + 1:(g + 1) * (m + 1), lo + 1:hi] = True
    return mask[1:-1, 1:-1]


@pytest.mark.parametrize("m", [1, 2, 3, 5, 8])
def test_laplace_solves_the_discrete_equation_with_the_true_spacings(m):
    """At every solved sample the 5-point residual with weights 1/dy^2 across rows and
    1/dx^2 along them is zero to rounding; with the spacings swapped it is not."""
    rng = np.random.default_rng(m)
    z = 1000 + np.cumsum(rng.normal(0, 2, (30, 70)), axis=1) + 40 * np.sin(np.arange(30) / 3)[:, None]
    z[rng.random(z.shape) < 0.15] = np.nan
    grid = Grid(z, 3.0, 0.25)
    out = densify(grid, m, "laplace")
    dy, dx = 3.0 / (m + 1), 0.25
    solved = _solved(grid, m)
    assert solved.sum() > 1000
    scale = 1 / dy ** 2 + 1 / dx ** 2
    assert np.max(np.abs(_residual(grid, out, m, dy, dx)[solved])) / scale < 1e-9
    assert np.max(np.abs(_residual(grid, out, m, dx, dy)[solved])) / scale > 1e-3


@pytest.mark.parametrize("k1, k2, m", [(3.0, 0.25, 3), (1.0, 1.0, 1), (0.5, 2.0, 4)])
def test_laplace_equals_a_direct_solve_of_its_definition(k1, k2, m):
    """One gap, against the full matrix of the definition assembled and solved densely."""
    rng = np.random.default_rng(7)
    planes = 800 + np.cumsum(rng.normal(0, 3, (2, 23)), axis=1)
    out = densify(Grid(planes, k1, k2), m, "laplace").z_mm
    np.testing.assert_allclose(out[1:m + 1, [0, -1]], [(1 - t) * planes[0, [0, -1]] + t * planes[1, [0, -1]]
                                                        for t in np.arange(1, m + 1) / (m + 1)], atol=1e-9)
    direct = _direct_laplace(planes[0], planes[1], out[1:m + 1, 0], out[1:m + 1, -1], k1 / (m + 1), k2)
    np.testing.assert_allclose(out[1:m + 1, 1:-1], direct, atol=1e-9)


def _direct_laplace(top, bottom, left, right, dy, dx):
    """Dense solve of the Dirichlet problem on one strip (m rows, len(top) - 2 interior
    columns), by assembling the full matrix: the definition, slowly."""
    m, w = left.shape[0], top.shape[0] - 2
    index = lambda i, j: i * w + j
    a = np.zeros((m * w, m * w))
    rhs = np.zeros(m * w)
    for i in range(m):
        for j in range(w):
            row = index(i, j)
            a[row, row] = -2 / dy ** 2 - 2 / dx ** 2
            for di, dj, weight in ((-1, 0, dy), (1, 0, dy), (0, -1, dx), (0, 1, dx)):
                ii, jj = i + di, j + dj
                if 0 <= ii < m and 0 <= jj < w:
                    a[row, index(ii, jj)] = 1 / weight ** 2
                elif ii < 0:
                    rhs[row] -= top[j + 1] / weight ** 2
                elif ii >= m:
                    rhs[row] -= bottom[j + 1] / weight ** 2
                elif jj < 0:
                    rhs[row] -= left[i] / weight ** 2
                else:
                    rhs[row] -= right[i] / weight ** 2
    return np.linalg.solve(a, rhs).reshape(m, w)


@pytest.mark.parametrize("method", ["laplace", "cubic"])      # directional: exact on planes only
def test_densify_reproduces_bilinear_harmonic(method):
    """u = a x + b y + c x y is harmonic and linear in y at fixed x, so the linear end
    conditions are exact too: the whole densified grid equals u."""
    u = lambda X, Y: 0.3 * X - 0.2 * Y + 0.05 * X * Y + 400.0
    dense, sparse = _dense_and_sparse(u, 12, 90, 3.0, 0.25, 3)
    out = densify(sparse, 3, method)
    assert out.shape == dense.shape and out.k1_mm == 0.75 and out.k2_mm == 0.25
    np.testing.assert_allclose(out.z_mm, dense, atol=1e-9)


def test_cubic_reproduces_cubics_across_planes():
    u = lambda X, Y: 0.01 * Y ** 3 - 0.2 * Y ** 2 + Y + np.sin(X)
    dense, sparse = _dense_and_sparse(u, 9, 40, 2.0, 0.5, 3)
    np.testing.assert_allclose(densify(sparse, 3, "cubic").z_mm, dense, atol=1e-9)
    # Laplace cannot follow the curvature across planes.
    assert np.max(np.abs(densify(sparse, 3, "laplace").z_mm - dense)) > 1e-2


def test_new_rows_only_over_the_overlap_of_spans():
    z = np.full((3, 10), 5.0)
    z[0, :2] = np.nan       # plane 0 valid on columns 2..9
    z[1, 7:] = np.nan       # plane 1 valid on columns 0..6
    z[2, :] = np.nan        # plane 2 empty: no rows below plane 1
    for method in METHODS:
        out = densify(Grid(z, 2.0, 1.0), 2, method)
        assert out.shape == (7, 10)
        for row in (1, 2):
            assert np.array_equal(out.valid[row], (np.arange(10) >= 2) & (np.arange(10) <= 6))
        assert not out.valid[4:6].any()
        np.testing.assert_array_equal(np.isnan(out.z_mm[::3]), np.isnan(z))


def test_m_zero_and_single_plane_are_identity():
    z = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(densify(Grid(z), 0).z_mm, z)
    np.testing.assert_array_equal(densify(Grid(z[:1]), 3).z_mm, z[:1])


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown densification method"):
        densify(Grid(np.zeros((2, 2))), 1, "spline")
    with pytest.raises(ValueError, match=">= 0"):
        densify(Grid(np.zeros((2, 2))), -1)


# ---------------------------------------------------------------- against 0.5.0's solver

@st.composite
def grids_with_holes(draw):
    rows = draw(st.integers(2, 9))
    cols = draw(st.integers(1, 30))
    z = draw(arrays(np.float64, (rows, cols), elements=st.floats(-3000, 3000, allow_nan=False)))
    z = np.where(draw(arrays(np.bool_, (rows, cols))), np.nan, z)
    return Grid(z, draw(st.floats(0.05, 20)), draw(st.floats(0.05, 20)))


@settings(max_examples=200, deadline=None)
@given(grids_with_holes(), st.integers(1, 6), st.sampled_from(["laplace", "cubic"]))
def test_equals_the_previous_solver_on_grids_with_holes(grid, m, method):
    new, old = densify(grid, m, method), reference_densify.densify(grid, m, method)
    np.testing.assert_array_equal(np.isnan(new.z_mm), np.isnan(old.z_mm))
    scale = 1 + np.nanmax(np.abs(grid.z_mm), initial=0)
    np.testing.assert_allclose(new.z_mm, old.z_mm, rtol=0, atol=1e-11 * scale)
    assert (new.k1_mm, new.k2_mm, new.origin_mm) == (old.k1_mm, old.k2_mm, old.origin_mm)


@pytest.mark.parametrize("name", ["kinect_pcl/capture0001_depth_mm.png", "kinect_pcl/person_depth_mm.png",
                                  "kinect_pcl/frame_20121214T142255.814212_depth.tiff",
                                  "azure_kinect_zdepth/TestVector0_Room0.png"])
def test_equals_the_previous_solver_on_real_frames(name):
    from PIL import Image
    depth = np.asarray(Image.open(shared(name))).astype(np.uint16)
    grid = Grid(np.where(depth == 0, np.nan, depth.astype(float)), 1.5, 1.1)
    for m, method in ((3, "laplace"), (1, "laplace"), (3, "cubic"), (5, "cubic")):
        new, old = densify(grid, m, method).z_mm, reference_densify.densify(grid, m, method).z_mm
        np.testing.assert_array_equal(np.isnan(new), np.isnan(old))
        assert np.nanmax(np.abs(new - old)) < 1e-8, (m, method)


def test_cubic_is_the_lagrange_polynomial_through_four_planes():
    rng = np.random.default_rng(3)
    z = 500 + rng.normal(0, 20, (6, 15))
    m = 3
    out = densify(Grid(z, 2.0, 1.0), m, "cubic").z_mm
    for g in range(5):
        start = min(max(g - 1, 0), 6 - 4)
        for i in range(1, m + 1):
            t = g + i / (m + 1)
            for j in range(15):
                coefficients = np.polyfit(np.arange(start, start + 4), z[start:start + 4, j], 3)
                assert abs(out[g * (m + 1) + i, j] - np.polyval(coefficients, t)) < 1e-8


# ---------------------------------------------------------------- pinhole frames: no bridging

CAMERA = dict(fx=525.0, fy=525.0, cx=319.5, cy=239.5)


def _camera_grid(z):
    rows, cols = z.shape
    return Grid(z, 1.0, 1.0, camera=Camera(**CAMERA, width=cols, height=rows))


@pytest.mark.parametrize("method", METHODS)
def test_an_invalid_band_between_two_depths_stays_a_hole(method):
    """A person at 1 m left of a shadow band, the wall at 2 m right of it: without a
    camera the band is bridged (the paper's reading); a pinhole frame keeps it empty."""
    z = np.full((20, 60), 2000.0)
    z[:, :25] = 1000.0
    z[:, 25:32] = np.nan
    bare = densify(Grid(z, 1.0, 1.0), 3, method)
    assert bare.valid[1:-1:4, 25:32].all()                        # bridged, as documented
    dense = densify(_camera_grid(z), 3, method)
    assert not dense.valid[:, 25:32].any()
    # Either side is a plane at its own depth: Laplace and cubic both reproduce it exactly.
    np.testing.assert_allclose(dense.z_mm[:, :25], 1000.0, atol=1e-9)
    np.testing.assert_allclose(dense.z_mm[:, 32:], 2000.0, atol=1e-9)
    assert dense.valid[:, :25].all() and dense.valid[:, 32:].all()


@pytest.mark.parametrize("method", METHODS)
def test_a_depth_edge_along_the_rows_is_not_smoothed_across(method):
    """No hole at all, but a step from 1 m to 2 m between two columns: the Laplace runs
    split there, so the new rows on each side keep their own depth."""
    z = np.full((12, 40), 2000.0)
    z[:, :20] = 1000.0 + np.arange(12)[:, None] * 0.5             # a gentle slope across planes
    dense = densify(_camera_grid(z), 3, method)
    assert dense.valid.all()
    left, right = dense.z_mm[:, :20], dense.z_mm[:, 20:]
    assert left.max() < 1006
    np.testing.assert_allclose(right, 2000.0, atol=1e-9)
    bare = densify(Grid(z, 1.0, 1.0), 3, "laplace")
    assert np.abs(bare.z_mm[:, 19] - (1000 + np.arange(bare.shape[0]) * 0.125)).max() > 10    # bled across


@pytest.mark.parametrize("method", METHODS)
def test_a_depth_edge_between_planes_gets_no_new_rows(method):
    z = np.full((10, 30), 1000.0)
    z[5:] = 3000.0                                                # planes 4 and 5 straddle an edge
    dense = densify(_camera_grid(z), 3, method)
    assert not dense.valid[4 * 4 + 1:5 * 4].any()                 # the gap between planes 4 and 5
    assert dense.valid[:4 * 4 + 1].all() and dense.valid[5 * 4:].all()
    # A step within the limit (20 pixel footprints, 20 z / f: 38 mm at 1 m) is surface.
    z[5:] = 1000.0 + 30.0
    assert densify(_camera_grid(z), 3, method).valid.all()


def test_the_cubic_falls_back_to_linear_across_an_edge_in_its_stencil():
    z = np.full((8, 10), 1000.0) + np.arange(8)[:, None] * 2.0
    z[0] = 4000.0                                                 # an edge between planes 0 and 1
    dense = densify(_camera_grid(z), 3, "cubic").z_mm
    # Gap 1 (planes 1-2) would reach plane 0 with the cubic: it is linear instead.
    np.testing.assert_allclose(dense[5:8, 0], 1002.0 + np.array([0.5, 1.0, 1.5]), atol=1e-9)


# ---------------------------------------------------------------- the directional fill


def _directional_reference(grid, m, reach=4, sharpness=4, window=1, eps_per_mm=1e-4):
    """The definition in :mod:`surfpatch.codec.kernels.densify`, sample by sample, on a
    grid without holes or camera (so every column is linked and nothing is bridged)."""
    z, (n, cols) = grid.z_mm, grid.shape
    out = np.full((output_rows(n, m), cols), np.nan)
    out[::m + 1] = z

    def read(row, x):
        if x < 0 or x > cols - 1:
            return np.nan
        left = int(np.floor(x))
        return row[left] if x == left else (left + 1 - x) * row[left] + (x - left) * row[left + 1]

    for g in range(n - 1):
        top, bottom = z[g], z[g + 1]
        for j in range(cols):
            weights = {}
            for d in range(-reach, reach + 1):
                pairs = [(j + w - d, j + w + d) for w in range(-window, window + 1)]
                inside = [(u, v) for u, v in pairs if 0 <= u < cols and 0 <= v < cols]
                if d and len(inside) < len(pairs):
                    continue
                cost = np.mean([abs(top[u] - bottom[v]) for u, v in inside])
                weights[d] = 1 / (cost + eps_per_mm * (abs(top[j]) + abs(bottom[j])) + 1e-12) ** sharpness
            for i in range(1, m + 1):
                t = i / (m + 1)
                total = weight = 0.0
                for d, w in weights.items():
                    a, b = read(top, j - 2 * d * t), read(bottom, j + 2 * d * (1 - t))
                    if not np.isnan(a + b):
                        total, weight = total + w * ((1 - t) * a + t * b), weight + w
                out[g * (m + 1) + i, j] = total / weight
    return out


@pytest.mark.parametrize("m", [1, 3, 4])
def test_the_directional_fill_is_its_definition(m):
    rng = np.random.default_rng(11)
    z = 800 + np.cumsum(rng.normal(0, 3, (6, 23)), axis=1)
    grid = Grid(z, 3.0, 1.0)
    np.testing.assert_allclose(densify(grid, m, "directional").z_mm, _directional_reference(grid, m),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(densify(grid, m, "directional", reach=2, sharpness=2).z_mm,
                               _directional_reference(grid, m, 2, 2), rtol=0, atol=1e-9)


def test_the_directional_fill_is_exact_on_planes_with_and_without_a_camera():
    u = lambda X, Y: 600.0 + 0.4 * X - 0.3 * Y
    dense, sparse = _dense_and_sparse(u, 10, 50, 3.0, 1.0, 3)
    np.testing.assert_allclose(densify(sparse, 3, "directional").z_mm, dense, rtol=0, atol=1e-9)
    framed = densify(_camera_grid(sparse.z_mm).replace(k1_mm=3.0), 3, "directional")
    np.testing.assert_allclose(framed.z_mm, dense, rtol=0, atol=1e-9)


def test_the_directional_fill_is_linear_where_the_surface_varies_across_rows_only():
    """Every line through a sample reads the same two depths: the fill is the linear
    interpolation, where the cubic follows the curvature (and Laplace too, here)."""
    u = lambda X, Y: 500.0 + 0.02 * Y ** 2 + 0 * X
    dense, sparse = _dense_and_sparse(u, 8, 30, 3.0, 0.5, 3)
    t = (np.arange(dense.shape[0]) % 4) / 4
    top = np.repeat(sparse.z_mm, 4, axis=0)[:dense.shape[0]]
    bottom = np.repeat(np.vstack([sparse.z_mm[1:], sparse.z_mm[-1:]]), 4, axis=0)[:dense.shape[0]]
    np.testing.assert_allclose(densify(sparse, 3, "directional").z_mm, (1 - t[:, None]) * top + t[:, None] * bottom,
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("d", [1, 2, 4])
def test_the_directional_fill_follows_an_edge_that_crosses_the_gap_at_a_slant(d):
    """A 40 mm step whose edge moves 2 d columns a gap (a silhouette at a slant; no
    camera, so the fills cross it): only along the line from j - d to j + d do the
    planes agree, so the new rows put the edge where it is (to within a tenth of the
    step, where every line reads whole columns: the lines that jump the edge weigh
    in a little); the vertical fills (Laplace, the cubic) smear it over 2 d columns."""
    rows, cols, m = 5, 60, 3
    y = np.arange(output_rows(rows, m)) / (m + 1)                   # in gaps
    x = np.arange(cols)
    edge = 20 + 2 * d * y[:, None]
    dense = 1000.0 + 40.0 * np.clip(x[None, :] - edge + 0.5, 0, 1)   # a one-column ramp at the edge
    grid = Grid(dense[::m + 1], 3.0, 1.0)
    error = {method: np.abs(densify(grid, m, method).z_mm - dense)[:, 5:55] for method in METHODS}
    if d % 2 == 0:
        assert error["directional"].max() < 0.1 * 40
    assert np.sqrt(np.mean(error["directional"] ** 2)) < 0.7 * min(np.sqrt(np.mean(error[k] ** 2))
                                                                  for k in ("laplace", "cubic"))
    assert min(error["laplace"].max(), error["cubic"].max()) > 10.0


def test_the_directional_fill_fills_exactly_laplaces_samples_on_real_frames():
    """Holes, camera edges and bridges: the directional fill's samples are Laplace's,
    and none is inside an invalid band."""
    from PIL import Image
    depth = np.asarray(Image.open(shared("kinect_pcl/capture0001_depth_mm.png"))).astype(float)
    z = np.where(depth == 0, np.nan, depth)[::4]
    for grid in (Grid(z, 4.0, 1.0), _camera_grid(z).replace(k1_mm=4.0)):
        holes = np.isnan(densify(grid, 3, "laplace").z_mm)
        directional = densify(grid, 3, "directional").z_mm
        np.testing.assert_array_equal(np.isnan(directional), holes)
        np.testing.assert_array_equal(directional[::4], grid.z_mm)


@pytest.mark.parametrize("reach, sharpness", [(-1, 4), (17, 4), (4, 0), (4, 9)])
def test_directional_settings_outside_their_range_are_refused(reach, sharpness):
    with pytest.raises(ValueError, match="reach"):
        densify(Grid(np.full((3, 4), 500.0)), 1, "directional", reach=reach, sharpness=sharpness)


@pytest.mark.parametrize("pitch", [1e-300, 1e-150, 1e150, 1e300])
def test_a_pitch_the_stencil_cannot_weigh_is_refused(pitch):
    with pytest.raises(ValueError, match="outside"):
        densify(Grid(np.full((3, 4), 1000.0), pitch, 1.0), 3)
    with pytest.raises(ValueError, match="outside"):
        densify(Grid(np.full((3, 4), 1000.0), 1.0, pitch), 1)
