"""Paths and data the tests share.  Tests that read ../shared/data skip cleanly without it."""

import json
import time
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


def synthetic_frame(seq, shape=(48, 64)):
    """A uint16 depth frame in mm with a hole and a depth edge, different per seq."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    z = 1200 + 80 * np.sin(cols / 9.0 + seq / 5.0) + 3 * rows
    z[10:20, 30:40] = 700                   # an object in front
    z[25:28, 5:15] = 0                      # no return
    return np.rint(z).astype(np.uint16)


def frame_parts(seq, sensor="cam0", **fields):
    """The wire message of :func:`synthetic_frame` ``seq`` from ``sensor``."""
    from surfpatch.daemon.wire import pack_frame
    return pack_frame(synthetic_frame(seq), sensor=sensor, seq=seq, capture_ns=time.time_ns(),
                      pitch_mm=(1.5, 1.5), **fields)


def delivered(out):
    """The lines of a receiver's frames.jsonl in ``out`` (none yet: [])."""
    path = out / "frames.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_delivered(out, count, timeout_s=60):
    """The first ``count`` or more lines of ``out``/frames.jsonl, waiting for them."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        lines = delivered(out)
        if len(lines) >= count:
            return lines
        time.sleep(0.05)
    raise AssertionError(f"{len(delivered(out))} of {count} records delivered after {timeout_s} s")
