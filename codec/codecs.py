"""Codec objects: an id and a JSON-safe config that travels with the data.

Every codec also gives its own stream coders, for a sensor's frames in order:
``codec.stream_encoder(key_interval=1)`` (``.encode(grid, seq)``, ``.reset()``,
``.stateful``) and ``codec.stream_decoder()`` (``.decode(text, source)``,
``.reset()``).  A frame codec's streams are stateless, each frame alone; the compact
profile's keep the previous frame and code delta frames against it.  Stream settings
(the key interval) belong to the stream, not to the codec config: a decoder needs no
knob to follow a stream.  The daemons see codecs only through this interface and the
registry (:func:`get_codec`, :func:`profile_codec`); every front door (``encode``,
the encoder daemon and its config files, the demo) turns its options into a codec
through :func:`choose_codec`, which refuses an option the choice would ignore.

A codec rebuilds from its config alone (``get_codec(codec.get_config())``), so a
record's sidecar or a wire header says everything a decoder needs.  When an encoded
format changes, its id changes, so old data never decodes with the wrong algorithm.
"""

from .errors import RecordError, SurfpatchError
from .grid import Grid
from .names import CODEC_OPTIONS
from .quality import check_q
from .records import TRANSFORMS, dumps, loads, resolve_precision

__all__ = ["PaperCodec", "CompactCodec", "CompactCodecV2", "get_codec", "register_codec", "registered_codecs",
           "profile_codec", "PROFILES", "choose_codec", "OptionConflict", "CODEC_DEFAULTS", "FrameStreamEncoder",
           "FrameStreamDecoder", "encode", "decode"]

_REGISTRY = {}


def register_codec(cls):
    _REGISTRY[cls.codec_id] = cls
    return cls


def registered_codecs():
    """The registered codec classes, by id."""
    return dict(_REGISTRY)


class FrameStreamEncoder:
    """The stream encoder of a frame codec: every frame coded alone."""

    stateful = False

    def __init__(self, codec):
        self.codec = codec

    def encode(self, grid, seq=None):
        return self.codec.encode(grid)

    def reset(self):
        pass


class FrameStreamDecoder:
    """The stream decoder of a frame codec: every record decoded alone."""

    def __init__(self, codec):
        self.codec = codec

    def decode(self, text, source="record"):
        return self.codec.decode(text, source=source)

    def reset(self):
        pass


def _frame_stream(codec, key_interval):
    if int(key_interval) != 1:
        raise ValueError(f"{codec.codec_id} codes every frame alone: the key interval must be 1, got {key_interval}")
    return FrameStreamEncoder(codec)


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

    def stream_encoder(self, key_interval=1):
        return _frame_stream(self, key_interval)

    def stream_decoder(self):
        return FrameStreamDecoder(self)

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

    codec_id = "surfpatch.compact.v3"
    #: The record format this codec writes; it reads every format this surfpatch reads.
    version = 3

    def __init__(self, max_error_mm=0.0, relative_error=0.0, transform=None, q=100, precision=None, effort="fast"):
        from .compact.bound import _check_bound, _check_effort
        self.max_error_mm, self.relative_error = _check_bound(max_error_mm, relative_error)
        self.effort, _ = _check_effort(effort, self.version)
        if transform is not None and transform not in TRANSFORMS:
            raise ValueError(f"unknown transform {transform!r}: choose one of {', '.join(TRANSFORMS)}")
        if transform is not None and self.effort != "fast":
            raise ValueError("the effort is a bound-mode setting: transform mode codes the paper's coefficients "
                             "one way")
        self.transform = transform
        self.q = check_q(q)
        if transform is None:
            self.precision = None
        else:
            self.precision = resolve_precision(transform, precision)

    def encode(self, grid):
        from .compact import encode_compact
        return encode_compact(grid, self.max_error_mm, self.relative_error, self.transform, self.q, self.precision,
                              self.effort, self.version)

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

    def stream_encoder(self, key_interval=1):
        """Bound-mode frames against the previous one, a key frame every
        ``key_interval`` (:class:`.compact.TemporalEncoder`); with 1, or in transform
        mode, every frame alone."""
        if self.transform is None and int(key_interval) > 1:
            from .compact import TemporalEncoder
            return TemporalEncoder(self.max_error_mm, self.relative_error, key_interval, self.effort, self.version)
        return _frame_stream(self, key_interval)

    def stream_decoder(self):
        """Follows any compact stream: key frames, delta frames, transform mode."""
        from .compact import TemporalDecoder
        return TemporalDecoder()

    def get_config(self):
        config = {"id": self.codec_id, "max_error_mm": self.max_error_mm, "relative_error": self.relative_error}
        if self.version >= 3 and self.transform is None:
            config["effort"] = self.effort
        if self.transform is not None:
            config.update(transform=self.transform, q=self.q, precision=self.precision)
        return config

    @classmethod
    def from_config(cls, config):
        config = dict(config)
        config.pop("key_interval", None)      # 0.2.0 put this stream setting in the codec config
        return cls(**config)

    def __repr__(self):
        name = type(self).__name__
        if self.transform is None:
            effort = f", effort={self.effort!r}" if self.version >= 3 else ""
            return f"{name}(max_error_mm={self.max_error_mm}, relative_error={self.relative_error}{effort})"
        return f"{name}(transform={self.transform!r}, q={self.q}, precision={self.precision})"


