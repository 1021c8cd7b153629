"""The receiver's pure step: a record message in, its grid out (decoded, densified).

:func:`reconstruct` takes the message's frames; :func:`reconstruct_message` an
unpacked message, which is what the receiver's workers run (the main loop unpacks
and checks each message as it arrives).  Neither touches a socket or a file.
"""

import threading
import time
from collections import OrderedDict
from collections.abc import Callable

from surfpatch.codec import Grid, StreamDecoder, densify, get_codec, output_rows

from .wire import Message, Parts, WireError, unpack

#: A record stream: its sensor and its codec config (as text; None when it has none).
StreamKey = tuple[str, "str | None"]

__all__ = ["reconstruct", "reconstruct_message", "stream_key", "not_a_record", "StreamDecoders", "MAX_STREAMS"]

#: Streams (sensor and codec config) a receiver keeps a decoder for; the least recently
#: used goes first.  A decoder keeps its sensor's previous frame: 0.5 kept one per name
#: for ever, and 120 sensor names held 1 GB.
MAX_STREAMS = 64


class StreamDecoders:
    """Each stream's decoder, at most ``limit`` of them, the least recently used
    dropped first (its next delta record is then refused until a key frame, as after
    a loss).  ``get`` and item assignment as a dict's; safe from several threads."""

    def __init__(self, limit: int = MAX_STREAMS) -> None:
        self.limit = limit
        self._decoders: "OrderedDict[StreamKey, StreamDecoder]" = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: "StreamKey") -> "StreamDecoder | None":
        with self._lock:
            decoder = self._decoders.get(key)
            if decoder is not None:
                self._decoders.move_to_end(key)
            return decoder

    def __setitem__(self, key: "StreamKey", decoder: "StreamDecoder") -> None:
        with self._lock:
            self._decoders[key] = decoder
            self._decoders.move_to_end(key)
            while len(self._decoders) > self.limit:
                self._decoders.popitem(last=False)

    def __len__(self) -> int:
        return len(self._decoders)


def reconstruct(parts: Parts, densify_m: int = 0, method: str = "laplace", streams: "StreamDecoders | None" = None,
                timings: "dict[str, float] | None" = None, max_samples: "int | None" = None) -> "tuple[Message, Grid]":
    """Decode (and densify) one record message; return (message, grid).  ``timings``
    (a dict) gets ``decode_s`` and ``densify_s``.  A record whose grid, or densified
    grid, would have more than ``max_samples`` samples is refused (``over_budget``)
    before anything is decoded.

    ``streams`` (a dict the caller keeps) holds each sensor's stream decoder
    (``codec.stream_decoder()``), so records coded against the sensor's previous
    frame decode; without it every record is decoded alone, and such records are
    refused.  Raises WireError (reason = the failed check) or SurfpatchError
    (``bad_record``)."""
    message = unpack(parts)
    return message, reconstruct_message(message, densify_m, method, streams, timings, max_samples)


def not_a_record(message: Message) -> WireError:
    """The ``bad_topic`` WireError of a message that is no record, pointing at the
    likely mistake: frames come from a scanner's endpoint, not the encoder's."""
    hint = ("; frames come from a scanner (or replay, or simulate): connect the receiver to the encoder's "
            "--publish endpoint instead" if message.kind == "frame" else "")
    return WireError("bad_topic", f"the receiver takes record messages, not {message.kind} messages{hint}")


def stream_key(message: Message) -> "StreamKey":
    """The stream a record message decodes in: its sensor and codec config (a stream
    decoder keeps the sensor's previous frame for records coded against it)."""
    try:
        return message.sensor, repr(sorted(message.header["codec"].items()))
    except (AttributeError, KeyError, TypeError):
        return message.sensor, None


def reconstruct_message(message: Message, densify_m: int = 0, method: str = "laplace",
                        streams: "StreamDecoders | None" = None, timings: "dict[str, float] | None" = None,
                        max_samples: "int | None" = None, decoded: "Callable[[], object] | None" = None) -> Grid:
    """:func:`reconstruct` of an unpacked message: its grid.  ``decoded()``, when given,
    is called once the stream decoder is done with the record (the rest, densification,
    needs no order)."""
    if message.kind != "record":
        raise not_a_record(message)
    try:
        codec = get_codec(message.header["codec"])
    except (TypeError, ValueError) as exc:
        raise WireError("bad_codec", f"record codec config: {exc}") from None
    try:
        text = bytes(message.payload).decode("ascii")
    except UnicodeDecodeError:
        raise WireError("bad_record", "record payload is not ASCII") from None
    source = f"record {message.sensor}#{message.seq}"
    first = text.split("\n", 1)[0].rstrip("\r")
    if not type(codec).claims(first):
        raise WireError("bad_record", f"the record is not a {codec.codec_id} record (its header says that codec)")
    declared = codec.declared_shape(first, source)
    if list(declared) != list(message.header["shape"]):
        # Before decoding: what a record declares is what it allocates.
        raise WireError("bad_record", f"record declares {declared[0]} x {declared[1]}, its header "
                                      f"{message.header['shape'][0]} x {message.header['shape'][1]}")
    samples = output_rows(declared[0], densify_m) * declared[1]
    if max_samples is not None and samples > max_samples:
        raise WireError("over_budget", f"record of {declared[0]} x {declared[1]} would make {samples} samples "
                                       f"(with --densify {densify_m}); --max-samples is {max_samples}")
    started = time.perf_counter()
    if streams is not None:
        key = stream_key(message)
        decoder = streams.get(key)
        if decoder is None:
            decoder = streams[key] = codec.stream_decoder()
        grid = decoder.decode(text, source=source)
    else:
        grid = codec.decode(text, source=source)
    if decoded is not None:
        decoded()
    if list(grid.shape) != list(message.header["shape"]):
        raise WireError("bad_record", f"record decodes to {grid.shape}, header says {message.header['shape']}")
    if grid.camera is None and message.camera is not None:    # a paper record's travels in the wire header
        grid = grid.replace(camera=message.camera)
    decode_done = time.perf_counter()
    if densify_m:
        grid = densify(grid, densify_m, method)
    if timings is not None:
        timings.update(decode_s=decode_done - started, densify_s=time.perf_counter() - decode_done)
    return grid
