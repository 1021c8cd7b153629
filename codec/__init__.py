"""surfpatch.codec: the paper's structured-plane surface codec.

Pure numerics (numpy, scipy, PyWavelets); open3d is imported only by the mesh
resampling of :mod:`.mesh`, and only when a mesh is loaded.

    >>> from surfpatch.codec import Grid, encode, decode, densify
    >>> record = encode(grid, "dct", q=50)          # ASCII text, Table 2
    >>> sparse = decode(record, "dct")              # Grid, NaN = invalid
    >>> dense = densify(sparse, 3, "laplace")       # 3 new rows per gap
"""

from .codecs import CompactCodec, PaperCodec, decode, encode, get_codec, register_codec
from .densify import METHODS, densify
from .errors import InputError, RecordError, SurfpatchError
from .files import load_record, save_record
from .experiment import evaluate, load_dense, sparse_rows
from .grid import Grid
from .loaders import load_grid, save_grid
from .metrics import compression_rate, error_stats, reference_sizes
from .records import DEFAULT_PRECISION, TRANSFORMS, dumps, loads

__all__ = ["Grid", "encode", "decode", "densify", "evaluate", "load_dense", "sparse_rows", "load_grid",
           "save_grid", "load_record", "save_record", "PaperCodec", "CompactCodec", "get_codec", "register_codec", "dumps", "loads",
           "error_stats", "reference_sizes", "compression_rate", "TRANSFORMS", "METHODS",
           "DEFAULT_PRECISION", "SurfpatchError", "InputError", "RecordError"]
