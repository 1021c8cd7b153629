"""Shared fixtures (helpers live in support.py, importable thanks to pythonpath), and
the ``processes`` marker.

A test that starts a process (a daemon, the console script, a sandbox, a fresh
interpreter) is marked ``processes`` at collection: the marker is found from the
source, the test's and that of the module's helpers it calls, so a new test cannot
forget it.  ``./run test -m "not processes"`` runs the rest, the in-process suite.
"""

import ast
import functools
import inspect

import pytest

from support import EXAMPLES

#: What in a test's source (or its module's helpers') starts a process.
PROCESS_STARTERS = ("DaemonProcess", "subprocess", "Popen", "surfpatch(", "running_pipeline", "multiprocessing",
                    "\"processes\"")          # a worker pool of processes


@functools.lru_cache(maxsize=None)
def starters_in(path):
    """Names of the module-level functions of the test module at ``path`` that start a
    process, directly or through each other."""
    with open(path) as f:
        source = f.read()
    bodies = {node.name: ast.get_source_segment(source, node) for node in ast.parse(source).body
              if isinstance(node, ast.FunctionDef)}
    starters = {name for name, body in bodies.items() if any(token in body for token in PROCESS_STARTERS)}
    while True:
        more = {name for name, body in bodies.items() if any(f"{s}(" in body for s in starters)} - starters
        if not more:
            return frozenset(starters)
        starters |= more


def pytest_collection_modifyitems(config, items):
    for item in items:
        function = getattr(item, "function", None)
        if function is None or item.get_closest_marker("processes"):
            continue
        if function.__name__ in starters_in(inspect.getsourcefile(function)):
            item.add_marker(pytest.mark.processes)


@pytest.fixture
def kinect_frame():
    from surfpatch.codec import load_grid
    return load_grid(EXAMPLES / "kinect_capture0001_depth_mm.png")


@pytest.fixture
def azure_frame():
    from surfpatch.codec import load_grid
    return load_grid(EXAMPLES / "azure_kinect_room0_depth_mm.png")
