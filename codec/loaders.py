"""Turn files into grids, and grids into files.

Inputs (by extension):

* ``.png``, ``.tif``, ``.tiff``: a 16-bit depth frame, uint16 millimetres, 0 = invalid.
  Row and column pitch come from ``pitch_mm`` in a ``<file>.json`` sidecar (as the
  simulator writes), else default to 1 mm: a scanner frame is already a regular grid
  and the codec works in z.
* ``.npy``: a 2-D array of z in mm; float with NaN = invalid, or unsigned integers with
  0 = invalid.
* ``.npz``: the project's own grid file, written by :func:`save_grid`: ``z_mm`` and
  optionally ``k1_mm``, ``k2_mm``, ``origin_mm``, ``pose``.
* ``.ply`` with an ``element range_grid``: a Stanford/Cyberware range scan in metres
  (the bunny scans).  Grid rows follow y and columns x in the scan's own frame; the
  regular grid takes the median pitch along each axis (about 0.5 x 0.7 mm for the
  bunny), so x and y of a sample are approximated while z is exact.
* any other ``.ply``, ``.obj``, ``.stl``, ``.off``: a triangle mesh, resampled by
  structured planes (section 2.1, :mod:`.mesh`; needs open3d).

Lengths in a mesh, a range grid or an array file are taken in the file's convention
(millimetres, but metres for a Stanford range grid) unless ``units`` says otherwise
(:data:`UNITS`: ``"mm"`` or ``"m"``); everything returned is in mm.  An input that
yields no valid sample is an error that says what it saw and suggests the unit.

Every failure is an :class:`InputError` whose one-line message names the file.
Sizes are checked from headers before anything large is read.
"""

import json
import zipfile
from collections.abc import Callable, Iterable, Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError
from .grid import Grid
from .hints import Array, FloatArray, IntArray
from .camera import MM_PER_M
from .meshtext import EDGE_FOOTPRINTS, obj_chunks, ply_chunks, short_triangles, triangles, xyz_chunks
from .names import GRID_SUFFIXES, IMAGE_SUFFIXES, MESH_SUFFIXES, OUTPUT_SUFFIXES, UNITS
from .records import MAX_SAMPLES

__all__ = ["load_grid", "save_grid", "GRID_SUFFIXES", "MESH_SUFFIXES", "OUTPUT_SUFFIXES", "UNITS"]


def _fail(path: "str | PathLike[str]", reason: str) -> InputError:
    return InputError(f"{path}: {reason}")


def is_mesh_path(path: "str | PathLike[str]") -> bool:
    path = Path(path)
    suffix = path.suffix.lower()
    return suffix in MESH_SUFFIXES and not (suffix == ".ply" and _is_range_grid(path))


def load_grid(path: "str | PathLike[str]", *, pitch_mm: "Sequence[float] | None" = None,
              plane_spacing_mm: float = 3.0, sample_spacing_mm: float = 0.25, align: str = "pca",
              units: "str | None" = None, allow_empty: bool = False, camera: "dict[str, Any] | None" = None,
              depth_scale: "float | None" = None) -> Grid:
    """Load ``path`` as a :class:`Grid`.

    ``pitch_mm`` (row, column) overrides the pitch of a depth frame or array;
    ``plane_spacing_mm``, ``sample_spacing_mm`` and ``align`` set the resampling of a
    mesh (:func:`.mesh.resample_mesh`); ``units`` (a key of :data:`UNITS`) is the
    length unit of a mesh, range grid or array file when it is not the file's usual one.
    A grid with no valid sample is refused unless ``allow_empty`` (a recorded stream
    may hold a frame with nothing in view).

    A depth image's camera is ``camera`` (a :class:`.camera.Camera` config, its size
    the frame's when it has none), else its sidecar's ``intrinsics`` (the simulator
    writes them); ``depth_scale`` is
    the image's units per metre (default: the camera's, else 1000, millimetres), so
    a TUM frame (5000) or a RealSense D405 frame (10000) comes in at its true depth.
    Without a pitch, a frame with a camera takes the pixel footprint at its median
    depth (z / f), as the simulator does.
    """
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "no such file" if not path.exists() else "not a regular file")
    if units is not None and units not in UNITS:
        raise _fail(path, f"unknown units {units!r}: choose one of {', '.join(UNITS)}")
    suffix = path.suffix.lower()
    if units not in (None, "mm") and suffix in IMAGE_SUFFIXES:
        raise _fail(path, f"a 16-bit depth frame holds integer millimetres; --units {units} is for meshes, "
                          "range grids and arrays")
    mesh = is_mesh_path(path)
    try:
        grid = _read(path, suffix, mesh, units, plane_spacing_mm, sample_spacing_mm, align)
    except InputError:
        raise
    except (OSError, ValueError, SyntaxError, zipfile.BadZipFile, KeyError, EOFError) as exc:
        raise _fail(path, f"cannot read: {exc}") from None
    if not allow_empty and not grid.valid.any():
        raise _fail(path, f"no valid sample in its {grid.shape[0]} x {grid.shape[1]} grid"
                          + _unit_hint(suffix, units))
    return _placed(path, grid, suffix, mesh, pitch_mm, camera, depth_scale)


