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

from pathlib import PurePath
from collections.abc import Callable
from typing import Any, Protocol, TypeVar


from .errors import RecordError, SurfpatchError
from .grid import Grid
from .hints import FloatArray
from .names import COMPACT_FORMAT_PREFIX, RECORD_SUFFIXES
from .params import CODEC_DEFAULTS, CODEC_OPTIONS, CODEC_PARAMS
from .quality import check_q
from .records import MAX_SAMPLES, TRANSFORMS, dumps, loads, record_lines, resolve_precision

__all__ = ["Codec", "StreamEncoder", "StreamDecoder", "PaperCodec", "CompactCodec", "CompactCodecV2", "get_codec", "register_codec", "registered_codecs",
           "record_codec", "declared_shape", "profile_codec", "PROFILES", "choose_codec", "OptionConflict",
           "CODEC_DEFAULTS", "FrameStreamEncoder", "FrameStreamDecoder", "encode", "decode"]

_REGISTRY: "dict[str, type[Codec]]" = {}

C = TypeVar("C", bound="type[Codec]")


class StreamEncoder(Protocol):
    """A sensor's frames in order to records (:meth:`Codec.stream_encoder`)."""

    stateful: bool

    def encode(self, grid: Grid, seq: "int | None" = None) -> str: ...

    def reset(self) -> None: ...


class StreamDecoder(Protocol):
    """A sensor's records in order to grids (:meth:`Codec.stream_decoder`)."""

    def decode(self, text: str, source: str = "record") -> Grid: ...

    def reset(self) -> None: ...


def register_codec(cls: C) -> C:
    """Register a :class:`Codec` subclass under its ``codec_id`` (a class decorator):
    its configs then rebuild it (:func:`get_codec`), and the records whose first line
    it :meth:`~Codec.claims` are read through it (:func:`record_codec`)."""
    if not (isinstance(cls, type) and issubclass(cls, Codec)) or not cls.codec_id:
        raise TypeError(f"{cls!r}: a codec is a Codec subclass with a codec_id")
    _REGISTRY[cls.codec_id] = cls
    return cls


class Codec:
    """The contract every registered codec keeps; the daemons, record files, the array
    API, numcodecs and zarr reach codecs through it and the registry alone.

    A codec is built from its config (``from_config(get_config())`` is the same
    codec), turns a :class:`Grid` into record text and back, and gives its stream
    coders.  Its records say whose they are in their first line: the registry asks
    each codec whether it :meth:`claims` a record, which tells the shape it declares
    before anything is decoded, and :meth:`for_record` gives the codec that decodes it.
    """

    #: Registry key; changes whenever the encoded format does.
    codec_id: str = ""
    #: What its records are called (in messages), and their first line described.
    kind: str = ""
    header_help: str = ""
    #: Whether a record's header holds its origin, pose and camera (else a record
    #: file's sidecar supplies them).
    header_places: bool = False

    def encode(self, grid: Grid) -> str:
        raise NotImplementedError

    def decode(self, text: str, source: str = "record", origin_mm: "tuple[float, float] | None" = None,
               pose: "FloatArray | None" = None, *, max_samples: int = MAX_SAMPLES) -> Grid:
        raise NotImplementedError

    def get_config(self) -> "dict[str, Any]":
        raise NotImplementedError

    @classmethod
    def from_config(cls, config: "dict[str, Any]") -> "Codec":
        return cls(**config)

    def stream_encoder(self, key_interval: int = 1) -> StreamEncoder:
        """Every frame coded alone, unless a codec keeps state between frames."""
        return _frame_stream(self, key_interval)

    def stream_decoder(self) -> StreamDecoder:
        return FrameStreamDecoder(self)

    @classmethod
    def claims(cls, first_line: str) -> bool:
        """Whether a record beginning with ``first_line`` is this codec's."""
        return False

    @classmethod
    def declared_shape(cls, first_line: str, source: str = "record") -> "tuple[int, int]":
        """(rows, cols) the record says it decodes to, from its first line alone: a
        reader holds it to a budget before decoding allocates for it."""
        raise NotImplementedError

    @classmethod
    def for_record(cls, text: str, source: str = "record", *, config: "dict[str, Any] | None" = None,
                   name: "str | None" = None, transform: "str | None" = None) -> "Codec":
        """The codec that decodes ``text``, a record this class claims: from its
        header, else its sidecar's ``config``, the file's ``name`` or a user's
        ``transform`` (RecordError when those do not apply)."""
        if transform is not None:
            raise RecordError(f"a {cls.kind} record names its own settings; --transform {transform} does not "
                              "apply", None, source)
        return cls.from_config({k: v for k, v in config.items() if k != "id"}) if config else cls()


