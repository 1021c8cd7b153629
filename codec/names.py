"""The codec's names and choices, in a module that imports nothing.

The command line builds its options from these (``surfpatch --help`` loads no
numerics), and the modules that implement each choice import them from here, so
there is one list of each.  The codec's settings are declared beside them, in
:mod:`.params`, which imports nothing but these.
"""

__all__ = ["TRANSFORMS", "METHODS", "ALIGNMENTS", "PROFILE_NAMES", "UNITS", "IMAGE_SUFFIXES", "GRID_SUFFIXES",
           "MESH_SUFFIXES", "INPUT_SUFFIXES", "OUTPUT_SUFFIXES", "RECORD_SUFFIXES", "COMPACT_SUFFIX",
           "COMPACT_FORMAT_PREFIX", "EFFORTS"]

#: The paper's row transforms (Tables 1-3).
TRANSFORMS = ("dft", "dct", "dwt")
#: Densification methods (section 2.5): the paper's Laplace fill, its proposed cubic, and
#: ours, the directional fill that follows edges crossing a gap at a slant.
METHODS = ("laplace", "cubic", "directional")
#: How a mesh is turned before it is cut into structured planes.
ALIGNMENTS = ("pca", "none")
#: The profiles a user picks by name (``--profile``).
PROFILE_NAMES = ("paper", "compact")
#: Millimetres per file unit, by the name ``--units`` takes.
UNITS = {"mm": 1.0, "m": 1000.0}
IMAGE_SUFFIXES = (".png", ".tif", ".tiff")
GRID_SUFFIXES = IMAGE_SUFFIXES + (".npy", ".npz")
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
#: Everything :func:`surfpatch.codec.load_grid` reads.
INPUT_SUFFIXES = GRID_SUFFIXES + MESH_SUFFIXES
#: Everything :func:`surfpatch.codec.save_grid` writes.
OUTPUT_SUFFIXES = (".npy", ".npz", ".png", ".ply", ".obj", ".xyz", ".pcd")
#: The suffix that names a paper record's transform.
RECORD_SUFFIXES = {f".{t}": t for t in TRANSFORMS}
#: The suffix ``surfpatch encode`` gives compact records it names itself.
COMPACT_SUFFIX = ".spc"
#: How every compact record's first line begins, whatever its version
#: (``surfpatch-compact/2``): how a file is known for one.
COMPACT_FORMAT_PREFIX = "surfpatch-compact/"
#: How hard the compact encoder works (``--effort``), fastest first: ``fast`` keeps
#: every frame real-time; ``max`` learns the frame's residual contexts (slower to
#: encode, a little slower to decode, smaller).  The record says which made it.
EFFORTS = ("fast", "max")