def _placed(path: Path, grid: Grid, suffix: str, mesh: bool, pitch_mm: "Sequence[float] | None",
            camera: "dict[str, Any] | None", depth_scale: "float | None") -> Grid:
    """A loaded grid with its camera and depth scale (depth images) and its pitch,
    from the arguments, else the sidecar beside the file."""
    # The sidecar is read once, and only when something is left to take from it.
    wanted = pitch_mm is None or (suffix in IMAGE_SUFFIXES and camera is None)
    sidecar = _sidecar(path) if wanted and suffix in IMAGE_SUFFIXES + (".npy",) else {}
    if suffix in IMAGE_SUFFIXES:
        grid = _with_camera(path, grid, camera or sidecar.get("intrinsics"), depth_scale)
    elif camera is not None or depth_scale is not None:
        raise _fail(path, "--intrinsics and --depth-scale are for 16-bit depth images (.png, .tif)")
    if mesh:                                    # a mesh's pitch is its plane and sample spacing
        return grid
    return _with_pitch(grid, pitch_mm if pitch_mm is not None else _sidecar_pitch(path, sidecar))


def _with_pitch(grid: Grid, pitch_mm: "Sequence[float] | None") -> Grid:
    """The grid with ``pitch_mm``; without one, a frame with a camera takes the pixel
    footprint at its median depth, and any other keeps its own."""
    if pitch_mm is None and grid.camera is not None and grid.valid.any():
        pitch_mm = grid.camera.footprint_mm(grid.z_mm)
    return grid if pitch_mm is None else grid.replace(k1_mm=pitch_mm[0], k2_mm=pitch_mm[1])


def _with_camera(path: Path, grid: Grid, config: "dict[str, Any] | None", depth_scale: "float | None") -> Grid:
    """A depth image's grid in mm by its depth scale, with its camera (if any)."""
    from .camera import Camera
    scale = float(depth_scale if depth_scale is not None else (config or {}).get("depth_scale", 1000.0))
    if not (np.isfinite(scale) and scale > 0):
        raise _fail(path, f"depth scale {scale:g}: it is units per metre, and must be positive")
    if scale != 1000.0:
        grid = grid.replace(z_mm=grid.z_mm * (MM_PER_M / scale))
    if config is None:
        return grid
    rows, cols = grid.shape
    try:
        camera = Camera.from_config({"width": cols, "height": rows, **config, "depth_scale": scale})
        camera.check_shape(grid.shape)
    except InputError as exc:
        raise _fail(path, str(exc)) from None
    return grid.replace(camera=camera)


