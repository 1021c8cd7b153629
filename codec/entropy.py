"""Entropy coding of integer streams, and the printable armour of the compact profile.

A compact payload is a set of *context streams*: each context is a sequence of signed
integers that share one probability model (residuals whose neighbours look alike, the
gaps between invalid samples, ...).  :func:`pack_streams` writes them as::

    varint  side-info length S
    S bytes side info, raw-deflated:  for each context c = 0 .. C-1:
                varint  n_c              number of values in the context
                if n_c > 0:
                  byte    K_c            alphabet size (largest token + 1)
                  K_c bytes             -4 log2 of each token's frequency relative to the
                                         most frequent one, 0..126; 127 = absent
    4k bytes  ANS words (little-endian uint32, constriction's stack coder): every
              context's tokens in context order, then all raw bits

Each value v is zigzagged to u >= 0 (0, -1, 1, -2, ... -> 0, 1, 2, 3, ...) and split
into a token and raw bits, as in JPEG XL's hybrid integers: u < 16 is its own token;
a larger u with n significant bits is token 11 + n followed by its n - 1 low bits,
sent with a uniform model.  A context's token model is its own frequency table,
rounded to quarter steps of log2 (that costs under 0.002 bits per token) so a table
is a few dozen bytes.

The stack coder is `constriction <https://bamler-lab.github.io/constriction/>`_
(Rust, vectorised over numpy arrays): a per-symbol Python loop would be a hundred
times slower than the 10 ms a frame has.
"""

import zlib

import numpy as np

from .errors import RecordError

__all__ = ["pack_streams", "unpack_streams", "armour", "dearmour", "zigzag", "unzigzag",
           "MAX_MAGNITUDE"]

_DIRECT_TOKENS = 16
MAX_MAGNITUDE = 2 ** 46          # |v| below this; raw bits are sent in pieces of 16
_RAW_PIECE_BITS = 16
_ABSENT = 127
_MAX_TOKENS = _DIRECT_TOKENS + 48


def _constriction():
    # Imported here so that reading a paper-profile record never loads it.
    import constriction
    return constriction


def zigzag(values):
    """0, -1, 1, -2, 2, ... -> 0, 1, 2, 3, 4, ...; bit operations, no branches."""
    values = np.asarray(values, dtype=np.int64)
    return (values << 1) ^ (values >> 63)


def unzigzag(u):
    u = np.asarray(u, dtype=np.int64)
    return (u >> 1) ^ -(u & 1)


def _bit_length(u):
    # frexp is exact for integers below 2**53: u = m * 2**e with 0.5 <= m < 1.
    return np.frexp(u.astype(np.float64))[1].astype(np.int64)


def _tokens(u):
    """Token of each u >= 0 and the number of raw bits that follow it."""
    n = _bit_length(u)
    big = u >= _DIRECT_TOKENS
    tokens = np.where(big, 11 + n, u)
    raw_bits = np.where(big, n - 1, 0)
    return tokens, raw_bits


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

def _table(tokens):
    """Quantised table bytes and the model probabilities they stand for."""
    counts = np.bincount(tokens, minlength=2)      # constriction needs two symbols at least
    present = counts > 0
    code = np.full(counts.size, _ABSENT, np.uint8)
    code[present] = np.clip(np.rint(-4 * np.log2(counts[present] / counts.max())), 0, _ABSENT - 1)
    return code


def _probabilities(code):
    return np.where(code == _ABSENT, 0.0, np.exp2(-code.astype(np.float64) / 4))


def pack_streams(streams):
    """Bytes of a list of signed int64 arrays, one per context (see the module doc)."""
    constriction = _constriction()
    side = []
    chunks = []            # (tokens, probabilities), in decoding order
    big_u = []
    big_bits = []
    for values in streams:
        u = zigzag(values)
        if u.size and int(u.max()) >= 2 * MAX_MAGNITUDE:
            raise ValueError(f"a value of magnitude {int(np.abs(values).max())} is too large to code")
        side.append(_varints([u.size]))
        if u.size == 0:
            continue
        tokens, raw_bits = _tokens(u)
        code = _table(tokens)
        side.append(bytes([code.size]) + code.tobytes())
        chunks.append((tokens.astype(np.int32), _probabilities(code)))
        big = raw_bits > 0
        big_u.append(u[big] - (np.int64(1) << raw_bits[big]))     # drop the implicit leading 1
        big_bits.append(raw_bits[big])
    coder = constriction.stream.stack.AnsCoder()
    # The stack coder is last-in first-out: push in reverse decoding order.
    if big_u and sum(b.size for b in big_bits):
        rest, bits = np.concatenate(big_u), np.concatenate(big_bits)
        raw_values, raw_sizes = [], []
        while bits.size:          # rounds of 16-bit pieces, low bits first
            piece = np.minimum(bits, _RAW_PIECE_BITS)
            raw_values.append((rest & ((np.int64(1) << piece) - 1)).astype(np.int32))
            raw_sizes.append((np.int64(1) << piece).astype(np.int32))
            rest, bits = rest >> piece, bits - piece
            keep = bits > 0
            rest, bits = rest[keep], bits[keep]
        coder.encode_reverse(np.concatenate(raw_values), constriction.stream.model.Uniform(),
                             np.concatenate(raw_sizes))
    for tokens, probabilities in reversed(chunks):
        coder.encode_reverse(tokens, constriction.stream.model.Categorical(probabilities, perfect=False))
    side_bytes = zlib.compress(b"".join(side), 9, wbits=-15)
    words = coder.get_compressed().astype("<u4").tobytes()
    return _varints([len(side_bytes)]) + side_bytes + words