def record_codec(text: str, source: str = "record") -> "type[Codec]":
    """The registered :class:`Codec` class whose records begin as ``text`` does (the
    first registered that claims it); RecordError naming what line 1 is instead."""
    first = record_lines(text, source)[0]
    for cls in _REGISTRY.values():
        if cls.claims(first):
            return cls
    kinds = [cls.header_help for cls in _REGISTRY.values() if cls.header_help]
    raise RecordError(f"not a surfpatch record: line 1 is neither {' nor '.join(kinds)}, it begins {first[:40]!r}",
                      None, source)


def declared_shape(text: str, source: str = "record") -> "tuple[int, int]":
    """(rows, cols) a record declares, by the codec that claims it."""
    first = text.split("\n", 1)[0].rstrip("\r")
    return record_codec(first, source).declared_shape(first, source)


def registered_codecs() -> "dict[str, type[Codec]]":
    """The registered codec classes, by id."""
    return dict(_REGISTRY)


class FrameStreamEncoder:
    """The stream encoder of a frame codec: every frame coded alone."""

    stateful = False

    def __init__(self, codec: Codec) -> None:
        self.codec = codec

    def encode(self, grid: Grid, seq: "int | None" = None) -> str:
        return self.codec.encode(grid)

    def reset(self) -> None:
        pass


class FrameStreamDecoder:
    """The stream decoder of a frame codec: every record decoded alone."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec

    def decode(self, text: str, source: str = "record") -> Grid:
        return self.codec.decode(text, source=source)

    def reset(self) -> None:
        pass


def _frame_stream(codec: Codec, key_interval: int) -> FrameStreamEncoder:
    if int(key_interval) != 1:
        raise ValueError(f"{codec.codec_id} codes every frame alone: the key interval must be 1, got {key_interval}")
    return FrameStreamEncoder(codec)


def get_codec(config: "dict[str, Any]") -> Codec:
    """The codec a config describes; ValueError for an unknown id."""
    config = dict(config)
    codec_id = config.pop("id", None)
    if codec_id not in _REGISTRY:
        raise ValueError(f"unknown codec id {codec_id!r}: known ids are {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[codec_id].from_config(config)


@register_codec
class PaperCodec(Codec):
    """The paper's profile: Tables 1-3 ASCII records, exactly as the notes read them."""

    codec_id = "surfpatch.paper.v1"
    kind = "paper"
    header_help = "a paper header (k1 k2 D1 D2 Q)"

    def __init__(self, transform: str = "dct", q: int = 100, precision: "int | None" = None) -> None:
        self.transform = str(CODEC_PARAMS["transform"].check(transform))
        self.q = check_q(q)
        self.precision = resolve_precision(transform, precision)

    def encode(self, grid: Grid) -> str:
        """Record text of ``grid``."""
        return dumps(grid, self.transform, self.q, self.precision)

    def decode(self, text: str, source: str = "record", origin_mm: "tuple[float, float] | None" = (0.0, 0.0),
               pose: "FloatArray | None" = None, *, max_samples: int = MAX_SAMPLES) -> Grid:
        """Grid of record ``text``; the header's Q must match the codec's."""
        try:
            grid, header = loads(text, self.transform, source=source, max_samples=max_samples)
        except RecordError as exc:
            if self.transform_from is None:
                raise
            raise _with_transform_hint(exc, text, self.transform, self.transform_from, max_samples) from None
        if header.q != self.q:
            raise RecordError(f"header has Q={header.q} but the codec says Q={self.q}", 1, source)
        return grid.replace(origin_mm=origin_mm or (0.0, 0.0), pose=grid.pose if pose is None else pose)

    #: Where :meth:`for_record` found the transform (None: a config said it).
    transform_from: "str | None" = None

    def get_config(self) -> "dict[str, Any]":
        return {"id": self.codec_id, "transform": self.transform, "q": self.q, "precision": self.precision}

    @classmethod
    def claims(cls, first_line: str) -> bool:
        words = first_line.split()
        if len(words) != 5:
            return False
        try:
            [float(w) for w in words[:2]] + [int(w) for w in words[2:]]
        except ValueError:
            return False
        return True

    @classmethod
    def declared_shape(cls, first_line: str, source: str = "record") -> "tuple[int, int]":
        words = first_line.split()
        return int(words[2]), int(words[3])

    @classmethod
    def for_record(cls, text: str, source: str = "record", *, config: "dict[str, Any] | None" = None,
                   name: "str | None" = None, transform: "str | None" = None) -> "PaperCodec":
        """The header names no transform: ``transform`` (--transform) says it, else the
        sidecar's ``config``, else the suffix of ``name`` (``.dft``, ``.dct``, ``.dwt``).
        Any Q decodes: it is the header's."""
        named = config.get("transform") if config else None
        if transform is not None and named is not None and transform != named:
            raise RecordError(f"--transform {transform} contradicts its sidecar ({named})", None, source)
        suffix = PurePath(name).suffix.lower() if name else ""
        chosen = transform or named or RECORD_SUFFIXES.get(suffix)
        if chosen is None:
            raise RecordError("a paper record, but cannot tell the transform: pass --transform, keep RECORD.json "
                              "beside it, or name it .dft, .dct or .dwt", None, source)
        q = int(text.split("\n", 1)[0].split()[4])
        codec = cls(chosen, q if 1 <= q <= 100 else 100)      # a Q out of range: loads names it, with its line
        codec.transform_from = ("--transform" if transform else "its sidecar" if named else f"its suffix {suffix}")
        return codec

    def __repr__(self) -> str:
        return f"PaperCodec(transform={self.transform!r}, q={self.q}, precision={self.precision})"


