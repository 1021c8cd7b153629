"""Undistortion kernels (:mod:`.camera`), compiled with numba.

plumb_bob is inverted one point at a time by the fixed-point iteration of OpenCV's
``undistortPoints``::

    x <- (x_d - tangential_x(x, y)) / radial(r^2),   y likewise

each point stopping as soon as its step is below the tolerance.  Most points of a real
lens converge in a handful of rounds; the earlier whole-array version went on over
every pixel until the slowest had (50 rounds over 16.7 M pixels, 40 s and 1.9 GB for
one strongly distorted 4096 x 4096 camera).  The work is now at most ``iterations``
rounds a point, with no temporaries.

A point that has not converged within the budget keeps its last iterate if that
distorts back onto its own coordinates (to ``residual_limit``); otherwise it is NaN.
Beyond the fold of a strongly distorted lens no ray maps to the pixel at all, and an
invalid ray is better than a wrong one.
"""

import math

from numba import njit


@njit(cache=True, nogil=True)
def _undistort_point(x_d, y_d, k1, k2, p1, p2, k3, iterations, tolerance, residual_limit):
    x, y = x_d, y_d
    last_step, growing = math.inf, 0
    for _ in range(iterations):
        r2 = x * x + y * y
        inverse_radial = 1.0 / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        x_next = (x_d - (2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x))) * inverse_radial
        y_next = (y_d - (p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)) * inverse_radial
        step = max(abs(x_next - x), abs(y_next - y))
        x, y = x_next, y_next
        if step < tolerance:
            return x, y
        # A contraction's steps shrink: steps that grow (or NaN) twice mean no fixed point
        # here (beyond the lens's fold), so the rest of the budget would be spent for nothing.
        if not step < last_step:
            growing += 1
            if growing == 2:
                break
        last_step = step
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    x_error = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - x_d
    y_error = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - y_d
    if abs(x_error) < residual_limit and abs(y_error) < residual_limit:
        return x, y
    return math.nan, math.nan


@njit(cache=True, nogil=True)
def undistort_points(x_d, y_d, coefficients, iterations, tolerance, residual_limit, x_out, y_out):
    """Undistort the 1-D ``x_d, y_d`` into ``x_out, y_out`` (NaN where no ray maps)."""
    k1, k2, p1, p2, k3 = coefficients[0], coefficients[1], coefficients[2], coefficients[3], coefficients[4]
    for i in range(x_d.size):
        x_out[i], y_out[i] = _undistort_point(x_d[i], y_d[i], k1, k2, p1, p2, k3, iterations, tolerance,
                                              residual_limit)


@njit(cache=True, nogil=True)
def undistort_pixels(fx, fy, cx, cy, coefficients, iterations, tolerance, residual_limit, x_out, y_out):
    """The rays (x, y at z = 1) of every pixel of an image ``x_out.shape`` (rows,
    columns) into ``x_out, y_out`` (NaN where no ray maps)."""
    k1, k2, p1, p2, k3 = coefficients[0], coefficients[1], coefficients[2], coefficients[3], coefficients[4]
    rows, columns = x_out.shape
    for v in range(rows):
        y_d = (v - cy) / fy
        for u in range(columns):
            x_out[v, u], y_out[v, u] = _undistort_point((u - cx) / fx, y_d, k1, k2, p1, p2, k3, iterations,
                                                        tolerance, residual_limit)
