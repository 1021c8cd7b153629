"""The paper's experiment on one input (what ``surfpatch eval`` runs).

The dense grid is the input (a mesh resampled with rows every plane_spacing/(M+1));
the sparse grid is every (M+1)-th row of it; the sparse grid is encoded and decoded,
and with M > 0 densified back and compared with the dense grid.
"""

import dataclasses
import time
from os import PathLike
from typing import Any

from .codecs import PaperCodec
from .densification import densify
from .grid import Grid
from .loaders import load_grid
from .measures import compression_rate, error_stats, reference_sizes

__all__ = ["load_dense", "sparse_rows", "evaluate"]


def load_dense(path: "str | PathLike[str]", m: int = 0, plane_spacing_mm: float = 3.0,
               sample_spacing_mm: float = 0.25, **options: Any) -> Grid:
    """The dense grid of the experiment: a mesh is resampled with rows every
    plane_spacing/(m+1), so that every (m+1)-th row lies plane_spacing apart; a depth
    frame or scan is loaded as it is (``options`` go to :func:`load_grid`)."""
    return load_grid(path, plane_spacing_mm=plane_spacing_mm / (m + 1), sample_spacing_mm=sample_spacing_mm,
                     **options)


def sparse_rows(dense: Grid, m: int) -> Grid:
    """Every (m+1)-th row of ``dense``: the planes that get encoded."""
    z = dense.z_mm[::m + 1]
    camera = None if dense.camera is None else dense.camera.rows_scaled(1 / (m + 1), z.shape[0])
    return dense.replace(z_mm=z, k1_mm=dense.k1_mm * (m + 1), camera=camera)


def evaluate(dense: Grid, transform: str = "dct", q: int = 100, m: int = 0, method: str = "laplace",
             precision: "int | None" = None) -> "dict[str, Any]":
    """Run encode / decode / densify on one dense grid; return the figures as a dict."""
    codec = PaperCodec(transform, q, precision)
    sparse = sparse_rows(dense, m)

    start = time.perf_counter()
    record = codec.encode(sparse)
    encoded = time.perf_counter()
    decoded = codec.decode(record, origin_mm=sparse.origin_mm, pose=sparse.pose)
    decoded_at = time.perf_counter()

    sparse_err = error_stats(sparse, decoded)
    result: "dict[str, Any]" = {
        "transform": transform, "q": codec.q, "precision": codec.precision,
        "densify": m, "method": method if m > 0 else None,
        "rows": sparse.shape[0], "cols": sparse.shape[1],
        "k1_mm": sparse.k1_mm, "k2_mm": sparse.k2_mm,
        "bytes": len(record.encode("ascii")),
        "valid_points": sparse_err["valid_points"],
        "rmse_mm": sparse_err["rmse_mm"], "max_abs_mm": sparse_err["max_abs_mm"],
        "encode_ms": 1e3 * (encoded - start), "decode_ms": 1e3 * (decoded_at - encoded),
    }
    receiver_mesh = decoded
    if m > 0:
        start = time.perf_counter()
        receiver_mesh = densify(decoded, m, method)
        result["densify_ms"] = 1e3 * (time.perf_counter() - start)
        rows = receiver_mesh.shape[0]
        reference = dense.replace(z_mm=dense.z_mm[:rows], camera=None if dense.camera is None else
                                  dataclasses.replace(dense.camera, height=rows))
        dense_err = error_stats(reference, receiver_mesh)
        result.update(dense_rows=receiver_mesh.shape[0], dense_valid_points=dense_err["valid_points"],
                      dense_missing_points=dense_err["missing_points"],
                      dense_rmse_mm=dense_err["rmse_mm"], dense_max_abs_mm=dense_err["max_abs_mm"])
    else:
        result["densify_ms"] = 0.0
    sizes = reference_sizes(receiver_mesh, codec.precision)
    result.update(sizes)
    result["rate_vs_obj"] = compression_rate(result["bytes"], sizes["obj_bytes"])
    result["rate_vs_xyz"] = compression_rate(result["bytes"], sizes["xyz_bytes"])
    return result