def unpack_streams(data, n_contexts, max_values, source="record"):
    """The context streams of :func:`pack_streams` bytes; RecordError on any damage.

    ``max_values`` bounds every declared count, so a forged header cannot make the
    decoder allocate more than the grid it describes.
    """
    constriction = _constriction()
    reader = _Reader(data, source)
    side_length = reader.varint(len(data))
    try:
        side = zlib.decompressobj(wbits=-15)
        side_bytes = side.decompress(reader.take(side_length), 80 * n_contexts + 16)
        if side.unconsumed_tail or not side.eof:
            raise RecordError("the payload's side information is too long or cut short", None, source)
    except zlib.error as error:
        raise RecordError(f"the payload's side information is damaged ({error})", None, source) from None
    words_bytes = data[reader.pos:]
    if len(words_bytes) % 4:
        raise RecordError("the payload's coded part is not whole 32-bit words", None, source)
    side_reader = _Reader(side_bytes, source)
    layout = []
    for _ in range(n_contexts):
        count = side_reader.varint(max_values)
        if count == 0:
            layout.append((0, None))
            continue
        size = side_reader.take(1)[0]
        code = np.frombuffer(side_reader.take(size), np.uint8)
        if size < 2 or size > _MAX_TOKENS or np.all(code == _ABSENT) or np.any(code > _ABSENT):
            raise RecordError("a token table in the payload is malformed", None, source)
        layout.append((count, _probabilities(code)))
    if side_reader.pos != len(side_bytes):
        raise RecordError("the payload's side information has trailing bytes", None, source)
    total = sum(count for count, _ in layout)
    if total > max_values:
        raise RecordError(f"payload declares {total} values, more than the grid holds", None, source)
    words = np.frombuffer(words_bytes, "<u4").astype(np.uint32)
    try:
        # No words is legitimate: values whose model leaves no choice cost no bits.
        coder = constriction.stream.stack.AnsCoder(words) if words.size else constriction.stream.stack.AnsCoder()
        token_streams = []
        for count, probabilities in layout:
            if count == 0:
                token_streams.append(np.zeros(0, np.int64))
                continue
            model = constriction.stream.model.Categorical(probabilities, perfect=False)
            token_streams.append(coder.decode(model, count))
        tokens = np.concatenate(token_streams).astype(np.int64) if token_streams else np.zeros(0, np.int64)
        if np.any(tokens >= _MAX_TOKENS):
            raise RecordError("the payload decodes to an impossible token", None, source)
        big = tokens >= _DIRECT_TOKENS
        u = tokens
        if np.any(big):
            bits = tokens[big] - 12                    # raw bits after the implicit leading 1
            remaining = bits.copy()
            value = np.zeros(bits.size, np.int64)
            shift = np.zeros(bits.size, np.int64)
            pieces = []
            while remaining.size:
                piece = np.minimum(remaining, _RAW_PIECE_BITS)
                pieces.append(piece)
                remaining = remaining - piece
                remaining = remaining[remaining > 0]
            sizes = np.concatenate(pieces)
            raw = coder.decode(constriction.stream.model.Uniform(), (np.int64(1) << sizes).astype(np.int32))
            start = 0
            active = np.arange(bits.size)
            for piece in pieces:
                chunk = raw[start:start + piece.size].astype(np.int64)
                start += piece.size
                value[active] |= chunk << shift[active]
                shift[active] += piece
                active = active[shift[active] < bits[active]]
            u[big] = value + (np.int64(1) << bits)
        if not coder.is_empty():
            raise RecordError("the payload has coded data left over after the last value", None, source)
    except RecordError:
        raise
    except Exception as error:   # constriction raises its own errors on exhausted input
        raise RecordError(f"the payload's coded part is damaged ({error})", None, source) from None
    values = unzigzag(u)
    out = []
    start = 0
    for stream in token_streams:
        out.append(values[start:start + stream.size])
        start += stream.size
    return out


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
