"""Entropy coding of integer streams, and the printable armour of the compact profile.

A compact payload is a set of *context streams*: each context is a sequence of signed
integers that share one probability model (residuals whose neighbours look alike, the
gaps between mask exceptions, ...).  :func:`pack_streams` writes them as::

    varint  side-information length S
    S bytes side information, raw-deflated: for each context c = 0 .. C-1:
                varint  n_c              number of values in the context
                if n_c > 0:
                  byte    K_c            alphabet size (largest token + 1, at least 2)
                  K_c bytes             -4 log2 of each token's frequency relative to the
                                         most frequent one, 0..126; 127 = absent
    varint  W       number of 16-bit rANS words
    2W bytes        the rANS words, little-endian: every context's tokens, in context order
    the rest        the raw bits of every large value, little-endian bit order

Each value v is zigzagged to u >= 0 (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...) and split
into a token and raw bits, as in JPEG XL's hybrid integers: u < 16 is its own token; a
larger u with n significant bits is token 11 + n followed by its n - 1 low bits, sent
as they are.  A context's table is the frequency of its tokens rounded to quarter
steps of log2 (under 0.002 bits per token), so it costs a few dozen bytes; both sides
turn it into the same 12-bit frequencies for the rANS coder (:mod:`._rans`).
"""

import zlib

import numpy as np

from .errors import RecordError

__all__ = ["pack_streams", "unpack_streams", "armour", "dearmour", "MAX_MAGNITUDE"]

MAX_MAGNITUDE = 2 ** 46          # |v| below this
_ABSENT = 127
_MAX_TOKENS = 16 + 48


def _kernels():
    # Compiled on first use (and cached on disk): reading a paper record never loads numba.
    from . import _rans
    return _rans


# --------------------------------------------------------------------------- varints

def _varints(values):
    out = bytearray()
    for v in values:
        v = int(v)
        while v >= 0x80:
            out.append((v & 0x7F) | 0x80)
            v >>= 7
        out.append(v)
    return bytes(out)


class _Reader:
    def __init__(self, data, source):
        self.data = data
        self.pos = 0
        self.source = source

    def varint(self, limit):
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

    def take(self, count):
        if self.pos + count > len(self.data):
            raise RecordError("payload ends inside its side information", None, self.source)
        chunk = self.data[self.pos:self.pos + count]
        self.pos += count
        return chunk


# --------------------------------------------------------------------------- tables

def _table_codes(histogram):
    """Quantised table bytes of each context's token histogram (rows of zeros: None)."""
    codes = []
    for counts in histogram:
        if not counts.any():
            codes.append(None)
            continue
        size = max(2, int(np.flatnonzero(counts)[-1]) + 1)     # a table has two entries at least
        counts = counts[:size]
        present = counts > 0
        code = np.full(size, _ABSENT, np.uint8)
        code[present] = np.clip(np.rint(-4 * np.log2(counts[present] / counts.max())), 0, _ABSENT - 1)
        codes.append(code)
    return codes


def _tables(codes, n_contexts):
    """(freq, cum, search order) arrays, one row per context, for the rANS kernels."""
    rans = _kernels()
    code = np.full((n_contexts, _MAX_TOKENS), _ABSENT, np.uint8)
    for c, row in enumerate(codes):
        if row is not None:
            code[c, :row.size] = row
    present = code != _ABSENT
    weight = np.where(present, np.exp2(-code.astype(np.float64) / 4), 0.0)
    total = np.maximum(weight.sum(axis=1, keepdims=True), 1e-300)
    freq = np.where(present, np.maximum(1, np.floor(weight / total * rans.PROB_SCALE)), 0).astype(np.int64)
    used = present.any(axis=1)
    top = np.argmax(freq, axis=1)
    freq[np.arange(n_contexts), top] += np.where(used, rans.PROB_SCALE - freq.sum(axis=1), 0)
    order = np.argsort(-freq, axis=1, kind="stable")
    order = np.where(np.take_along_axis(freq, order, axis=1) > 0, order, -1)
    return freq, np.cumsum(freq, axis=1) - freq, order


