"""Entropy coding of integer streams (the compact profile's armour is :mod:`.armour`).

The unit is a *section*: signed integers, each coded with the probability model of
its *context* (residuals whose neighbours look alike, the gaps between mask
exceptions, ...), in an order the decoder can follow: either context by context
(:func:`pack_streams`, whose decoder knows nothing but the counts) or in an order the
decoder reconstructs as it goes (the walk of :mod:`._walk`, which knows each sample's
context as it reaches it).  A section is::

    varint  side-information length S
    S bytes side information, raw-deflated: for each context c = 0 .. C-1:
                varint  n_c              number of values in the context
                if n_c > 0:
                  byte    K_c            alphabet size (largest token + 1, at least 2)
                  K_c bytes             -4 log2 of each token's frequency relative to the
                                         most frequent one, 0..126; 127 = absent
              or, in a section a decoder reads in walk order (format 3's residuals),
              whose walk gives every value its context: the total count once, as a
              varint, then for each context K_c (0 for an empty context) and its codes
    varint  W       number of 16-bit rANS words
    2W bytes        the rANS words, little-endian, of every value's token in order, on
                    two interleaved coder states (even values on one, odd on the other);
                    the first four words are the states the decoder starts from
    the rest        the raw bits of every large value, little-endian bit order

Each value v is zigzagged to u >= 0 (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...) and split
into a token and raw bits, as in JPEG XL's hybrid integers: u < 16 is its own token; a
larger u with k + 1 significant bits is token 12 + k followed by its k low bits, sent
as they are.  A context's table is the frequency of its tokens rounded to quarter
steps of log2 (under 0.002 bits per token), so it costs a few dozen bytes; both sides
turn it into the same 12-bit frequencies for the rANS coder (:mod:`.kernels.rans`).

Several sections in one payload are :func:`join_sections`: each but the last
prefixed by its length as a varint.
"""

import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import RecordError
from ..hints import IntArray

__all__ = ["pack_streams", "unpack_streams", "encode_section", "read_section", "Section", "join_sections",
           "split_sections", "MAX_MAGNITUDE", "MAX_TOKENS"]

MAX_MAGNITUDE = 2 ** 46          # |v| below this
_ABSENT = 127
MAX_TOKENS = 16 + 48             # tokens per context (kernels.rans.MAX_TOKENS, without loading numba)

def _kernels() -> Any:
    # Compiled on first use (and cached on disk): reading a paper record never loads numba.
    from .kernels import rans
    return rans

# --------------------------------------------------------------------------- varints

def _varints(values: "Iterable[int]") -> bytes:
    out = bytearray()
    for v in values:
        v = int(v)
        while v >= 0x80:
            out.append((v & 0x7F) | 0x80)
            v >>= 7
        out.append(v)
    return bytes(out)

class _Reader:
    def __init__(self, data: bytes, source: str) -> None:
        self.data = data
        self.pos = 0
        self.source = source

    def varint(self, limit: int) -> int:
        value = shift = 0
        while True:
            if self.pos >= len(self.data):
                raise RecordError("payload ends inside its side information", None, self.source)
            byte = self.data[self.pos]
            self.pos += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if not byte & 0x80:
                break
            if shift > 63:
                raise RecordError("a varint in the payload is too long", None, self.source)
        if value > limit:
            raise RecordError(f"payload declares {value}, more than the limit {limit}", None, self.source)
        return value

    def take(self, count: int) -> bytes:
        if self.pos + count > len(self.data):
            raise RecordError("payload ends inside its side information", None, self.source)
        chunk = self.data[self.pos:self.pos + count]
        self.pos += count
        return chunk

def join_sections(sections: "list[bytes]") -> bytes:
    """One payload of several sections: each but the last prefixed by its length."""
    return b"".join(_varints([len(s)]) + s for s in sections[:-1]) + sections[-1]

def split_sections(data: bytes, count: int, source: str = "record") -> "list[bytes]":
    """The ``count`` sections of :func:`join_sections` bytes."""
    reader = _Reader(data, source)
    sections: "list[bytes]" = []
    for _ in range(count - 1):
        sections.append(reader.take(reader.varint(len(data))))
    return sections + [data[reader.pos:]]

# --------------------------------------------------------------------------- tables

def _deflate_raw(data: bytes) -> bytes:
    """Raw DEFLATE (no zlib header) at level 9: the same bytes as Python 3.11's
    ``zlib.compress(data, 9, wbits=-15)``, whose keyword 3.10 lacks."""
    deflater = zlib.compressobj(9, zlib.DEFLATED, -15)
    return deflater.compress(data) + deflater.flush()


def _tables(code: IntArray) -> "tuple[IntArray, IntArray]":
    """(freq, cum) arrays, one row per context, for the rANS kernels."""
    rans = _kernels()
    present = code != _ABSENT
    weight = np.where(present, np.exp2(-code.astype(np.float64) / 4), 0.0)
    total = np.maximum(weight.sum(axis=1, keepdims=True), 1e-300)
    freq = np.where(present, np.maximum(1, np.floor(weight / total * rans.PROB_SCALE)), 0).astype(np.int64)
    used = present.any(axis=1)
    top = np.argmax(freq, axis=1)
    freq[np.arange(code.shape[0]), top] += np.where(used, rans.PROB_SCALE - freq.sum(axis=1), 0)
    return freq, np.cumsum(freq, axis=1) - freq