@register_codec
class CompactCodecV2(CompactCodec):
    """The compact profile as surfpatch 0.2 to 0.4 wrote it (format 2, base-85
    armour, fixed contexts): for data whose readers predate format 3.  Its config
    is the one those versions wrote, so their arrays and sidecars keep working; it
    decodes every format, like :class:`CompactCodec`."""

    codec_id = "surfpatch.compact.v2"
    version = 2


def encode(grid: Grid, transform="dct", q=100, precision=None):
    """Encode a grid to record text in the paper profile."""
    return PaperCodec(transform, q, precision).encode(grid)


def decode(text, transform, origin_mm=(0.0, 0.0), pose=None, source="record"):
    """Decode paper-profile record text (any Q: it is read from the header)."""
    grid, _ = loads(text, transform, source=source)
    return grid.replace(origin_mm=origin_mm, pose=grid.pose if pose is None else pose)


#: The profiles a user picks by name (``--profile``), and the codec class of each.
PROFILES = {"paper": PaperCodec, "compact": CompactCodec}


def profile_codec(profile, *, transform="dct", q=100, precision=None, max_error_mm=0.0, relative_error=0.0,
                  effort="fast"):
    """The codec of a named profile: the paper's with ``transform``, ``q`` and
    ``precision``; the compact bound mode with ``max_error_mm``, ``relative_error``
    and ``effort``."""
    if profile == "paper":
        return PaperCodec(transform, q, precision)
    if profile == "compact":
        return CompactCodec(max_error_mm, relative_error, effort=effort)
    raise ValueError(f"unknown profile {profile!r}: choose one of {', '.join(PROFILES)}")


#: The value of each codec option a user leaves out (``surfpatch encode``'s; the
#: encoder daemon states its own in its settings table).
CODEC_DEFAULTS = {"transform": "dct", "q": 100, "precision": None, "max-error": 0.0, "relative-error": 0.0,
                  "effort": "fast", "key-interval": 1}

_WHY_IGNORED = {   # mode -> (verb for one option, for several, why)
    "paper": ("needs", "need", "--profile compact: the paper profile keeps its Q rule"),
    "compact": ("goes", "go", "with --transform: a compact record without one is bounded by --max-error instead"),
    "compact transform": ("does not apply", "do not apply", "with --transform: a compact transform record keeps "
                          "the paper's Q rule instead of a bound, and codes every frame alone"),
}


class OptionConflict(SurfpatchError):
    """Codec options the chosen way of coding would ignore (one line naming them)."""


def _flag(name):
    return f"--{name}"


def choose_codec(profile, given, defaults=None, spell=_flag):
    """``(codec, stream settings, description)`` of ``profile`` with the options a user gave.

    ``given`` maps option names (:data:`~.names.CODEC_OPTIONS`) to the values the user
    set, and only those; ``defaults`` are the front door's values for the rest
    (:data:`CODEC_DEFAULTS` where it has none).  ``--transform`` with the compact profile
    codes that transform's coefficients.  An option the result would ignore raises
    :class:`OptionConflict`, naming it as ``spell`` spells it, so ``encode``, the encoder
    daemon, its TOML and environment layers and the demo refuse the same things.
    """
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}: choose one of {', '.join(PROFILES)}")
    given = {name: value for name, value in given.items() if value is not None}
    mode = "compact transform" if profile == "compact" and "transform" in given else profile
    ignored = [name for name in given if name not in CODEC_OPTIONS[mode]]
    if ignored:
        one, several, why = _WHY_IGNORED[mode]
        spelt = [spell(name) for name in ignored]
        names = spelt[0] if len(spelt) == 1 else f"{', '.join(spelt[:-1])} and {spelt[-1]}"
        raise OptionConflict(f"{names} {one if len(spelt) == 1 else several} {why}")
    v = {**CODEC_DEFAULTS, **(defaults or {}), **given}
    stream = {"key_interval": v["key-interval"] if mode == "compact" else 1}
    if mode == "paper":
        return PaperCodec(v["transform"], v["q"], v["precision"]), stream, f"{v['transform']} Q={v['q']}"
    if mode == "compact transform":
        codec = CompactCodec(transform=v["transform"], q=v["q"], precision=v["precision"])
        return codec, stream, f"compact {v['transform']} Q={v['q']}"
    codec = CompactCodec(v["max-error"], v["relative-error"], effort=v["effort"])
    described = (f"compact max error {codec.max_error_mm:g} mm"
                 + (f", relative {codec.relative_error:g}" if codec.relative_error else "")
                 + f", effort {codec.effort}"
                 + (f", key frame every {stream['key_interval']}" if stream["key_interval"] > 1 else ""))
    return codec, stream, described