@register_codec
class CompactCodec(Codec):
    """The compact profile (:mod:`.compact`): error-bounded, or the paper's transform
    with entropy-coded coefficients when ``transform`` is given."""

    codec_id = "surfpatch.compact.v3"
    kind = "compact"
    header_help = f"a compact header ({COMPACT_FORMAT_PREFIX}N ...)"
    header_places = True
    #: The record format this codec writes; it reads every format this surfpatch reads.
    version = 3

    def __init__(self, max_error_mm: float = 0.0, relative_error: float = 0.0, transform: "str | None" = None,
                 q: int = 100, precision: "int | None" = None, effort: str = "fast") -> None:
        from .compact.bound import check_bound, check_effort
        self.max_error_mm, self.relative_error = check_bound(max_error_mm, relative_error)
        self.effort, _ = check_effort(effort, self.version)
        if transform is not None:
            CODEC_PARAMS["transform"].check(transform)
        if transform is not None and self.effort != "fast":
            raise ValueError("the effort is a bound-mode setting: transform mode codes the paper's coefficients "
                             "one way")
        self.transform = transform
        self.q = check_q(q)
        self.precision: "int | None" = None if transform is None else resolve_precision(transform, precision)

    def encode(self, grid: Grid) -> str:
        from .compact import encode_compact
        return encode_compact(grid, self.max_error_mm, self.relative_error, self.transform, self.q, self.precision,
                              self.effort, self.version)

    def decode(self, text: str, source: str = "record", origin_mm: "tuple[float, float] | None" = None,
               pose: "FloatArray | None" = None, *, max_samples: int = MAX_SAMPLES) -> Grid:
        """Grid of a compact record of any format (its header carries placement and settings)."""
        from .compact import decode_compact
        grid = decode_compact(text, source, max_samples=max_samples)
        changes: "dict[str, Any]" = {}
        if origin_mm is not None:
            changes["origin_mm"] = origin_mm
        if pose is not None:
            changes["pose"] = pose
        return grid.replace(**changes) if changes else grid

    def stream_encoder(self, key_interval: int = 1) -> StreamEncoder:
        """Bound-mode frames against the previous one, a key frame every
        ``key_interval`` (:class:`.compact.TemporalEncoder`); with 1, or in transform
        mode, every frame alone."""
        if self.transform is None and int(key_interval) > 1:
            from .compact import TemporalEncoder
            return TemporalEncoder(self.max_error_mm, self.relative_error, key_interval, self.effort, self.version)
        return _frame_stream(self, key_interval)

    def stream_decoder(self) -> StreamDecoder:
        """Follows any compact stream: key frames, delta frames, transform mode."""
        from .compact import TemporalDecoder
        return TemporalDecoder()

    @classmethod
    def claims(cls, first_line: str) -> bool:
        return first_line.startswith(COMPACT_FORMAT_PREFIX)

    @classmethod
    def declared_shape(cls, first_line: str, source: str = "record") -> "tuple[int, int]":
        from .compact.header import parse_compact_header
        header = parse_compact_header(first_line, source)
        return header.rows, header.cols

    @classmethod
    def for_record(cls, text: str, source: str = "record", *, config: "dict[str, Any] | None" = None,
                   name: "str | None" = None, transform: "str | None" = None) -> "CompactCodec":
        """Any compact codec decodes every compact format, and the header holds the
        settings: the sidecar's config is not needed."""
        if transform is not None:
            raise RecordError(f"a compact record names its own settings; --transform {transform} does not apply",
                              None, source)
        return cls()

    def get_config(self) -> "dict[str, Any]":
        config: "dict[str, Any]" = {"id": self.codec_id, "max_error_mm": self.max_error_mm, "relative_error": self.relative_error}
        if self.version >= 3 and self.transform is None:
            config["effort"] = self.effort
        if self.transform is not None:
            config.update(transform=self.transform, q=self.q, precision=self.precision)
        return config

    @classmethod
    def from_config(cls, config: "dict[str, Any]") -> "CompactCodec":
        config = dict(config)
        config.pop("key_interval", None)      # 0.2.0 put this stream setting in the codec config
        return cls(**config)

    def __repr__(self) -> str:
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