def encode_section(symbols: IntArray, raw: IntArray, nbits: IntArray, n: int, n_raw: int, histogram: IntArray,
                   words: IntArray, total_only: bool = False) -> bytes:
    """Section bytes of the first ``n`` symbols (context * 64 + token, uint16) and
    their per-context token ``histogram``, and the first ``n_raw`` raw bit fields
    (their values and bit counts, in token order); ``words`` is a work array of at
    least n + 4 uint16.  ``total_only``: the side information counts the values
    once, not per context (a section decoded in walk order, format 3)."""
    rans = _kernels()
    code, side = rans.write_tables(histogram, _ABSENT, total_only)
    freq, cum = _tables(code)
    n_words = rans.rans_encode(symbols, n, freq, cum, words) if n else 0
    side_bytes = _deflate_raw(side.tobytes())
    return (_varints([len(side_bytes)]) + side_bytes + _varints([n_words])
            + words[:n_words][::-1].astype("<u2").tobytes() + rans.pack_bits(raw, nbits, n_raw).tobytes())

def pack_streams(streams: "Sequence[Sequence[int] | IntArray]") -> bytes:
    """Section bytes of a list of signed integer arrays, one per context, coded
    context by context (see the module doc)."""
    rans = _kernels()
    counts = np.array([len(v) for v in streams], np.int64)
    values = np.concatenate([np.zeros(0, np.int64)] + [np.asarray(v, np.int64) for v in streams])
    contexts = np.repeat(np.arange(counts.size, dtype=np.uint16), counts)
    symbols, nbits = np.empty(values.size, np.uint16), np.empty(values.size, np.uint8)
    raw = np.empty(values.size, np.int64)
    histogram, largest = rans.tokenize(values, contexts, counts.size, symbols, raw, nbits)
    if largest >= 2 * MAX_MAGNITUDE:
        raise ValueError(f"a value of magnitude {largest // 2} is too large to code")
    return encode_section(symbols, raw, nbits, values.size, values.size, histogram,
                          np.empty(values.size + 4, np.uint16))

@dataclass
class Section:
    """A section read back: per-context counts, rANS tables, words and raw bytes."""
    counts: IntArray
    freq: IntArray
    cum: IntArray
    symbol: IntArray
    words: IntArray
    raw: IntArray

def read_section(data: bytes, n_contexts: int, max_values: int, source: str = "record",
                 total_only: bool = False) -> Section:
    """The :class:`Section` of section bytes; RecordError on damage to its framing.

    ``max_values`` bounds every declared count, so a forged payload cannot make the
    decoder allocate more than the grid it describes."""
    rans = _kernels()
    reader = _Reader(data, source)
    side_length = reader.varint(len(data))
    try:
        inflater = zlib.decompressobj(wbits=-15)
        side_bytes = inflater.decompress(reader.take(side_length), 80 * n_contexts + 16)
        if inflater.unconsumed_tail or not inflater.eof:
            raise RecordError("the payload's side information is too long or cut short", None, source)
    except zlib.error as error:
        raise RecordError(f"the payload's side information is damaged ({error})", None, source) from None
    n_words = reader.varint(len(data))
    words = np.frombuffer(reader.take(2 * n_words), "<u2").astype(np.uint16)
    raw = np.frombuffer(data[reader.pos:], np.uint8)
    counts, code, status = rans.read_tables(np.frombuffer(side_bytes, np.uint8), n_contexts, max_values, _ABSENT,
                                            total_only)
    if status:
        raise RecordError(rans.TABLE_FAULTS[status], None, source)
    if counts.sum() > max_values:
        raise RecordError(f"payload declares {counts.sum()} values, more than the grid holds", None, source)
    if counts.sum() == 0 and words.size:
        raise RecordError("the payload has coded words but no values", None, source)
    freq, cum = _tables(code)
    return Section(counts, freq, cum, rans.slot_table(freq, cum), words, raw)

def unpack_streams(data: bytes, n_contexts: int, max_values: int, source: str = "record") -> "list[IntArray]":
    """The context streams of :func:`pack_streams` bytes; RecordError on any damage."""
    rans = _kernels()
    section = read_section(data, n_contexts, max_values, source)
    contexts = np.repeat(np.arange(n_contexts, dtype=np.uint8), section.counts)
    tokens = np.zeros(0, np.uint8)
    if contexts.size:
        tokens, status = rans.rans_decode(section.words, contexts, section.freq, section.cum, section.symbol)
        if status:
            raise RecordError("the payload's coded part is " + ("cut short" if status == 1 else "damaged"),
                              None, source)
    values, status = rans.decode_values(tokens, section.raw)
    if status:
        raise RecordError("the payload's raw bits are " + ("cut short" if status == 1 else "too long"), None,
                          source)
    return np.split(values, np.cumsum(section.counts)[:-1])
