"""Shared fixtures (helpers live in support.py, importable thanks to pythonpath)."""

import pytest

from support import EXAMPLES


@pytest.fixture
def kinect_frame():
    from surfpatch.codec import load_grid
    return load_grid(EXAMPLES / "kinect_capture0001_depth_mm.png")


@pytest.fixture
def azure_frame():
    from surfpatch.codec import load_grid
    return load_grid(EXAMPLES / "azure_kinect_room0_depth_mm.png")