def encode(grid: Grid, transform: str = "dct", q: int = 100, precision: "int | None" = None) -> str:
    """Encode a grid to record text in the paper profile."""
    return PaperCodec(transform, q, precision).encode(grid)


def decode(text: str, transform: str, origin_mm: "tuple[float, float]" = (0.0, 0.0), pose: "FloatArray | None" = None,
           source: str = "record") -> Grid:
    """Decode paper-profile record text (any Q: it is read from the header)."""
    grid, _ = loads(text, transform, source=source)
    return grid.replace(origin_mm=origin_mm, pose=grid.pose if pose is None else pose)


#: The profiles a user picks by name (``--profile``), and the codec class of each.
PROFILES = {"paper": PaperCodec, "compact": CompactCodec}


def profile_codec(profile: str, *, transform: str = "dct", q: int = 100, precision: "int | None" = None,
                  max_error_mm: float = 0.0, relative_error: float = 0.0, effort: str = "fast") -> Codec:
    """The codec of a named profile: the paper's with ``transform``, ``q`` and
    ``precision``; the compact bound mode with ``max_error_mm``, ``relative_error``
    and ``effort``."""
    if profile == "paper":
        return PaperCodec(transform, q, precision)
    if profile == "compact":
        return CompactCodec(max_error_mm, relative_error, effort=effort)
    raise ValueError(f"unknown profile {profile!r}: choose one of {', '.join(PROFILES)}")


_WHY_IGNORED = {   # mode -> (verb for one option, for several, why)
    "paper": ("needs", "need", "--profile compact: the paper profile keeps its Q rule"),
    "compact": ("goes", "go", "with --transform: a compact record without one is bounded by --max-error instead"),
    "compact transform": ("does not apply", "do not apply", "with --transform: a compact transform record keeps "
                          "the paper's Q rule instead of a bound, and codes every frame alone"),
}


class OptionConflict(SurfpatchError):
    """Codec options the chosen way of coding would ignore (one line naming them)."""


def _flag(name: str) -> str:
    return f"--{name}"


def choose_codec(profile: str, given: "dict[str, Any]", defaults: "dict[str, Any] | None" = None,
                 spell: "Callable[[str], str]" = _flag) -> "tuple[Codec, dict[str, int], str]":
    """``(codec, stream settings, description)`` of ``profile`` with the options a user gave.

    ``given`` maps option names (:data:`~.params.CODEC_OPTIONS`) to the values the user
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


def _with_transform_hint(error: RecordError, text: str, transform: str, origin: str, limit: int) -> RecordError:
    """``error`` (a paper record that failed as ``transform``) saying which transform it
    was read as and why, and which one it does parse as, if any (a DCT record named
    .dft failed with "line 2: L must be an integer" and no word of the transform)."""
    hint = f" (read as a {transform} record, from {origin}"
    for other in TRANSFORMS:
        if other != transform:
            try:
                loads(text, other, source="", max_samples=limit)
            except RecordError:
                continue
            hint += f"; it parses as a {other} record: pass --transform {other} or rename it"
            break
    return RecordError(error.message + hint + ")", error.line, error.source)
