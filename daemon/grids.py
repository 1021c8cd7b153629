"""Frames and grids: a wire frame message to a codec :class:`Grid`, and back.

A frame on the wire is a depth array (uint16 mm with 0 = invalid, or float mm with
NaN = invalid) and header fields (``pitch_mm``, ``camera``); the codec works on a
``Grid`` of float mm with NaN = invalid, and its camera.  Both directions live here, so the encoder, the
receiver's republished grids and replay agree on the conventions.
"""

from typing import Any

import numpy as np

from surfpatch.codec import Grid

from .wire import Message, WireError, frame_array

__all__ = ["frame_grid", "grid_frame"]


def frame_grid(message: Message) -> Grid:
    """The Grid of a validated frame message: invalid = 0 (uint16) or NaN (float).

    ``Grid.of_frame``: a uint16 frame stays the integers it came as (the compact
    codec reads them without a float64 copy); a float frame becomes float64 in one
    pass.  The general constructor's copy and finiteness pass cost a worker a tenth
    of its frame (profiled)."""
    depth = frame_array(message)
    pitch = message.header.get("pitch_mm", (1.0, 1.0))
    if not all(np.isfinite(pitch)) or min(pitch) <= 0:
        raise WireError("bad_header", f"pitch_mm must be positive, got {pitch}")
    return Grid.of_frame(depth, pitch[0], pitch[1], camera=message.camera)


def grid_frame(grid: Grid, floats: bool = False) -> "tuple[Any, dict[str, Any]]":
    """(depth array, header fields) of a grid for :func:`.wire.pack_frame`: uint16 mm
    where every valid value is an integer in 1..65535 (what a depth camera sends),
    float32 mm with NaN otherwise, or always with ``floats``."""
    z = grid.z_mm
    depth = None
    if not floats:                        # (the test alone cost a densified frame 10 ms)
        valid = ~np.isnan(z)
        values = z[valid]
        if np.all(values == np.rint(values)) and np.all((values >= 1) & (values <= 65535)):
            depth = np.where(valid, z, 0).astype(np.uint16)
    if depth is None:
        depth = z.astype(np.float32)
    fields: "dict[str, Any]" = {"pitch_mm": (grid.k1_mm, grid.k2_mm)}
    if grid.camera is not None:
        fields["camera"] = grid.camera
    return depth, fields