def _read(path: Path, suffix: str, mesh: bool, units: "str | None", plane_spacing_mm: float,
          sample_spacing_mm: float, align: str) -> Grid:
    """The grid in a file, by its suffix (``mesh``: :func:`is_mesh_path`), in mm
    (``units``: see :func:`load_grid`)."""
    if suffix in IMAGE_SUFFIXES:
        return _load_image(path)
    if suffix == ".npy":
        return _scaled(_load_npy(path), UNITS[units or "mm"])
    if suffix == ".npz":
        return _scaled(_load_npz(path), UNITS[units or "mm"])
    if suffix == ".ply" and not mesh:
        return _load_range_grid(path, UNITS[units or "m"])
    if mesh:
        from .mesh import load_mesh, resample_mesh
        vertices, tris = load_mesh(path)
        return resample_mesh((vertices * UNITS[units or "mm"], tris), plane_spacing_mm, sample_spacing_mm,
                             align=align, source=str(path), units=units or "mm")
    raise _fail(path, f"unsupported file type {suffix or '(none)'}: expected one of "
                      f"{', '.join(GRID_SUFFIXES + MESH_SUFFIXES)}")


def _unit_hint(suffix: str, units: "str | None") -> str:
    """A hint for an input that came out empty: the unit, where the user can give one."""
    if suffix in IMAGE_SUFFIXES:
        return " (every pixel is 0, the invalid value)"
    if units in (None, "mm") and suffix != ".ply":
        return " (if its lengths are in metres, give --units m)"
    return ""


def _scaled(grid: Grid, mm_per_unit: float) -> Grid:
    """A grid whose lengths were read in file units, in mm."""
    if mm_per_unit == 1.0:
        return grid
    return grid.replace(z_mm=grid.z_mm * mm_per_unit, k1_mm=grid.k1_mm * mm_per_unit,
                        k2_mm=grid.k2_mm * mm_per_unit,
                        origin_mm=tuple(v * mm_per_unit for v in grid.origin_mm))


def _sidecar(path: Path) -> "dict[str, Any]":
    """The ``<file>.json`` beside a frame as a dict ({} when there is none, or when it
    is somebody else's JSON: not ours to read)."""
    sidecar = Path(f"{path}.json")
    try:
        meta = json.loads(sidecar.read_text()) if sidecar.is_file() else {}
    except ValueError as exc:
        raise _fail(sidecar, f"sidecar is not JSON ({exc})") from None
    return meta if isinstance(meta, dict) else {}


def _sidecar_pitch(path: Path, sidecar: "dict[str, Any]") -> "tuple[float, float] | None":
    """``pitch_mm`` of a frame's sidecar (:func:`_sidecar`), or None when it has none."""
    if "pitch_mm" not in sidecar:
        return None
    where = Path(f"{path}.json")
    try:
        k1, k2 = (float(v) for v in sidecar["pitch_mm"])
    except (ValueError, TypeError) as exc:
        raise _fail(where, f"sidecar pitch_mm is not [row_mm, column_mm] ({exc})") from None
    if not (k1 > 0 and k2 > 0 and np.isfinite(k1) and np.isfinite(k2)):
        raise _fail(where, f"sidecar pitch_mm must be positive, got {k1}, {k2}")
    return (k1, k2)


def _check_size(path: Path, shape: "tuple[int, ...]") -> None:
    if len(shape) != 2:
        raise _fail(path, f"expected a 2-D grid, got shape {tuple(shape)}")
    if shape[0] < 1 or shape[1] < 1:
        raise _fail(path, f"empty grid of shape {tuple(shape)}")
    if shape[0] * shape[1] > MAX_SAMPLES:
        raise _fail(path, f"grid of {shape[0]} x {shape[1]} exceeds the limit of {MAX_SAMPLES} samples")


def _depth_from_integers(path: Path, array: Array) -> FloatArray:
    if array.dtype.kind not in "ui":
        raise _fail(path, f"expected integer depth in mm, got {array.dtype}")
    if array.min(initial=0) < 0 or array.max(initial=0) > 65535:
        raise _fail(path, "depth values outside 0..65535 mm")
    z = array.astype(np.float64)
    z[array == 0] = np.nan
    return z


