"""Undistortion kernels (:mod:`.camera`), compiled with numba.

Brown-Conrady lenses (plumb_bob, and rational_polynomial, of which plumb_bob is the
case k4 = k5 = k6 = 0) are inverted one point at a time by the fixed-point iteration
of OpenCV's ``undistortPoints``::

    x <- (x_d - tangential_x(x, y)) / radial(r^2),   y likewise

and equidistant (fisheye) lenses by Newton's method on the ray's angle t, as
``cv::fisheye::undistortPoints`` does: t (1 + k1 t^2 + ... + k4 t^8) = r_d, then
(x, y) = (x_d, y_d) tan(t) / r_d.  Each point stops as soon as its step is below the
tolerance.  Most points of a real lens converge in a handful of rounds; the earlier
whole-array version went on over every pixel until the slowest had (50 rounds over
16.7 M pixels, 40 s and 1.9 GB for one strongly distorted 4096 x 4096 camera).  The
work is now at most ``iterations`` rounds a point, with no temporaries.

A point that has not converged within the budget keeps its last iterate if that
distorts back onto its own coordinates (to ``residual_limit``); otherwise it is NaN.
Beyond the fold of a strongly distorted lens (or past 90 degrees off axis for a
fisheye) no ray maps to the pixel at all, and an invalid ray is better than a wrong
one.  The lens is (model code, 8 coefficients): 0 Brown-Conrady (k1 k2 p1 p2 k3 k4 k5
k6), 1 equidistant (k1 k2 k3 k4, then 0s).
"""

import math

from numba import njit


@njit(cache=True, nogil=True)
def _brown_point(x_d, y_d, k, iterations, tolerance, residual_limit):
    k1, k2, p1, p2, k3, k4, k5, k6 = k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7]
    x, y = x_d, y_d
    last_step, growing = math.inf, 0
    for _ in range(iterations):
        r2 = x * x + y * y
        # (1 + ...) / (1 + ...) is exactly 1 / (1 + ...) when k4 = k5 = k6 = 0: plumb_bob's rays are unchanged.
        inverse_radial = (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))) / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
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
    radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    x_error = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - x_d
    y_error = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - y_d
    if abs(x_error) < residual_limit and abs(y_error) < residual_limit:
        return x, y
    return math.nan, math.nan


@njit(cache=True, nogil=True)
def _fisheye_angle(theta, k):
    t2 = theta * theta
    return theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


@njit(cache=True, nogil=True)
def _equidistant_point(x_d, y_d, k, iterations, tolerance, residual_limit):
    theta_d = math.sqrt(x_d * x_d + y_d * y_d)
    if theta_d == 0.0:
        return x_d, y_d
    theta = min(theta_d, 0.5 * math.pi)
    for _ in range(iterations):
        t2 = theta * theta
        slope = 1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])))
        step = (_fisheye_angle(theta, k) - theta_d) / slope
        theta -= step
        if abs(step) < tolerance:
            break
    # A ray 90 degrees or more off axis does not reach the image plane (z > 0).
    if not (0.0 <= theta < 0.5 * math.pi) or abs(_fisheye_angle(theta, k) - theta_d) >= residual_limit:
        return math.nan, math.nan
    scale = math.tan(theta) / theta_d
    return x_d * scale, y_d * scale


@njit(cache=True, nogil=True)
def _undistort_point(x_d, y_d, model, k, iterations, tolerance, residual_limit):
    if model == 1:
        return _equidistant_point(x_d, y_d, k, iterations, tolerance, residual_limit)
    return _brown_point(x_d, y_d, k, iterations, tolerance, residual_limit)


@njit(cache=True, nogil=True)
def undistort_points(x_d, y_d, model, coefficients, iterations, tolerance, residual_limit, x_out, y_out):
    """Undistort the 1-D ``x_d, y_d`` into ``x_out, y_out`` (NaN where no ray maps)."""
    for i in range(x_d.size):
        x_out[i], y_out[i] = _undistort_point(x_d[i], y_d[i], model, coefficients, iterations, tolerance,
                                              residual_limit)


@njit(cache=True, nogil=True)
def undistort_pixels(fx, fy, cx, cy, model, coefficients, iterations, tolerance, residual_limit, x_out, y_out):
    """The rays (x, y at z = 1) of every pixel of an image ``x_out.shape`` (rows,
    columns) into ``x_out, y_out`` (NaN where no ray maps)."""
    rows, columns = x_out.shape
    for v in range(rows):
        y_d = (v - cy) / fy
        for u in range(columns):
            x_out[v, u], y_out[v, u] = _undistort_point((u - cx) / fx, y_d, model, coefficients, iterations,
                                                        tolerance, residual_limit)
