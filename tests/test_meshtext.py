"""Mesh of a grid, its OBJ / xyz / PLY texts, and the reference sizes behind the rates."""

import numpy as np
import pytest

from surfpatch.codec import Grid, compression_rate, error_stats, reference_sizes, save_grid
from surfpatch.codec.meshtext import obj_size, obj_text, triangles, xyz_size, xyz_text


def test_two_triangles_per_valid_cell_wound_to_plus_z():
    valid = np.ones((3, 4), bool)
    valid[0, 0] = False                  # kills one cell
    tris = triangles(valid)
    assert len(tris) == 2 * (2 * 3 - 1)
    grid = Grid(np.where(valid, 0.0, np.nan))
    points = grid.points_mm()
    a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    assert np.all(np.cross(b - a, c - a)[:, 2] > 0)


@pytest.mark.parametrize("precision", [0, 1, 3, 4, 6])
def test_sizes_equal_the_texts(precision):
    rng = np.random.default_rng(precision)
    z = rng.normal(scale=3000, size=(9, 11))
    z[rng.random(z.shape) < 0.2] = np.nan
    z[0, 0], z[0, 1], z[0, 2] = -0.00001, 9.99996, -9.99996        # rounding edge cases
    grid = Grid(z, 0.75, 0.25, (-3.5, 2.0))
    points, tris = grid.points_mm(), triangles(grid.valid)
    assert xyz_size(points, precision) == len(xyz_text(points, precision))
    assert obj_size(points, tris, precision) == len(obj_text(points, tris, precision))
    sizes = reference_sizes(grid, precision)
    assert sizes == {"obj_bytes": len(obj_text(points, tris, precision)),
                     "xyz_bytes": len(xyz_text(points, precision))}


def test_obj_text_layout():
    grid = Grid(np.array([[1.0, 2.0], [3.0, -0.00001]]), 2.0, 1.0)
    assert obj_text(grid.points_mm(), triangles(grid.valid), 2) == (
        "v 0.00 0.00 1.00\nv 1.00 0.00 2.00\nv 0.00 2.00 3.00\nv 1.00 2.00 0.00\n"
        "f 1 2 4\nf 1 4 3\n")


def test_written_meshes_are_in_input_coordinates(tmp_path):
    o3d = pytest.importorskip("open3d")
    pose = np.eye(4)
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    pose[:3, 3] = [10, 20, 30]
    grid = Grid(np.arange(6.0).reshape(2, 3), 1.0, 1.0, pose=pose)
    for suffix in (".ply", ".obj"):
        save_grid(grid, tmp_path / f"m{suffix}")
        mesh = o3d.io.read_triangle_mesh(str(tmp_path / f"m{suffix}"))
        # open3d may reorder an OBJ's vertices as it reads faces: compare as sets.
        got = np.asarray(mesh.vertices)
        np.testing.assert_allclose(got[np.lexsort(got.T)], grid.points_mm()[np.lexsort(grid.points_mm().T)],
                                   atol=1e-4)
        assert len(mesh.triangles) == 4
    np.testing.assert_allclose(grid.points_mm()[1], [10 - 0, 20 + 1, 30 + 1])


def test_error_stats_and_rates():
    ref = np.array([[1.0, 2.0, np.nan], [4.0, 5.0, 6.0]])
    dec = np.array([[1.5, 2.0, 3.0], [4.0, np.nan, 5.0]])
    stats = error_stats(ref, dec)
    assert stats["valid_points"] == 4 and stats["missing_points"] == 1
    assert stats["max_abs_mm"] == 1.0
    assert stats["rmse_mm"] == pytest.approx(np.sqrt((0.25 + 1.0) / 4))
    assert compression_rate(2, 100) == pytest.approx(0.98)
    with pytest.raises(ValueError, match="shapes"):
        error_stats(ref, dec[:1])
