"""Paths and data the tests share.  Tests that read ../shared/data skip cleanly without it."""

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "examples"
GOLDEN = Path(__file__).resolve().parent / "golden"
SHARED_DATA = REPO.parent / "shared" / "data"


def shared(relative):
    """Path of a file in ../shared/data, or skip the test when it is absent."""
    path = SHARED_DATA / relative
    if not path.is_file():
        pytest.skip(f"shared data not available: {relative}")
    return path


def golden_grid():
    """The small deterministic grid the golden records encode: a smooth relief in mm
    with an interior hole, a clipped row end and an empty row."""
    rows, cols = 6, 13
    y, x = np.mgrid[0:rows, 0:cols].astype(float)
    z = 500.0 + 12.5 * np.sin(x / 3.0) + 3.25 * np.cos(y / 2.0) + 0.125 * x * y
    z[1, 4:6] = np.nan        # a hole inside the span: filled linearly
    z[2, :3] = np.nan         # span starts at column 4 (1-based)
    z[3, 10:] = np.nan        # span ends at column 10
    z[4, :] = np.nan          # an empty row: "0 0"
    return z


def tear_down(daemons, sockets, context):
    """The teardown of a test that starts daemons: kill the ones still running (None:
    never started), close the sockets, end the ZeroMQ context."""
    for daemon in daemons:
        if daemon is not None:
            daemon.kill()
    for sock in sockets:
        sock.close()
    context.term()