def _load_image(path: Path) -> Grid:
    import warnings

    from PIL import Image

    # Our own size limit (MAX_SAMPLES) is below Pillow's bomb warning and decides; a
    # header far beyond both makes Pillow refuse to open the file at all.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            image = Image.open(path)
        except Image.DecompressionBombError:
            raise _fail(path, f"its header declares more than {2 * (Image.MAX_IMAGE_PIXELS or 0)} pixels, above the "
                              f"limit of {MAX_SAMPLES} samples") from None
    with image:
        width, height = image.size
        _check_size(path, (height, width))
        if image.mode not in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
            raise _fail(path, f"not a 16-bit depth image (mode {image.mode}): expected uint16 millimetres")
        array = np.asarray(image)
    return Grid(_depth_from_integers(path, array))


def _load_npy(path: Path) -> Grid:
    with open(path, "rb") as f:
        if f.read(6) != b"\x93NUMPY":
            raise _fail(path, "not a NumPy .npy file (no \\x93NUMPY magic)")
    array = np.load(path, mmap_mode="r", allow_pickle=False)
    _check_size(path, array.shape)
    return Grid(_array_to_z(path, np.asarray(array)))


def _array_to_z(path: Path, array: Array) -> FloatArray:
    if array.dtype.kind == "f":
        z = np.array(array, dtype=np.float64)
        infinite = np.count_nonzero(np.isinf(z))
        if infinite:
            raise _fail(path, f"{infinite} samples are infinite: mark invalid samples with NaN")
        return z
    if array.dtype.kind == "u":
        return _depth_from_integers(path, array)
    raise _fail(path, f"expected float z (NaN = invalid) or unsigned depth (0 = invalid), got {array.dtype}")


def _npz_member_shape(archive: "zipfile.ZipFile", name: str) -> "tuple[int, ...]":
    npy: Any = np.lib.format            # (typed in numpy 2.4's stubs, untyped in 2.2's)
    with archive.open(name) as member:
        major, _ = npy.read_magic(member)
        read = npy.read_array_header_1_0 if major == 1 else npy.read_array_header_2_0
        shape, _, _ = read(member)
    return shape


def _load_npz(path: Path) -> Grid:
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
        if "z_mm.npy" not in names:
            found = ", ".join(sorted(n.removesuffix(".npy") for n in names)) or "nothing"
            raise _fail(path, f"no 'z_mm' array (found: {found})")
        _check_size(path, _npz_member_shape(archive, "z_mm.npy"))
    with np.load(path, allow_pickle=False) as data:
        fields: "dict[str, Any]" = {"z_mm": _array_to_z(path, data["z_mm"])}
        for key in ("k1_mm", "k2_mm"):
            if key in data:
                fields[key] = float(data[key])
        if "origin_mm" in data:
            fields["origin_mm"] = tuple(np.asarray(data["origin_mm"], dtype=float).ravel())
        if "pose" in data:
            fields["pose"] = np.asarray(data["pose"], dtype=float)
    return Grid(**fields)


# ------------------------------------------------------------- Stanford range grid

def _read_ply_header(path: Path) -> "tuple[list[str], int] | None":
    with open(path, "rb") as f:
        if f.readline(8).strip() != b"ply":   # LF or CRLF: bun045.ply has CRLF
            return None
        lines = []
        for _ in range(200):
            line = f.readline()
            if not line:
                break
            lines.append(line.decode("ascii", "replace").strip())
            if lines[-1] == "end_header":
                return lines, f.tell()
    return None


def _is_range_grid(path: Path) -> bool:
    try:
        header = _read_ply_header(path)
    except OSError:
        return False
    return header is not None and any(line.startswith("element range_grid") for line in header[0])


def _ply_header(path: Path) -> "tuple[list[str], int]":
    read = _read_ply_header(path)
    if read is None:
        raise _fail(path, "not a PLY file")
    return read