def pack_streams(streams):
    """Bytes of a list of signed int64 arrays, one per context (see the module doc)."""
    rans = _kernels()
    counts = np.array([len(v) for v in streams], np.int64)
    values = np.concatenate([np.zeros(0, np.int64)] + [np.asarray(v, np.int64) for v in streams])
    tokens, bits, raw, histogram, largest = rans.tokenize_streams(values, counts, _MAX_TOKENS)
    if largest >= 2 * MAX_MAGNITUDE:
        raise ValueError(f"a value of magnitude {largest // 2} is too large to code")
    codes = _table_codes(histogram)
    side = bytearray()
    for count, code in zip(counts.tolist(), codes):
        side += _varints([count])
        if code is not None:
            side += bytes([code.size]) + code.tobytes()
    freq, cum, _ = _tables(codes, len(streams))
    if tokens.size:
        words = rans.rans_encode(tokens, np.repeat(np.arange(counts.size), counts), freq, cum)
        raw_bytes = rans.pack_bits(raw, bits).tobytes()
    else:
        words, raw_bytes = np.zeros(0, np.uint16), b""
    side_bytes = zlib.compress(bytes(side), 9, wbits=-15)
    return (_varints([len(side_bytes)]) + side_bytes + _varints([words.size]) + words.astype("<u2").tobytes()
            + raw_bytes)


def unpack_streams(data, n_contexts, max_values, source="record"):
    """The context streams of :func:`pack_streams` bytes; RecordError on any damage.

    ``max_values`` bounds every declared count, so a forged payload cannot make the
    decoder allocate more than the grid it describes.
    """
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
    raw_bytes = np.frombuffer(data[reader.pos:], np.uint8)
    side_reader = _Reader(side_bytes, source)
    counts = np.zeros(n_contexts, np.int64)
    codes = []
    for c in range(n_contexts):
        counts[c] = side_reader.varint(max_values)
        if counts[c] == 0:
            codes.append(None)
            continue
        size = side_reader.take(1)[0]
        code = np.frombuffer(side_reader.take(size), np.uint8)
        if size < 2 or size > _MAX_TOKENS or np.all(code == _ABSENT) or np.any(code > _ABSENT):
            raise RecordError("a token table in the payload is malformed", None, source)
        codes.append(code)
    if side_reader.pos != len(side_bytes):
        raise RecordError("the payload's side information has trailing bytes", None, source)
    if counts.sum() > max_values:
        raise RecordError(f"payload declares {counts.sum()} values, more than the grid holds", None, source)
    freq, cum, order = _tables(codes, n_contexts)
    tokens = np.zeros(0, np.int64)
    if counts.sum():
        tokens, status = rans.rans_decode(words, counts, freq, cum, order)
        if status:
            raise RecordError("the payload's coded part is " + ("cut short" if status == 1 else "damaged"),
                              None, source)
    elif words.size:
        raise RecordError("the payload has coded words but no values", None, source)
    values, status = rans.decode_values(tokens, raw_bytes)
    if status:
        raise RecordError("the payload's raw bits are " + ("cut short" if status == 1 else "too long"), None,
                          source)
    return np.split(values, np.cumsum(counts)[:-1])


# --------------------------------------------------------------------------- armour

#: RFC 1924's base-85 alphabet, the one ``base64.b85encode`` uses: no quote, backslash,
#: comma or slash, so a record sits in JSON, CSV or a shell word as it is.
ALPHABET = b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz!#$%&()*+-;<=>?@^_`{|}~"
_DIGIT = np.full(256, -1, np.int64)
_DIGIT[np.frombuffer(ALPHABET, np.uint8)] = np.arange(85)
_POWERS = 85 ** np.arange(4, -1, -1, dtype=np.int64)


def armour(data):
    """Base-85 text of ``data``; the same characters as ``base64.b85encode(data)``,
    built in one vectorised pass (the standard library's is pure Python)."""
    pad = -len(data) % 4
    words = np.frombuffer(bytes(data) + b"\0" * pad, ">u4").astype(np.int64)
    digits = (words[:, None] // _POWERS) % 85
    text = np.frombuffer(ALPHABET, np.uint8)[digits].tobytes()
    return text[:len(text) - pad].decode("ascii")


def dearmour(text, source="record"):
    """Bytes of :func:`armour` text; RecordError for a character outside the alphabet."""
    raw = np.frombuffer(text.encode("ascii", "replace"), np.uint8)
    if raw.size % 5 == 1:
        raise RecordError(f"payload length {raw.size} is not a base-85 length", None, source)
    digits = _DIGIT[raw]
    if np.any(digits < 0):
        bad = int(np.argmax(digits < 0))
        raise RecordError(f"payload character {bad + 1} ({chr(raw[bad])!r}) is not base-85", None, source)
    pad = -raw.size % 5
    digits = np.concatenate([digits, np.full(pad, 84, np.int64)]).reshape(-1, 5)
    words = digits @ _POWERS
    if np.any(words > 0xFFFFFFFF):
        raise RecordError("payload has a base-85 group above 2**32", None, source)
    data = words.astype(">u4").tobytes()
    return data[:len(data) - pad]
