"""The core install: the codec, the daemons and recordings work without open3d and
matplotlib, and what needs them says which extra to install; the code parses as
Python 3.10."""

import ast
import subprocess
import sys

from support import EXAMPLES, REPO

#: Run in a fresh interpreter where open3d and matplotlib cannot be imported, as in a
#: core install (a meta-path finder refuses them, the way a missing package does).
BLOCK = """
import sys
class _NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("open3d", "matplotlib"):
            raise ModuleNotFoundError(f"No module named {name!r}")
sys.meta_path.insert(0, _NotInstalled())
"""


def run_lean(code):
    return subprocess.run([sys.executable, "-c", BLOCK + code], capture_output=True, text=True, timeout=300)


def test_the_codec_and_the_daemons_step_need_neither_open3d_nor_matplotlib():
    result = run_lean(f"""
import numpy as np
from surfpatch.codec import load_grid, profile_codec
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.receiver import reconstruct
from surfpatch.daemon.wire import pack_frame
from surfpatch.bags import DepthRecording
depth = np.asarray(__import__("PIL.Image").Image.open({str(EXAMPLES / "kinect_capture0001_depth_mm.png")!r}))
record, _ = encode_frame(pack_frame(depth, sensor="cam0", seq=0, capture_ns=1), profile_codec("compact").get_config())
_, grid = reconstruct(record)
assert np.array_equal(np.nan_to_num(grid.z_mm), depth)
print(sorted(m for m in ("open3d", "matplotlib") if m in sys.modules))
""")
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "[]"


def test_what_needs_an_extra_says_which_in_one_line(tmp_path):
    (tmp_path / "tri.obj").write_text("v 0 0 0\\nv 10 0 0\\nv 0 10 1\\nf 1 2 3\\n")
    kinect = EXAMPLES / "kinect_capture0001_depth_mm.png"
    result = run_lean(f"""
from surfpatch.cli import main
for args in (["simulate", "--frames", "1", "--out", {str(tmp_path / "sim")!r}],
             ["encode", {str(tmp_path / "tri.obj")!r}, "-o", {str(tmp_path / "tri.dct")!r}],
             ["bench", {str(kinect)!r}, "--no-peers", "--no-temporal", "--max-error", "1", "--plot",
              {str(tmp_path / "b.png")!r}]):
    print("status", main(args))
""")
    statuses = [line for line in result.stdout.splitlines() if line.startswith("status")]
    assert statuses == ["status 2"] * 3, result.stdout + result.stderr[-2000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("surfpatch: error:")]
    assert len(errors) == 3 and "Traceback" not in result.stderr
    assert "the simulator needs open3d" in errors[0] and "pip install 'surfpatch[mesh]'" in errors[0]
    assert "reading a mesh needs open3d" in errors[1] and "pip install 'surfpatch[mesh]'" in errors[1]
    assert "b.png needs matplotlib" in errors[2] and "pip install 'surfpatch[report]'" in errors[2]   # before the run


def test_every_module_parses_as_python_3_10():
    """requires-python is 3.10 (ROS 2 Humble, Ubuntu 22.04, JetPack 6): no 3.11 syntax,
    and tomllib only with its tomli fallback."""
    for folder in ("codec", "daemon", "simulators", "surfpatch", "benchmarks"):
        for path in sorted((REPO / folder).rglob("*.py")):
            source = path.read_text()
            ast.parse(source, str(path), feature_version=(3, 10))
            if "import tomllib" in source:
                assert "import tomli as tomllib" in source, path
