"""Layering: codec/ needs only numpy, scipy, pywt (open3d only in codec/mesh.py, loaded
when a mesh is used; numba only in the compact profile's kernels, loaded when a compact
record is coded); the project's daemon is surfpatch.daemon, never a bare `daemon`."""

import ast
import subprocess
import sys
from pathlib import Path

from support import REPO

NUMERIC_ONLY = {"zmq", "msgpack", "open3d", "numba"}
ALLOWED = {"mesh.py": {"open3d"}, "_walk.py": {"numba"}, "_rans.py": {"numba"}, "_armour.py": {"numba"}}


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def test_codec_never_imports_the_wire_and_keeps_open3d_and_numba_in_their_modules():
    for path in sorted((REPO / "codec").rglob("*.py")):
        found = set(_imports(path)) & NUMERIC_ONLY
        allowed = ALLOWED.get(path.name, set())
        assert found <= allowed, f"{path.name} imports {sorted(found - allowed)}"


def _run(code, cwd):
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, check=True).stdout


def test_importing_the_codec_and_reading_a_frame_does_not_load_open3d(tmp_path):
    out = _run(f"import sys; import surfpatch.codec as c; "
               f"g = c.load_grid({str(REPO / 'examples' / 'kinect_capture0001_depth_mm.png')!r}); "
               "c.decode(c.encode(g, 'dct', 20), 'dct'); "
               "print(sorted(m for m in ('open3d', 'zmq', 'msgpack', 'numba') if m in sys.modules))", tmp_path)
    assert out.strip() == "[]"           # the paper profile needs numpy, scipy and pywt only


def test_project_modules_are_our_own_and_daemon_is_not_shadowed(tmp_path):
    out = _run("import importlib.util, sys, surfpatch.daemon, surfpatch.codec, surfpatch.simulators; "
               "print(surfpatch.daemon.__file__); print(surfpatch.codec.__file__); "
               "print(surfpatch.simulators.__file__); "
               "print(importlib.util.find_spec('codec') is None or 'surfpatch' not in str(importlib.util.find_spec('codec').origin)); "
               "spec = importlib.util.find_spec('daemon'); "
               "print(spec is None or not str(spec.origin).startswith(" + repr(str(REPO)) + "))",
               tmp_path)
    lines = out.split()
    assert Path(lines[0]) == REPO / "daemon" / "__init__.py"
    assert Path(lines[1]) == REPO / "codec" / "__init__.py"
    assert Path(lines[2]) == REPO / "simulators" / "__init__.py"
    assert lines[3] == "True" and lines[4] == "True"
