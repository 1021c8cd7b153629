"""Codec objects: an id and a JSON-safe config that travels with the data.

A codec rebuilds from its config alone (``get_codec(codec.get_config())``), so a
record's sidecar or a wire header says everything a decoder needs.  When an encoded
format changes, its id changes, so old data never decodes with the wrong algorithm.
"""

from .errors import RecordError
from .grid import Grid
from .quality import check_q
from .records import TRANSFORMS, dumps, loads, resolve_precision

__all__ = ["PaperCodec", "CompactCodec", "get_codec", "register_codec", "encode", "decode"]

_REGISTRY = {}


def register_codec(cls):
    _REGISTRY[cls.codec_id] = cls
    return cls


def get_codec(config):
    """The codec a config describes; ValueError for an unknown id."""
    config = dict(config)
    codec_id = config.pop("id", None)
    if codec_id not in _REGISTRY:
        raise ValueError(f"unknown codec id {codec_id!r}: known ids are {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[codec_id].from_config(config)


@register_codec
class PaperCodec:
    """The paper's profile: Tables 1-3 ASCII records, exactly as the notes read them."""

    codec_id = "surfpatch.paper.v1"

    def __init__(self, transform="dct", q=100, precision=None):
        if transform not in TRANSFORMS:
            raise ValueError(f"unknown transform {transform!r}: choose one of {', '.join(TRANSFORMS)}")
        self.transform = transform
        self.q = check_q(q)
        self.precision = resolve_precision(transform, precision)

    def encode(self, grid):
        """Record text of ``grid``."""
        return dumps(grid, self.transform, self.q, self.precision)

    def decode(self, text, source="record", origin_mm=(0.0, 0.0), pose=None):
        """Grid of record ``text``; the header's Q must match the codec's."""
        grid, header = loads(text, self.transform, source=source)
        if header.q != self.q:
            raise RecordError(f"header has Q={header.q} but the codec says Q={self.q}", 1, source)
        return grid.replace(origin_mm=origin_mm, pose=grid.pose if pose is None else pose)

    def get_config(self):
        return {"id": self.codec_id, "transform": self.transform, "q": self.q, "precision": self.precision}

    @classmethod
    def from_config(cls, config):
        return cls(**config)

    def __repr__(self):
        return f"PaperCodec(transform={self.transform!r}, q={self.q}, precision={self.precision})"


@register_codec
class CompactCodec:
    """The compact profile (:mod:`.compact`): error-bounded, or the paper's transform
    with entropy-coded coefficients when ``transform`` is given."""

    codec_id = "surfpatch.compact.v2"

    def __init__(self, max_error_mm=0.0, relative_error=0.0, transform=None, q=100, precision=None, key_interval=1):
        from .compact.bound import _check_bound
        self.max_error_mm, self.relative_error = _check_bound(max_error_mm, relative_error)
        # For streams (TemporalEncoder): the codec itself codes every frame alone.
        self.key_interval = int(key_interval)
        if self.key_interval < 1:
            raise ValueError(f"key interval must be at least 1 frame, got {key_interval}")
        if transform is not None and transform not in TRANSFORMS:
            raise ValueError(f"unknown transform {transform!r}: choose one of {', '.join(TRANSFORMS)}")
        self.transform = transform
        self.q = check_q(q)
        if transform is None:
            self.precision = None
        else:
            self.precision = resolve_precision(transform, precision)

    def encode(self, grid):
        from .compact import encode_compact
        return encode_compact(grid, self.max_error_mm, self.relative_error, self.transform, self.q, self.precision)

    def decode(self, text, source="record", origin_mm=None, pose=None):
        """Grid of a compact record (its header carries placement and settings)."""
        from .compact import decode_compact
        grid = decode_compact(text, source)
        changes = {}
        if origin_mm is not None:
            changes["origin_mm"] = origin_mm
        if pose is not None:
            changes["pose"] = pose
        return grid.replace(**changes) if changes else grid

    def get_config(self):
        config = {"id": self.codec_id, "max_error_mm": self.max_error_mm, "relative_error": self.relative_error}
        if self.key_interval != 1:
            config["key_interval"] = self.key_interval
        if self.transform is not None:
            config.update(transform=self.transform, q=self.q, precision=self.precision)
        return config

    @classmethod
    def from_config(cls, config):
        return cls(**config)

    def __repr__(self):
        if self.transform is None:
            return f"CompactCodec(max_error_mm={self.max_error_mm}, relative_error={self.relative_error})"
        return f"CompactCodec(transform={self.transform!r}, q={self.q}, precision={self.precision})"


def encode(grid: Grid, transform="dct", q=100, precision=None):
    """Encode a grid to record text in the paper profile."""
    return PaperCodec(transform, q, precision).encode(grid)


def decode(text, transform, origin_mm=(0.0, 0.0), pose=None, source="record"):
    """Decode paper-profile record text (any Q: it is read from the header)."""
    grid, _ = loads(text, transform, source=source)
    return grid.replace(origin_mm=origin_mm, pose=grid.pose if pose is None else pose)
