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
    "Grid": ".grid", "Camera": ".camera", "DISTORTION_MODELS": ".camera", "rays_cache_bytes": ".camera",
    "encode": ".codecs", "decode": ".codecs", "PaperCodec": ".codecs", "CompactCodec": ".codecs",
    "CompactCodecV2": ".codecs",
    "Codec": ".codecs", "StreamEncoder": ".codecs", "StreamDecoder": ".codecs", "get_codec": ".codecs", "register_codec": ".codecs", "registered_codecs": ".codecs",
    "record_codec": ".codecs", "declared_shape": ".codecs",
    "profile_codec": ".codecs", "PROFILES": ".codecs", "choose_codec": ".codecs", "OptionConflict": ".codecs",
    "CODEC_DEFAULTS": ".codecs",
    "densify": ".densification", "output_rows": ".densification",
    "evaluate": ".experiment", "load_dense": ".experiment", "sparse_rows": ".experiment",
    "load_record": ".files", "save_record": ".files", "decode_record_text": ".files", "record_text": ".files",
    "load_grid": ".loaders", "save_grid": ".loaders", "is_mesh_path": ".loaders", "load_mesh": ".mesh",
    "grid_triangles": ".meshtext",
    "compression_rate": ".measures", "error_stats": ".measures", "reference_sizes": ".measures",
    "DEFAULT_PRECISION": ".records", "dumps": ".records", "loads": ".records",
    "warm_up": ".warm",
}

__all__ = sorted([*_EXPORTS, "TRANSFORMS", "METHODS", "SurfpatchError", "InputError", "RecordError"])
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

if TYPE_CHECKING:                # what a type checker sees of the names loaded on first use
    from .camera import DISTORTION_MODELS, Camera, rays_cache_bytes  # noqa: F401
    from .codecs import CODEC_DEFAULTS, Codec, CompactCodec, CompactCodecV2, OptionConflict, PROFILES  # noqa: F401
    from .codecs import PaperCodec, StreamDecoder, StreamEncoder, choose_codec, declared_shape, decode  # noqa: F401
    from .codecs import encode, get_codec, profile_codec, record_codec, register_codec  # noqa: F401
    from .codecs import registered_codecs  # noqa: F401
    from .densification import densify, output_rows  # noqa: F401
    from .experiment import evaluate, load_dense, sparse_rows  # noqa: F401
    from .files import decode_record_text, load_record, record_text, save_record  # noqa: F401
    from .grid import Grid  # noqa: F401
    from .loaders import is_mesh_path, load_grid, save_grid  # noqa: F401
    from .measures import compression_rate, error_stats, reference_sizes  # noqa: F401
    from .mesh import load_mesh  # noqa: F401
    from .meshtext import grid_triangles  # noqa: F401
    from .records import DEFAULT_PRECISION, dumps, loads  # noqa: F401
    from .warm import warm_up  # noqa: F401
