"""surfpatch.codec: the paper's structured-plane surface codec, and the compact profile.

Pure numerics (numpy, scipy, PyWavelets; numba for the compact profile's kernels);
open3d is imported only by the mesh resampling of :mod:`.mesh`, and only when a mesh
is loaded.

    >>> from surfpatch.codec import Grid, encode, decode, densify
    >>> record = encode(grid, "dct", q=50)          # ASCII text, Table 2
    >>> sparse = decode(record, "dct")              # Grid, NaN = invalid
    >>> dense = densify(sparse, 3, "laplace")       # 3 new rows per gap

Names load on first use (PEP 562), so ``import surfpatch.codec`` and its
:mod:`.names` and :mod:`.errors` cost nothing until a function is called: the
command line's ``--help`` stays instant.
"""

from typing import TYPE_CHECKING

from surfpatch.base import lazy_exports

from .errors import InputError, RecordError, SurfpatchError  # noqa: F401  (public, in __all__)
from .names import METHODS, TRANSFORMS  # noqa: F401  (public, in __all__)

#: public name -> the module that defines it
_EXPORTS = {
    "Grid": ".grid", "Camera": ".camera", "rays_cache_bytes": ".camera",
    "encode": ".codecs", "decode": ".codecs", "PaperCodec": ".codecs", "CompactCodec": ".codecs",
    "CompactCodecV2": ".codecs",
    "Codec": ".codecs", "StreamEncoder": ".codecs", "StreamDecoder": ".codecs", "get_codec": ".codecs", "register_codec": ".codecs", "registered_codecs": ".codecs",
    "record_codec": ".codecs", "declared_shape": ".codecs",
    "profile_codec": ".codecs", "PROFILES": ".codecs", "choose_codec": ".codecs", "OptionConflict": ".codecs",
    "CODEC_DEFAULTS": ".codecs",
    "densify": ".densification", "output_rows": ".densification",
    "evaluate": ".experiment", "load_dense": ".experiment", "sparse_rows": ".experiment",
    "load_record": ".files", "save_record": ".files",
    "load_grid": ".loaders", "save_grid": ".loaders", "is_mesh_path": ".loaders", "load_mesh": ".mesh",
    "grid_triangles": ".meshtext",
    "compression_rate": ".measures", "error_stats": ".measures", "reference_sizes": ".measures",
    "DEFAULT_PRECISION": ".records", "dumps": ".records", "loads": ".records",
    "warm_up": ".warm",
}

__all__ = sorted([*_EXPORTS, "TRANSFORMS", "METHODS", "SurfpatchError", "InputError", "RecordError"])
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

if TYPE_CHECKING:                # what a type checker sees of the names loaded on first use
    from .camera import Camera, rays_cache_bytes
    from .codecs import (CODEC_DEFAULTS, Codec, CompactCodec, CompactCodecV2, OptionConflict, PROFILES,
                         PaperCodec, StreamDecoder, StreamEncoder, choose_codec, declared_shape, decode,
                         encode, get_codec, profile_codec, record_codec, register_codec, registered_codecs)
    from .densification import densify, output_rows
    from .experiment import evaluate, load_dense, sparse_rows
    from .files import load_record, save_record
    from .grid import Grid
    from .loaders import is_mesh_path, load_grid, save_grid
    from .measures import compression_rate, error_stats, reference_sizes
    from .mesh import load_mesh
    from .meshtext import grid_triangles
    from .records import DEFAULT_PRECISION, dumps, loads
    from .warm import warm_up
