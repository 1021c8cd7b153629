"""Scenes for the simulated scanner: triangle meshes in millimetres, no downloads.

World frame = the frame of a camera at rest: x right, y down, z forward (away from the
scanner).  Every scene is a :class:`Scene`: vertices, triangles and the point the
poses turn around (``centre``).

* ``face``: a smooth single-valued face-like relief of 160 x 200 mm (forehead dome, nose
  ridge, eye sockets, cheeks, chin, lips) facing the camera 600 mm away: the paper's use
  case.  Outside the face's outline there is no surface (invalid samples), as in a face
  scan.
* ``tabletop``: a table top (1.6 x 1.2 m, 300 mm below the camera axis) in front of a wall
  at 2.6 m, with a sphere, two boxes and a standing torus on it: depth discontinuities,
  grazing angles, occlusion shadows, and reflectances from a pale wall (0.8) to a black
  box (0.06).  Other scenes reflect 0.6 everywhere.
* ``terrain``: a 2 x 2 m heightfield 1.5 m below a downward-looking scanner, made of
  seeded random ridges.
* a mesh file (OBJ, PLY, STL, OFF): read by open3d, turned half a turn about x so that
  its +z side faces the scanner and its +y points up, and placed with its bounding-box
  centre 3 bounding-box diagonals in front of the camera.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from surfpatch.codec import grid_triangles
from surfpatch.codec.names import UNITS
from surfpatch.base import InputError, import_extra

from .names import SCENE_NAMES

__all__ = ["Scene", "BUILTIN_SCENES", "make_scene"]


@dataclass
class Scene:
    name: str
    vertices: np.ndarray     # (n, 3) float64, mm
    triangles: np.ndarray    # (t, 3) int
    centre: np.ndarray       # (3,) the point orbits and rotations turn around
    albedo: np.ndarray = None  # (t,) diffuse reflectance of each triangle, 0..1 (default 0.6)

    def __post_init__(self):
        if self.albedo is None:
            self.albedo = np.full(len(self.triangles), 0.6)
        self.albedo = np.asarray(self.albedo, dtype=np.float64)


def _heightfield(x, y, depth, keep=None):
    """Vertices and triangles of the surface z = depth(x, y) on a lattice; ``keep`` masks
    lattice points (a cell needs its four corners)."""
    X, Y = np.meshgrid(x, y)
    Z = depth(X, Y)
    mask = np.ones(X.shape, bool) if keep is None else keep(X, Y)
    vertices = np.column_stack([X[mask], Y[mask], Z[mask]])
    return vertices, grid_triangles(mask)


def face_depth_mm(X, Y, distance_mm=600.0):
    """Depth of the face relief at (X, Y) mm (y down), as the camera sees it."""
    g = lambda x0, y0, sx, sy: np.exp(-((X - x0) / sx) ** 2 - ((Y - y0) / sy) ** 2)
    dome = 55.0 * np.sqrt(np.clip(1 - (X / 80.0) ** 2 - (Y / 100.0) ** 2, 0, None))
    relief = (dome + 22.0 * g(0, 5, 8, 26) + 6.0 * g(0, 30, 13, 6)          # nose ridge and tip base
              - 11.0 * (g(-31, -22, 14, 9) + g(31, -22, 14, 9))              # eye sockets
              + 5.0 * (g(-42, 18, 18, 18) + g(42, 18, 18, 18))               # cheeks
              + 4.0 * g(0, 52, 16, 5) - 2.5 * g(0, 58, 18, 2.5)              # lips, mouth line
              + 7.0 * g(0, 82, 20, 12))                                     # chin
    return distance_mm - relief


def _face():
    step = 1.0
    x = np.arange(-80, 80 + step / 2, step)
    y = np.arange(-100, 100 + step / 2, step)
    inside = lambda X, Y: (X / 80.0) ** 2 + (Y / 100.0) ** 2 <= 1.0
    vertices, tris = _heightfield(x, y, face_depth_mm, inside)
    return Scene("face", vertices, tris, np.array([0.0, 0.0, 600.0]))


def _o3d_mesh(mesh):
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64)


def _tabletop():
    o3d = import_extra("open3d", "mesh", "the simulator")
    g = o3d.geometry.TriangleMesh
    parts = []

    def add(mesh, translate, albedo, rotate=None):
        if rotate is not None:
            mesh.rotate(mesh.get_rotation_matrix_from_xyz(rotate), center=(0, 0, 0))
        mesh.translate(translate)
        parts.append(_o3d_mesh(mesh) + (albedo,))

    # Reflectances as a room has them: a pale wall, a wooden table, a dark ball, a black
    # box (an IR scanner loses most of it), painted objects.
    table_y = 300.0
    add(g.create_box(1600, 20, 1200), (-800, table_y, 900), 0.45)    # table top, upper face at y = 300
    add(g.create_box(4000, 3000, 20), (-2000, -1500, 2600), 0.8)     # wall
    add(g.create_sphere(radius=120, resolution=48), (-380, table_y - 120, 1350), 0.25)
    add(g.create_box(260, 200, 220), (-60, table_y - 200, 1500), 0.7)
    add(g.create_box(120, 320, 120), (-90, table_y - 320, 1150), 0.06, rotate=(0, np.pi / 6, 0))
    add(g.create_torus(torus_radius=140, tube_radius=40, radial_resolution=48, tubular_resolution=24),
        (420, table_y - 180, 1650), 0.6, rotate=(0, np.pi / 5, 0))   # standing up (torus axis along z)
    offset, vertices, tris, albedo = 0, [], [], []
    for v, t, a in parts:
        vertices.append(v)
        tris.append(t + offset)
        albedo.append(np.full(len(t), a))
        offset += len(v)
    return Scene("tabletop", np.vstack(vertices), np.vstack(tris), np.array([0.0, 150.0, 1500.0]),
                 np.concatenate(albedo))


def _terrain(seed=0):
    rng = np.random.default_rng(seed)
    waves = [(rng.uniform(0, 2 * np.pi), rng.uniform(80, 700), rng.uniform(0, np.pi), rng.uniform(5, 60))
             for _ in range(12)]

    def depth(X, Y):
        h = np.zeros_like(X)
        for phase, wavelength, angle, amplitude in waves:
            h += amplitude * np.sin(2 * np.pi * (X * np.cos(angle) + Y * np.sin(angle)) / wavelength + phase)
        return 1500.0 - h

    step = 10.0
    axis = np.arange(-1000, 1000 + step / 2, step)
    vertices, tris = _heightfield(axis, axis, depth)
    return Scene("terrain", vertices, tris, np.array([0.0, 0.0, 1500.0]))


BUILTIN_SCENES = dict(zip(SCENE_NAMES, (_face, _tabletop, _terrain)))


def make_scene(name, units=None):
    """A built-in scene by name, or a mesh file by path in ``units`` (mm, or m: the
    simulator works in mm; a built-in scene takes none)."""
    if name in BUILTIN_SCENES:
        if units is not None:
            raise InputError(f"--units {units}: the built-in scene {name} is in mm already; --units is for a "
                             "mesh file")
        return BUILTIN_SCENES[name]()
    path = Path(name)
    if not path.suffix:
        raise InputError(f"unknown scene {name!r}: choose {', '.join(BUILTIN_SCENES)} or a mesh file")
    from surfpatch.codec import load_mesh
    if not path.is_file():
        raise InputError(f"{path}: no such mesh file")
    vertices, tris = load_mesh(path)
    vertices = vertices * UNITS[units or "mm"]
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    diagonal = float(np.linalg.norm(high - low)) or 1.0
    centre = (low + high) / 2
    # Half a turn about x: a model's +z (its front, as for a face) faces the camera and
    # its +y points up in this y-down frame.
    placed = (vertices - centre) * np.array([1.0, -1.0, -1.0]) + np.array([0.0, 0.0, 3 * diagonal])
    return Scene(path.stem, placed, tris, np.array([0.0, 0.0, 3 * diagonal]))
