"""The codec's parameters, declared once, in a module that imports nothing but names.

Each :class:`Param` is one setting a user gives a codec: its name, type, unit, default,
check and help.  Everything that takes a codec setting is made from these rows:

* the command line's options (``--max-error``: ``surfpatch.commands.common.add_codec_option``);
* the encoder daemon's settings, their TOML keys and environment variables
  (``max-error``, ``SURFPATCH_MAX_ERROR``: ``surfpatch.daemon.config``);
* the codecs' constructors and configs (``CompactCodec(max_error_mm=)``: :attr:`Param.field`);
* the numcodecs and zarr configs (``max_error``: :attr:`Param.key`);
* which way of coding takes which option (:data:`CODEC_OPTIONS`).

:meth:`Param.parse` is the one check they share, so no front door accepts a value
another refuses.  A front door may state its own default (the encoder daemon's
``max-error`` is 1 mm, where a codec built without one is lossless); the row holds the
codec's.
"""

from dataclasses import dataclass
from typing import Any

from .names import EFFORTS, TRANSFORMS

__all__ = ["Param", "CODEC_PARAMS", "CODEC_OPTIONS", "CODEC_DEFAULTS"]


@dataclass(frozen=True)
class Param:
    """One codec setting: ``name`` as the command line, the daemons' TOML and (upper
    case, ``SURFPATCH_``) the environment spell it."""

    name: str
    type: type
    default: object
    help: str
    #: The ways of coding that take it (``paper``, ``compact``, ``compact transform``).
    modes: "tuple[str, ...]"
    unit: str = ""
    metavar: "str | None" = None
    choices: "tuple[str, ...] | None" = None
    low: "float | None" = None
    high: "float | None" = None
    #: Whether ``high`` itself is refused.
    high_open: bool = False
    #: Whether 0 is allowed below ``low`` (a lossless bound).
    zero_allowed: bool = False
    #: Whether None is allowed (the codec then picks, as for the precision).
    optional: bool = False
    #: A stream setting (the key interval): never in a codec's config.
    stream: bool = False

    @property
    def key(self) -> str:
        """The Python spelling, as numcodecs and zarr configs hold it (``max_error``)."""
        return self.name.replace("-", "_")

    @property
    def field(self) -> str:
        """The codec constructor's argument and config key, with its unit (``max_error_mm``)."""
        return self.key + (f"_{self.unit}" if self.unit else "")

    def parse(self, value: object) -> Any:
        """``value`` (text from a command line or the environment, or a number) as this
        setting's type, checked; ValueError saying what it must be, without its name."""
        if value is None:
            if self.optional:
                return None
            raise ValueError(f"must be {self.describe()}, got none")
        if self.choices is not None:
            if value in self.choices:
                return value
        else:
            number = self._number(value)
            if number is not None and self._in_range(number):
                return number
        raise ValueError(f"must be {self.describe()}, got {value!r}")

    def check(self, value: object, spelt: "str | None" = None) -> Any:
        """:meth:`parse`, its ValueError naming the setting as ``spelt`` (its name)."""
        try:
            return self.parse(value)
        except ValueError as exc:
            raise ValueError(f"{spelt or self.name} {exc}") from None

    def describe(self) -> str:
        """What a value must be, in words (``0 (lossless) or 1e-06..1e+06 mm``)."""
        if self.choices is not None:
            return "one of " + ", ".join(self.choices)
        kind = "an integer" if self.type is int else "a number"
        unit = f" {self.unit}" if self.unit else ""
        if self.low is None or self.high is None:
            return kind + unit
        span = f"{self.low:g}..{self.high:g}" if not self.high_open else f"in [{self.low:g}, {self.high:g})"
        if self.zero_allowed:
            return f"0 (lossless) or {span}{unit}"
        return f"{kind} {span}{unit}" if self.type is int else f"{span}{unit}"

    def _number(self, value: object) -> "int | float | None":
        """``value`` as the setting's type, or None when it is not one (True, "x", 2.5 for a Q)."""
        if isinstance(value, bool):
            return None
        try:
            number: "int | float" = self.type(value)
        except (TypeError, ValueError, OverflowError):
            return None
        if self.type is int and not isinstance(value, str) and number != value:
            return None
        return number

    def _in_range(self, number: "int | float") -> bool:
        if number != number:                                                     # NaN
            return False
        if self.zero_allowed and number == 0:
            return True
        if self.low is not None and number < self.low:
            return False
        if self.high is not None and (number >= self.high if self.high_open else number > self.high):
            return False
        return True


_PAPER, _COMPACT, _TRANSFORM = "paper", "compact", "compact transform"

#: The codec settings, by name, in the order the command line lists them.
CODEC_PARAMS: "dict[str, Param]" = {p.name: p for p in (
    Param("transform", str, "dct", "the paper's row transform (Tables 1-3)", (_PAPER, _TRANSFORM),
          choices=TRANSFORMS),
    Param("q", int, 100, "quality: percentage of coefficients kept, 1..100 (the paper's Q)", (_PAPER, _TRANSFORM),
          metavar="Q", low=1, high=100),
    Param("precision", int, None, "decimal places of the coefficients; unset: 5 for dft, 4 for dct and dwt, "
          "which keep Q=100 within 0.001 mm", (_PAPER, _TRANSFORM), metavar="N", low=0, high=12, optional=True),
    # 0 or at least 1e-6 mm: a smaller positive bound overflows the levels of any float
    # frame, so every frame would fail.
    Param("max-error", float, 0.0, "every valid sample decodes within MM of the input (0: lossless, for "
          "integer-mm frames); the errors are centred on 0", (_COMPACT,), unit="mm", metavar="MM", low=1e-6,
          high=1e6, zero_allowed=True),
    Param("relative-error", float, 0.0, "...or within R * depth where that is larger: max(MM, R * z), the bound "
          "time-of-flight and structured-light noise calls for", (_COMPACT,), metavar="R", low=0, high=1,
          high_open=True),
    Param("effort", str, "fast", "fast: real-time, 2-5 ms a 640 x 480 frame; max: contexts learned for each "
          "frame, records 2.9-14.9 % smaller on the real frames benched, for 4-8 times the encode time "
          "(10-18 ms). The record says which made it; decoding needs no option", (_COMPACT,), choices=EFFORTS),
    Param("key-interval", int, 1, "code a sensor's frames against the previous one, with a key frame every N "
          "(1: every frame stands alone)", (_COMPACT,), metavar="N", low=1, high=100000, stream=True),
)}

#: The codec options each way of coding takes.  A compact record with a transform
#: codes the paper's coefficients instead of bounding the error.  Every front door
#: refuses an option the way it codes would ignore (:func:`surfpatch.codec.choose_codec`),
#: so none is ever silently dropped.
CODEC_OPTIONS: "dict[str, tuple[str, ...]]" = {
    mode: tuple(p.name for p in CODEC_PARAMS.values() if mode in p.modes) for mode in (_PAPER, _COMPACT, _TRANSFORM)}

#: The value of each codec option a user leaves out (``surfpatch encode``'s; the
#: encoder daemon states its own in its settings table).
CODEC_DEFAULTS: "dict[str, object]" = {p.name: p.default for p in CODEC_PARAMS.values()}
