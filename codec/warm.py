"""Load (or, the first time, compile) every compiled kernel of the codec."""

import numpy as np

from .compact import warm_up as warm_up_compact
from .densification import warm_up as warm_up_densify

__all__ = ["warm_up"]


def warm_up(densify: bool = True) -> None:
    """The compact profile's kernels and (``densify``) the densifier's and the
    undistortion's, each for every kind of input it compiles for, so the first real
    frame is not the slow one (a cold numba cache compiles for several seconds).  The
    daemons call it before READY; the encoder, which never densifies or back-projects,
    with ``densify=False``."""
    warm_up_compact()
    if densify:
        warm_up_densify()
        _warm_up_rays()


def _warm_up_rays() -> None:
    from .kernels.rays import undistort_pixels, undistort_points
    coefficients, one = np.full(8, 0.01), np.zeros(1)
    for model in (0, 1):
        undistort_points(one, one, model, coefficients, 50, 1e-12, 1e-9, one.copy(), one.copy())
        undistort_pixels(1.0, 1.0, 0.0, 0.0, model, coefficients, 50, 1e-12, 1e-9, np.zeros((1, 1)),
                         np.zeros((1, 1)))
