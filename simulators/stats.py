"""Frame statistics that compare a simulated frame with a real one.

* ``fraction_invalid``: share of pixels with no depth.
* ``distinct_values``: distinct depths after rounding to whole mm (a structured-light
  sensor quantises depth to a few hundred values per frame; a ToF sensor does not).
* ``flat_patch_sigma_mm``: noise on flat surfaces.  The frame is cut into 16 x 16
  tiles; a plane is fitted by least squares to every fully valid tile; the figure is
  the 10th percentile of the residual standard deviations, i.e. the noise of the
  flattest tenth of the frame, where curvature does not count (None when no tile is
  wholly valid).
"""

import numpy as np

__all__ = ["frame_stats", "TILE"]

TILE = 16


def _flat_patch_sigma(z):
    rows, cols = (z.shape[0] // TILE) * TILE, (z.shape[1] // TILE) * TILE
    tiles = z[:rows, :cols].reshape(rows // TILE, TILE, cols // TILE, TILE).swapaxes(1, 2).reshape(-1, TILE * TILE)
    tiles = tiles[~np.isnan(tiles).any(axis=1)]
    if len(tiles) == 0:
        return None                          # no tile wholly valid: nothing to measure (JSON null, not NaN)
    r, c = np.mgrid[0:TILE, 0:TILE]
    design = np.column_stack([np.ones(TILE * TILE), r.ravel(), c.ravel()])
    # One least-squares solve for every tile at once: the columns of tiles.T.
    coefficients, *_ = np.linalg.lstsq(design, tiles.T, rcond=None)
    residuals = tiles.T - design @ coefficients
    return float(np.percentile(residuals.std(axis=0, ddof=3), 10))


def frame_stats(z_mm):
    """Statistics of a depth frame (float mm with NaN, or uint16 mm with 0 = invalid)."""
    z = np.asarray(z_mm)
    z = np.where(z == 0, np.nan, z).astype(np.float64) if z.dtype.kind in "ui" else z.astype(np.float64)
    valid = ~np.isnan(z)
    values = np.rint(z[valid])
    return {"shape": list(z.shape),
            "fraction_invalid": float(1 - valid.mean()),
            "distinct_values": int(np.unique(values).size),
            "depth_min_mm": float(values.min()) if values.size else None,
            "depth_max_mm": float(values.max()) if values.size else None,
            "flat_patch_sigma_mm": _flat_patch_sigma(z)}
