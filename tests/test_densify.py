"""Section 2.5 densification: Laplace against harmonic functions, cubic against cubics."""

import numpy as np
import pytest

from surfpatch.codec import Grid, densify
from surfpatch.codec.densify import laplace_strips


def _dense_and_sparse(u, rows, cols, k1, k2, m):
    x = np.arange(cols) * k2
    y = np.arange((rows - 1) * (m + 1) + 1) * k1 / (m + 1)
    X, Y = np.meshgrid(x, y)
    dense = u(X, Y)
    return dense, Grid(dense[::m + 1], k1, k2)


@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_laplace_strip_reproduces_x2_minus_y2_on_an_anisotropic_grid(m):
    """u = x^2 - y^2 is harmonic, and the 5-point stencil is exact on quadratics, so
    with exact Dirichlet data the discrete solution is u itself."""
    dy, dx, n = 3.0 / (m + 1), 0.25, 57
    X, Y = np.meshgrid(np.arange(n + 2) * dx + 7.0, np.arange(m + 2) * dy - 2.0)
    u = X ** 2 - Y ** 2
    # Two strips side by side, solved in one call.
    top = np.concatenate([u[0, 1:-1], u[0, 1:-1]])
    bottom = np.concatenate([u[-1, 1:-1], u[-1, 1:-1]])
    left = np.stack([u[1:-1, 0]] * 2)
    right = np.stack([u[1:-1, -1]] * 2)
    strip = np.repeat([0, 1], n)
    solution = laplace_strips(top, bottom, left, right, strip, np.array([n, n]), dy, dx)
    np.testing.assert_allclose(solution[:n].T, u[1:-1, 1:-1], atol=1e-9)
    np.testing.assert_allclose(solution[n:].T, u[1:-1, 1:-1], atol=1e-9)


def test_laplace_uses_the_true_spacings():
    """With dx != dy, u = x^2 - y^2 is reproduced only when the stencil weights are
    1/dy^2 across rows and 1/dx^2 along them: swap the spacings and the solve misses."""
    m, dy, dx, n = 3, 0.75, 0.25, 30
    X, Y = np.meshgrid(np.arange(n + 2) * dx, np.arange(m + 2) * dy)
    u = X ** 2 - Y ** 2
    args = (u[0, 1:-1], u[-1, 1:-1], u[1:-1, 0][None], u[1:-1, -1][None], np.zeros(n, int), np.array([n]))
    assert np.max(np.abs(laplace_strips(*args, dy, dx).T - u[1:-1, 1:-1])) < 1e-9
    assert np.max(np.abs(laplace_strips(*args, dx, dy).T - u[1:-1, 1:-1])) > 1e-3


@pytest.mark.parametrize("method", ["laplace", "cubic"])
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
    for method in ("laplace", "cubic"):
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