def _load_range_grid(path: Path, mm_per_unit: float = 1000.0) -> Grid:
    header, offset = _ply_header(path)
    info: "dict[str, str]" = {}
    elements: "list[tuple[str, int]]" = []
    props: "dict[str, list[str]]" = {}
    for line in header:
        t = line.split()
        if t[:1] == ["format"] and t[1:2] != ["ascii"]:
            raise _fail(path, f"only ascii range-grid PLY files are supported, got {' '.join(t[1:])}")
        if t[:1] == ["obj_info"] and len(t) >= 3:
            info[t[1]] = t[2]
        elif t[:1] == ["element"] and len(t) == 3:
            elements.append((t[1], int(t[2])))
            props[t[1]] = []
        elif t[:1] == ["property"] and elements:
            props[elements[-1][0]].append(t[-1])
    counts = dict(elements)
    try:
        rows, cols = int(info["num_rows"]), int(info["num_cols"])
    except (KeyError, ValueError):
        raise _fail(path, "range grid without obj_info num_rows / num_cols") from None
    _check_size(path, (rows, cols))
    n_vertices, n_cells = counts.get("vertex", 0), counts.get("range_grid", 0)
    if n_cells != rows * cols:
        raise _fail(path, f"range_grid has {n_cells} cells, expected num_rows x num_cols = {rows * cols}")
    if props.get("vertex", [])[:3] != ["x", "y", "z"]:
        raise _fail(path, "range-grid vertices must start with properties x y z")
    if [name for name, _ in elements][:2] != ["vertex", "range_grid"]:
        raise _fail(path, "expected the vertex element before the range_grid element")
    with open(path, "rb") as f:
        f.seek(offset)
        lines = f.read().decode("ascii", "replace").split("\n")
    if len(lines) < n_vertices + n_cells:
        raise _fail(path, f"truncated: {len(lines)} data lines, expected {n_vertices + n_cells}")
    width = len(props["vertex"])
    vertices = np.array(" ".join(lines[:n_vertices]).split(), dtype=np.float64)
    if vertices.size != n_vertices * width:
        raise _fail(path, "vertex lines do not have one value per declared property")
    xyz_m = vertices.reshape(n_vertices, width)[:, :3]
    # A cell is "0" (no return) or "1 <vertex index>".
    cells = lines[n_vertices:n_vertices + n_cells]
    index = np.array([c.split()[1] if c[:1] == "1" else -1 for c in cells], dtype=np.int64)
    if index.max(initial=-1) >= n_vertices:
        raise _fail(path, "a range-grid cell refers to a vertex that does not exist")
    grid_xyz = np.full((n_cells, 3), np.nan)
    grid_xyz[index >= 0] = xyz_m[index[index >= 0]] * mm_per_unit   # metres (the convention) -> mm
    return _regular_grid(path, grid_xyz.reshape(rows, cols, 3))


def _regular_grid(path: Path, xyz: FloatArray) -> Grid:
    """z(x, y) on the regular grid closest to a scanner's organised point grid."""
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    dx = np.nanmedian(np.diff(x, axis=1))
    dy = np.nanmedian(np.diff(y, axis=0))
    if not (np.isfinite(dx) and np.isfinite(dy) and dx != 0 and dy != 0):
        raise _fail(path, "too few valid neighbouring cells to find the grid pitch")
    # Make columns run along +x and rows along +y.
    if dx < 0:
        x, y, z = x[:, ::-1], y[:, ::-1], z[:, ::-1]
    if dy < 0:
        x, y, z = x[::-1], y[::-1], z[::-1]
    k2, k1 = abs(dx), abs(dy)
    rows, cols = np.indices(z.shape)
    origin = (float(np.nanmedian(x - cols * k2)), float(np.nanmedian(y - rows * k1)))
    return Grid(z, k1, k2, origin)


# ----------------------------------------------------------------------- writers

