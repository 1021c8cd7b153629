"""Loaders and writers: real frames, arrays, range grids, and clear errors."""

import numpy as np
import pytest
from PIL import Image

from support import EXAMPLES, shared
from surfpatch.codec import Grid, InputError, load_grid, save_grid


def test_png_frame_mm_and_invalid(kinect_frame):
    raw = np.asarray(Image.open(EXAMPLES / "kinect_capture0001_depth_mm.png"))
    assert kinect_frame.shape == (480, 640) and (kinect_frame.k1_mm, kinect_frame.k2_mm) == (1.0, 1.0)
    np.testing.assert_array_equal(np.isnan(kinect_frame.z_mm), raw == 0)
    np.testing.assert_array_equal(kinect_frame.z_mm[raw > 0], raw[raw > 0])


def test_tiff_frame():
    grid = load_grid(shared("kinect_pcl/frame_20121214T142255.814212_depth.tiff"))
    assert grid.shape == (480, 640)
    assert 0.10 < np.isnan(grid.z_mm).mean() < 0.13


def test_pitch_override(kinect_frame):
    grid = load_grid(EXAMPLES / "kinect_capture0001_depth_mm.png", pitch_mm=(2.0, 1.5))
    assert (grid.k1_mm, grid.k2_mm) == (2.0, 1.5)


def test_range_grid_ply_in_mm():
    grid = load_grid(shared("bunny_range/bun000.ply"))
    assert grid.shape == (400, 512)
    assert 30_000 < grid.valid.sum() <= 40_256      # at most one sample per vertex
    assert grid.k2_mm == pytest.approx(0.5, abs=0.01) and grid.k1_mm == pytest.approx(0.70, abs=0.05)
    assert -60 < np.nanmin(grid.z_mm) and np.nanmax(grid.z_mm) < 60     # metres became mm


def _write_range_grid(path, crlf=False):
    vertices = ["0.001 0.002 0.010", "0.0015 0.002 0.011", "0.001 0.0027 0.012"]
    cells = ["1 0", "1 1", "1 2", "0"]
    header = ["ply", "format ascii 1.0", "obj_info num_cols 2", "obj_info num_rows 2",
              "element vertex 3", "property float x", "property float y", "property float z",
              "element range_grid 4", "property list uchar int vertex_indices", "end_header"]
    end = "\r\n" if crlf else "\n"
    path.write_text(end.join(header + vertices + cells) + end, newline="")


@pytest.mark.parametrize("crlf", [False, True])
def test_small_range_grid(tmp_path, crlf):
    path = tmp_path / "scan.ply"
    _write_range_grid(path, crlf)
    grid = load_grid(path)
    np.testing.assert_allclose(grid.z_mm, [[10.0, 11.0], [12.0, np.nan]])
    assert grid.k2_mm == pytest.approx(0.5) and grid.k1_mm == pytest.approx(0.7)
    assert grid.origin_mm == pytest.approx((1.0, 2.0))


def test_npy_and_npz_round_trip(tmp_path):
    z = np.arange(20.0).reshape(4, 5)
    z[1, 2] = np.nan
    grid = Grid(z, 2.0, 0.5, (10.0, -3.0))
    save_grid(grid, tmp_path / "g.npz")
    back = load_grid(tmp_path / "g.npz")
    np.testing.assert_array_equal(back.z_mm, z)
    assert (back.k1_mm, back.k2_mm, back.origin_mm) == (2.0, 0.5, (10.0, -3.0))
    save_grid(grid, tmp_path / "g.npy")
    np.testing.assert_array_equal(load_grid(tmp_path / "g.npy").z_mm, z)
    np.save(tmp_path / "u16.npy", np.array([[0, 7], [9, 0]], dtype=np.uint16))
    np.testing.assert_array_equal(load_grid(tmp_path / "u16.npy").valid, [[False, True], [True, False]])


def test_png_writer_round_trip(tmp_path, kinect_frame):
    save_grid(kinect_frame, tmp_path / "f.png")
    np.testing.assert_array_equal(load_grid(tmp_path / "f.png").z_mm, kinect_frame.z_mm)
    with pytest.raises(InputError, match="1..65535"):
        save_grid(Grid(np.array([[0.2, 5.0]])), tmp_path / "bad.png")


def _bad_file(tmp_path, name, content):
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        content(path)
    return path


BAD_INPUTS = [
    ("missing.png", None, "no such file"),
    ("frame.jpg", b"x", "unsupported file type .jpg"),
    ("noext", b"x", "unsupported file type (none)"),
    ("corrupt.png", b"\x89PNG\r\n\x1a\n garbage", "cannot read"),
    ("eight_bit.png", lambda p: Image.fromarray(np.zeros((4, 4), np.uint8)).save(p), "not a 16-bit depth image"),
    ("rgb.png", lambda p: Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(p), "not a 16-bit depth image"),
    ("obj.npy", lambda p: np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True), "cannot read"),
    ("cube.npy", lambda p: np.save(p, np.zeros((2, 2, 2))), "expected a 2-D grid"),
    ("signed.npy", lambda p: np.save(p, np.zeros((2, 2), np.int32)), "expected float z"),
    ("other.npz", lambda p: np.savez(p, elevation=np.zeros((2, 2))), "no 'z_mm' array (found: elevation)"),
    ("trunc.npz", b"PK\x03\x04 not really a zip", "cannot read"),
    ("broken.obj", b"this is not a mesh\n", "not a triangle mesh"),
]


@pytest.mark.parametrize("name, content, fragment", BAD_INPUTS)
def test_bad_inputs_name_the_file_and_the_problem(tmp_path, name, content, fragment):
    path = tmp_path / name if content is None else _bad_file(tmp_path, name, content)
    with pytest.raises(InputError) as info:
        load_grid(path)
    message = str(info.value)
    assert message.startswith(str(path)) and fragment in message and "\n" not in message


def test_truncated_range_grid(tmp_path):
    path = tmp_path / "scan.ply"
    _write_range_grid(path)
    path.write_text("\n".join(path.read_text().split("\n")[:-3]))
    with pytest.raises(InputError, match="truncated"):
        load_grid(path)


def test_output_type_checked(tmp_path, kinect_frame):
    with pytest.raises(InputError, match="unsupported output type .jpg"):
        save_grid(kinect_frame, tmp_path / "x.jpg")
