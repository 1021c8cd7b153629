"""Error and compression-rate metrics (paper, section 3; references from the notes)."""

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from .meshtext import obj_size, triangles, xyz_size

if TYPE_CHECKING:
    from .grid import Grid

__all__ = ["error_stats", "reference_sizes", "compression_rate"]


def error_stats(reference: "Grid | ArrayLike", decoded: "Grid | ArrayLike") -> "dict[str, float]":
    """RMSE and max absolute error in mm over samples valid in both grids.

    ``missing_points`` counts samples valid in the reference but not in the decoded
    grid (for instance, dense rows outside the overlap of two planes): they are not
    in the error figures, so they are reported beside them.
    """
    ref = np.asarray(getattr(reference, "z_mm", reference), dtype=np.float64)
    dec = np.asarray(getattr(decoded, "z_mm", decoded), dtype=np.float64)
    if ref.shape != dec.shape:
        raise ValueError(f"cannot compare grids of shapes {ref.shape} and {dec.shape}")
    both = ~np.isnan(ref) & ~np.isnan(dec)
    diff = dec[both] - ref[both]
    n = int(both.sum())
    return {
        "valid_points": n,
        "missing_points": int((~np.isnan(ref) & np.isnan(dec)).sum()),
        "rmse_mm": float(np.sqrt(np.mean(diff ** 2))) if n else float("nan"),
        "max_abs_mm": float(np.max(np.abs(diff))) if n else float("nan"),
    }


def reference_sizes(grid: "Grid", precision: int) -> "dict[str, int]":
    """Bytes of the OBJ and the ``x y z`` text of a grid's mesh (input coordinates)."""
    points = grid.points_mm()
    return {"obj_bytes": obj_size(points, triangles(grid.valid), precision),
            "xyz_bytes": xyz_size(points, precision)}


def compression_rate(compressed_bytes: int, reference_bytes: int) -> float:
    """1 - compressed / reference: the paper's 'compression rate' (0.98 = 98 %)."""
    return 1.0 - compressed_bytes / reference_bytes if reference_bytes else float("nan")
