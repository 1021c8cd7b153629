"""Compiled kernels of the compact profile's entropy coder (see :mod:`.entropy`).

* ``tokenize_streams`` / ``decode_values``: JPEG XL-style hybrid integers.  u < 16 is its
  own token; a larger u with n significant bits is token 11 + n and its n - 1 low bits.
* ``rans_encode`` / ``rans_decode``: a static range-ANS coder (Duda's rANS, in the
  byte-free 32-bit-state, 16-bit-word form of Giesen's ``rans64``/``ransword``):
  state x in [2**16, 2**32), symbol frequencies out of 2**PROB_BITS, one table per
  context.  The encoder runs backwards over the symbols and the decoder forwards.
* ``pack_bits``: the raw low bits, little-endian, as they are (``decode_values``
  reads them back).
"""

import numpy as np
from numba import njit

PROB_BITS = 12
PROB_SCALE = 1 << PROB_BITS
DIRECT_TOKENS = 16
_LOW = 1 << 16                  # lower bound of the coder state


@njit(cache=True)
def tokenize_streams(values, counts, n_tokens):
    """Tokens, raw bit counts and raw values of the signed ``values`` (context
    streams one after another, ``counts`` long), with each context's token
    histogram (``n_tokens`` wide) and the largest magnitude seen."""
    tokens = np.empty(values.size, np.int64)
    bits = np.zeros(values.size, np.int64)
    raw = np.zeros(values.size, np.int64)
    histogram = np.zeros((counts.size, n_tokens), np.int64)
    largest = 0
    i = 0
    for c in range(counts.size):
        for _ in range(counts[c]):
            v = values[i]
            u = (v << 1) ^ (v >> 63)                    # zigzag
            if u > largest:
                largest = u
            if u < DIRECT_TOKENS:
                t = u
            else:
                n = 0
                w = u
                while w > 0:
                    w >>= 1
                    n += 1
                t = 11 + n
                bits[i] = n - 1
                raw[i] = u - (np.int64(1) << (n - 1))
            tokens[i] = t
            if t < n_tokens:
                histogram[c, t] += 1
            i += 1
    return tokens, bits, raw, histogram, largest


@njit(cache=True)
def rans_encode(tokens, contexts, freq, cum):
    """16-bit words of ``tokens``, token i coded with context ``contexts[i]``'s table.

    Plain int64 arithmetic: the state stays below 2**32, so every product fits, and a
    symbol emits at most one word (its frequency is at least 1 of 2**12)."""
    words = np.empty(tokens.size + 2, np.uint16)
    n_words = 0
    x = _LOW
    x_max_unit = (_LOW >> PROB_BITS) << 16
    for i in range(tokens.size - 1, -1, -1):
        c = contexts[i]
        s = tokens[i]
        f = freq[c, s]
        if x >= x_max_unit * f:            # keep the new state below 2**32
            words[n_words] = x & 0xFFFF
            n_words += 1
            x >>= 16
        q = x // f
        x = (q << PROB_BITS) + (x - q * f) + cum[c, s]
    words[n_words] = x & 0xFFFF
    words[n_words + 1] = x >> 16
    n_words += 2
    return words[:n_words][::-1].copy()


@njit(cache=True)
def rans_decode(words, counts, freq, cum, order):
    """Tokens of ``counts[c]`` symbols per context c, in context order.  ``order[c]``
    lists context c's symbols by falling frequency (the search's order).

    Returns (tokens, status): status 0 = every word used; 1 = the words ran out;
    2 = words left over or the final state is wrong (a damaged payload)."""
    total = 0
    for c in range(counts.size):
        total += counts[c]
    tokens = np.empty(total, np.int64)
    if words.size < 2:
        return tokens, 1
    x = (np.int64(words[0]) << 16) | np.int64(words[1])
    pos = 2
    mask = PROB_SCALE - 1
    width = order.shape[1]
    out = 0
    for c in range(counts.size):
        for _ in range(counts[c]):
            slot = x & mask
            k = 0
            s = order[c, 0]
            while not (cum[c, s] <= slot < cum[c, s] + freq[c, s]):
                k += 1
                if k >= width or order[c, k] < 0:
                    return tokens, 2
                s = order[c, k]
            tokens[out] = s
            out += 1
            x = freq[c, s] * (x >> PROB_BITS) + slot - cum[c, s]
            while x < _LOW:
                if pos >= words.size:
                    return tokens, 1
                x = (x << 16) | np.int64(words[pos])
                pos += 1
    if pos != words.size or x != _LOW:
        return tokens, 2
    return tokens, 0


@njit(cache=True)
def decode_values(tokens, data):
    """Signed values of decoded tokens, reading their raw bits from ``data``; and a
    status: 1 when ``data`` is too short, 2 when it has bytes (or bits) left over."""
    values = np.empty(tokens.size, np.int64)
    acc = np.uint64(0)
    filled = 0
    pos = 0
    for i in range(tokens.size):
        t = tokens[i]
        if t < DIRECT_TOKENS:
            u = np.int64(t)
        else:
            k = t - 12
            v = np.uint64(0)
            shift = 0
            while k > 0:
                take = min(k, 32)
                while filled < take:
                    if pos >= data.size:
                        return values, 1
                    acc |= np.uint64(data[pos]) << np.uint64(filled)
                    pos += 1
                    filled += 8
                v |= (acc & np.uint64((1 << take) - 1)) << np.uint64(shift)
                acc >>= np.uint64(take)
                filled -= take
                shift += take
                k -= take
            u = (np.int64(1) << (t - 12)) + np.int64(v)
        values[i] = (u >> 1) ^ -(u & 1)             # unzigzag
    if pos != data.size or acc != np.uint64(0):
        return values, 2
    return values, 0


@njit(cache=True)
def pack_bits(values, bits):
    total = 0
    for i in range(bits.size):
        total += bits[i]
    out = np.zeros((total + 7) // 8, np.uint8)
    acc = np.uint64(0)
    filled = 0
    pos = 0
    for i in range(values.size):
        k = bits[i]
        v = np.uint64(values[i])
        while k > 0:
            take = min(k, 32)
            acc |= (v & np.uint64((1 << take) - 1)) << np.uint64(filled)
            filled += take
            v >>= np.uint64(take)
            k -= take
            while filled >= 8:
                out[pos] = np.uint8(acc & np.uint64(0xFF))
                pos += 1
                acc >>= np.uint64(8)
                filled -= 8
    if filled > 0:
        out[pos] = np.uint8(acc & np.uint64(0xFF))
    return out
