"""Section 2.1: meshes resampled by structured planes, with the pose kept."""

import numpy as np
import pytest

from support import shared
from surfpatch.codec import InputError, decode, encode, load_grid
from surfpatch.codec.meshtext import obj_text, triangles

o3d = pytest.importorskip("open3d")


def heightfield_mesh(f, x_range=(-40, 40), y_range=(-50, 50), step=1.0):
    """Vertices and triangles of z = f(x, y) on a regular lattice."""
    x = np.arange(x_range[0], x_range[1] + step / 2, step)
    y = np.arange(y_range[0], y_range[1] + step / 2, step)
    X, Y = np.meshgrid(x, y)
    vertices = np.column_stack([X.ravel(), Y.ravel(), f(X, Y).ravel()])
    return vertices, triangles(np.ones(X.shape, bool))


def write_obj(path, vertices, tris):
    path.write_text(obj_text(vertices, tris, 6))
    return path


def test_plane_is_sampled_exactly(tmp_path):
    plane = lambda X, Y: 5.0 + 0.1 * X + 0.2 * Y
    path = write_obj(tmp_path / "plane.obj", *heightfield_mesh(plane, step=2.0))
    grid = load_grid(path, plane_spacing_mm=3.0, sample_spacing_mm=0.25, align="none")
    assert (grid.k1_mm, grid.k2_mm) == (3.0, 0.25)
    assert grid.shape == (34, 321)                       # 100 / 3 + 1 planes, 80 / 0.25 + 1 samples
    x, y = grid.xy_mm()
    X, Y = np.meshgrid(x, y)
    assert grid.valid.mean() > 0.99
    np.testing.assert_allclose(grid.z_mm[grid.valid], plane(X, Y)[grid.valid], atol=1e-3)


def test_visible_surface_is_the_first_hit(tmp_path):
    """Two stacked sheets: the ray from +z keeps the upper one."""
    v1, t1 = heightfield_mesh(lambda X, Y: np.zeros_like(X), step=10.0)
    v2, t2 = heightfield_mesh(lambda X, Y: np.full_like(X, 7.0), step=10.0)
    vertices, tris = np.vstack([v1, v2]), np.vstack([t1, t2 + len(v1)])
    grid = load_grid(write_obj(tmp_path / "two.obj", vertices, tris), align="none")
    np.testing.assert_allclose(grid.z_mm[grid.valid], 7.0, atol=1e-4)


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("seed", [1, 2])
def test_pca_alignment_and_pose_put_the_patch_back(tmp_path, seed):
    """A relief rotated arbitrarily: resampled in its own frame, and the decoded points
    mapped through the pose lie on the original mesh."""
    relief = lambda X, Y: 8.0 * np.exp(-(X ** 2 + Y ** 2) / 300.0)
    vertices, tris = heightfield_mesh(relief)
    rotation, shift = _rotation(seed), np.array([100.0, -20.0, 300.0])
    moved = vertices @ rotation.T + shift
    path = write_obj(tmp_path / "relief.obj", moved, tris)
    grid = load_grid(path, plane_spacing_mm=2.0, sample_spacing_mm=0.5)
    # The alignment found the patch's own axes: extents 80 (x), 100 (y, the longest,
    # along which the planes are stacked), ~8 (z).
    rows, cols = grid.shape
    assert abs((cols - 1) * 0.5 - 80) < 2 and abs((rows - 1) * 2.0 - 100) < 3
    assert np.nanmax(grid.z_mm) - np.nanmin(grid.z_mm) < 8.5
    decoded = decode(encode(grid, "dct", 100), "dct", origin_mm=grid.origin_mm, pose=grid.pose)
    points = decoded.points_mm()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(moved.astype(np.float32)), o3d.core.Tensor(tris.astype(np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert np.max(distance) < 2e-3


def test_spacing_must_be_positive(tmp_path):
    path = write_obj(tmp_path / "p.obj", *heightfield_mesh(lambda X, Y: X * 0, step=20.0))
    with pytest.raises(InputError, match="plane spacing must be a positive"):
        load_grid(path, plane_spacing_mm=0.0)


def test_james_face_resamples_to_a_face_sized_patch():
    grid = load_grid(shared("face_james/james.obj"), plane_spacing_mm=3.0, sample_spacing_mm=0.25)
    rows, cols = grid.shape
    assert 100 < rows * 3.0 < 400 and 100 < cols * 0.25 < 400
    assert grid.valid.mean() > 0.5