def save_grid(grid: Grid, path: "str | PathLike[str]", precision: int = 4, points: bool = False,
              max_edge_mm: "float | None" = None, progress: "Callable[[], object] | None" = None) -> None:
    """Write a grid by extension: .npy, .npz, .png (uint16 mm), .ply, .obj, .xyz (mm),
    .pcd (an organised point cloud in metres, NaN where invalid).

    Meshes and point lists are written in the input's own coordinates (``grid.pose``);
    a pinhole frame's (a grid with a camera) are its back-projection, in the camera's
    optical frame.  ``points`` writes a .ply as a point cloud in metres instead of a
    mesh.  A mesh leaves out triangles with an edge longer than ``max_edge_mm``; for a
    pinhole frame the default is :data:`.meshtext.EDGE_FOOTPRINTS` pixel footprints at
    the triangle's depth, so no triangle spans a depth edge; other grids keep every
    triangle unless it is given.  Meshes and point lists are written a block at a time,
    ``progress()`` (when given) called after each: a daemon's watchdog keeps ticking.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise _fail(path, f"unsupported output type {suffix or '(none)'}: expected one of "
                          f"{', '.join(OUTPUT_SUFFIXES)}")
    if suffix == ".npy":
        np.save(path, grid.z_mm)
    elif suffix == ".npz":
        np.savez_compressed(path, z_mm=grid.z_mm, k1_mm=grid.k1_mm, k2_mm=grid.k2_mm,
                            origin_mm=np.array(grid.origin_mm), pose=grid.pose)
    elif suffix == ".png":
        _save_png(grid, path)
    elif suffix == ".pcd":
        _save_pcd(grid, path)
    elif points and suffix == ".ply":
        _write(path, ply_chunks(grid.points_mm() / MM_PER_M, np.zeros((0, 3), np.int64), units="m"), progress)
    else:
        vertices = grid.points_mm()
        if suffix == ".xyz":
            _write(path, xyz_chunks(vertices, precision), progress)
            return
        tris = _mesh_triangles(grid, vertices, max_edge_mm)
        _write(path, obj_chunks(vertices, tris, precision) if suffix == ".obj" else ply_chunks(vertices, tris),
               progress)


def _write(path: Path, chunks: "Iterable[str | bytes]", progress: "Callable[[], object] | None") -> None:
    """Write text or bytes pieces to ``path`` as they come (a large mesh is never
    held whole)."""
    with open(path, "wb") as file:
        for chunk in chunks:
            file.write(chunk.encode("ascii") if isinstance(chunk, str) else chunk)
            if progress is not None:
                progress()


def _mesh_triangles(grid: Grid, vertices: FloatArray, max_edge_mm: "float | None") -> IntArray:
    tris = triangles(grid.valid)
    if max_edge_mm is None and grid.camera is not None:
        depth_mm, focal_px = grid.z_mm[grid.valid], min(grid.camera.fx, grid.camera.fy)

        def by_depth(block: IntArray) -> FloatArray:  # EDGE_FOOTPRINTS pixel footprints at the triangle's depth
            return EDGE_FOOTPRINTS * depth_mm[block].mean(axis=1) / focal_px
        return short_triangles(tris, vertices, by_depth)
    return tris if max_edge_mm is None else short_triangles(tris, vertices, max_edge_mm)


def _save_pcd(grid: Grid, path: Path) -> None:
    """An organised PCD (width x height, x y z float32 in metres, NaN = invalid), as
    PCL writes a depth camera's cloud; written by pypcd4."""
    from pypcd4 import Encoding, PointCloud  # type: ignore[attr-defined]
    rows, cols = grid.shape
    cloud = PointCloud.from_xyz_points(grid.organised_points_m().reshape(-1, 3).astype(np.float32))
    PointCloud(cloud.metadata.derive(width=cols, height=rows), cloud.pc_data).save(path, encoding=Encoding.BINARY)


def _save_png(grid: Grid, path: Path) -> None:
    from PIL import Image

    valid = grid.valid
    z = np.rint(np.where(valid, grid.z_mm, 0.0))
    if np.any(valid & ((z < 1) | (z > 65535))):
        raise _fail(path, "a uint16 PNG stores 1..65535 mm; this grid has valid z outside that range "
                          "(write .npy or .npz instead)")
    Image.fromarray(z.astype(np.uint16)).save(path)


