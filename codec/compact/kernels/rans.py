"""Compiled kernels of the compact profile's entropy coder (see :mod:`.entropy`).

* ``split_value`` / ``join_value``: JPEG XL-style hybrid integers.  A signed v is
  zigzagged to u >= 0; u < 16 is its own token; a larger u with k + 1 significant bits
  is token 12 + k and its k low bits, sent raw.  The walk (:mod:`.walk`) uses the
  same two helpers, so every section of a payload tokenises alike.
* ``rans_encode`` / ``rans_decode``: a static range-ANS coder (Duda's rANS, in the
  byte-free 32-bit-state, 16-bit-word form of Giesen's ``rans64``/``ransword``):
  states x in [2**16, 2**32), symbol frequencies out of 2**PROB_BITS, one table per
  context, two states interleaved (even tokens on one, odd on the other).  The
  encoder runs backwards over the symbols and divides by multiplying
  (``reciprocals``, ``quotient``); the decoder runs forwards and finds a slot's
  symbol in a ``slot_table``.
* ``pack_bits`` / ``read_bits``: the raw low bits, little-endian, as they are.
* ``write_tables`` / ``read_tables``: a section's side information (per-context
  counts and table codes, layout in :mod:`.entropy`).

Work arrays are the caller's (``compact.levels.work_array``): touching freshly allocated memory
costs as much, on this kind of machine, as coding into it.
"""

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

PROB_BITS = 12
PROB_SCALE = 1 << PROB_BITS
DIRECT_TOKENS = 16
MAX_TOKENS = DIRECT_TOKENS + 48
LOW = 1 << 16                   # lower bound of the coder state
_X_MAX_UNIT = (LOW >> PROB_BITS) << 16


@intrinsic
def bit_length(typingctx, value):
    """Number of significant bits of a non-negative int64 (0 for 0): one ``lzcnt``
    instead of a loop or a table."""
    def codegen(context, builder, signature, args):
        zeros = builder.ctlz(args[0], ir.Constant(ir.IntType(1), 0))
        return builder.sub(ir.Constant(ir.IntType(64), 64), zeros)
    return types.int64(types.int64), codegen


@njit(cache=True, inline="always")
def split_value(v):
    """(token, number of raw bits, raw bits) of a signed value."""
    u = (v << 1) ^ (v >> 63)                        # zigzag
    if u < DIRECT_TOKENS:
        return u, 0, 0
    k = bit_length(u) - 1
    return 12 + k, k, u - (np.int64(1) << k)


@njit(cache=True, inline="always")
def join_value(token, raw):
    """The signed value of a token and its raw bits."""
    if token < DIRECT_TOKENS:
        u = np.int64(token)
    else:
        u = (np.int64(1) << (token - 12)) + raw
    return (u >> 1) ^ -(u & 1)                      # unzigzag


@njit(cache=True, nogil=True)
def tokenize(values, contexts, n_contexts, symbols, raw, nbits):
    """Fill ``symbols`` (context * MAX_TOKENS + token), ``raw`` and ``nbits`` for
    ``values`` (context ``contexts[i]``); return each context's token histogram and
    the largest zigzagged magnitude."""
    histogram = np.zeros((n_contexts, MAX_TOKENS), np.int64)
    largest = 0
    for i in range(values.size):
        v = values[i]
        u = (v << 1) ^ (v >> 63)
        if u > largest:
            largest = u
        t, k, bits = split_value(v)
        symbols[i] = contexts[i] * MAX_TOKENS + min(t, MAX_TOKENS - 1)
        nbits[i] = k
        raw[i] = bits
        if t < MAX_TOKENS:
            histogram[contexts[i], t] += 1
    return histogram, largest


@njit(cache=True, nogil=True)
def reciprocals(freq):
    """(multiplier, shift) per entry of a flattened frequency table, so that
    :func:`quotient` divides any state below 2**32 by the entry's frequency exactly
    (Granlund and Montgomery, "Division by invariant integers using multiplication",
    1994, section 4: an N + 1-bit multiplier for N = 32-bit dividends, the top bit
    implicit).  Frequency 1 has no such multiplier; :func:`quotient` passes x through."""
    multiplier = np.zeros(freq.size, np.uint64)
    shift = np.zeros(freq.size, np.uint64)
    for e in range(freq.size):
        f = np.int64(freq[e])
        if f > 1:
            log = bit_length(f - 1)                     # ceil(log2 f)
            multiplier[e] = np.uint64((((np.int64(1) << log) - f) << 32) // f + 1)
            shift[e] = np.uint64(log - 1)
    return multiplier, shift


@njit(cache=True, inline="always")
def quotient(x, f, multiplier, shift):
    """x // f for x < 2**32, with the entry's :func:`reciprocals`: a multiply and
    shifts instead of a division, which halved the coder's time here."""
    if f == np.uint64(1):
        return x
    t = (multiplier * x) >> np.uint64(32)
    return (t + ((x - t) >> np.uint64(1))) >> shift


@njit(cache=True, nogil=True)
def rans_encode(symbols, n, freq, cum, words):
    """Code ``symbols[:n]`` (context * MAX_TOKENS + token: an index into the
    flattened ``freq`` and ``cum`` tables) into ``words``, last word first; returns
    the number of words (read them reversed).

    Two interleaved states, as in Giesen's ``rans_byte`` example: symbol i goes to
    state i % 2, so the two dependency chains overlap.  Unsigned arithmetic: a
    state stays below 2**32, so every product fits, and a symbol emits at most one
    word (its frequency is at least 1 of 2**12).  The loop body is written out for
    each state: a helper taking the arrays costs numba reference counting on every
    call, which tripled the time."""
    n_words = 0
    x0 = x1 = np.uint64(LOW)
    x_max_unit = np.uint64(_X_MAX_UNIT)
    frequency, start_of = freq.ravel(), cum.ravel()
    multiplier, shift = reciprocals(frequency)
    for i in range(n - 1, -1, -1):
        entry = np.uint64(symbols[i])
        f = np.uint64(frequency[entry])
        start = np.uint64(start_of[entry])
        if i & 1:
            if x1 >= x_max_unit * f:                # keep the new state below 2**32
                words[n_words] = x1 & np.uint64(0xFFFF)
                n_words += 1
                x1 >>= np.uint64(16)
            q = quotient(x1, f, multiplier[entry], shift[entry])
            x1 = (q << np.uint64(PROB_BITS)) + (x1 - q * f) + start
        else:
            if x0 >= x_max_unit * f:
                words[n_words] = x0 & np.uint64(0xFFFF)
                n_words += 1
                x0 >>= np.uint64(16)
            q = quotient(x0, f, multiplier[entry], shift[entry])
            x0 = (q << np.uint64(PROB_BITS)) + (x0 - q * f) + start
    for x in (x1, x0):                              # read back as x0 then x1
        words[n_words] = x & np.uint64(0xFFFF)
        words[n_words + 1] = x >> np.uint64(16)
        n_words += 2
    return n_words


@njit(cache=True, inline="always")
def start_states(words):
    """(state of even tokens, state of odd tokens, next word) at the start of decoding."""
    if words.size < 4:
        return np.int64(LOW), np.int64(LOW), words.size
    return ((np.int64(words[0]) << 16) | np.int64(words[1]), (np.int64(words[2]) << 16) | np.int64(words[3]), 4)


@njit(cache=True, nogil=True)
def slot_table(freq, cum):
    """The symbol of every slot 0 .. 2**PROB_BITS - 1 of every context (0 where a
    context has no table: the decoder never reads a context with no values)."""
    n_contexts, width = freq.shape
    symbol = np.zeros((n_contexts, PROB_SCALE), np.uint8)
    for c in range(n_contexts):
        for s in range(width):
            for slot in range(cum[c, s], cum[c, s] + freq[c, s]):
                symbol[c, slot] = s
    return symbol


@njit(cache=True, nogil=True)
def rans_decode(words, contexts, freq, cum, symbol):
    """Tokens of symbols coded with ``contexts[i]``'s table, i = 0, 1, ...

    Returns (tokens, status): status 0 = every word used; 1 = the words ran out;
    2 = words left over or a final state is wrong (a damaged payload)."""
    tokens = np.empty(contexts.size, np.uint8)
    x, x_next, pos = start_states(words)
    mask = PROB_SCALE - 1
    for i in range(contexts.size):
        c = contexts[i]
        slot = x & mask
        s = symbol[c, slot]
        tokens[i] = s
        x = freq[c, s] * (x >> PROB_BITS) + slot - cum[c, s]
        if x < LOW:
            if pos >= words.size:
                return tokens, 1
            x = (x << 16) | np.int64(words[pos])
            pos += 1
        x, x_next = x_next, x                       # the other state codes the next token
    if pos != words.size or x != LOW or x_next != LOW:
        return tokens, 2
    return tokens, 0


@njit(cache=True, inline="always")
def read_bits(data, pos, acc, filled, k):
    """(value of the next k raw bits, pos, acc, filled, ok) of the bit reader over
    ``data``; ok is False when ``data`` ends first."""
    v = np.uint64(0)
    shift = 0
    while k > 0:
        take = min(k, 32)
        while filled < take:
            if pos >= data.size:
                return np.int64(0), pos, acc, filled, False
            acc |= np.uint64(data[pos]) << np.uint64(filled)
            pos += 1
            filled += 8
        v |= (acc & np.uint64((1 << take) - 1)) << np.uint64(shift)
        acc >>= np.uint64(take)
        filled -= take
        shift += take
        k -= take
    return np.int64(v), pos, acc, filled, True


@njit(cache=True, nogil=True)
def decode_values(tokens, data):
    """Signed values of decoded tokens, reading their raw bits from ``data``; and a
    status: 1 when ``data`` is too short, 2 when it has bytes (or bits) left over."""
    values = np.empty(tokens.size, np.int64)
    acc = np.uint64(0)
    filled = 0
    pos = 0
    for i in range(tokens.size):
        t = tokens[i]
        bits = np.int64(0)
        if t >= DIRECT_TOKENS:
            bits, pos, acc, filled, ok = read_bits(data, pos, acc, filled, t - 12)
            if not ok:
                return values, 1
        values[i] = join_value(t, bits)
    if pos != data.size or acc != np.uint64(0):
        return values, 2
    return values, 0


@njit(cache=True, nogil=True)
def pack_bits(raw, nbits, n):
    """The low ``nbits[i]`` bits of ``raw[i]``, i < n, little-endian bit order."""
    total = 0
    for i in range(n):
        total += nbits[i]
    out = np.zeros((total + 7) // 8, np.uint8)
    acc = np.uint64(0)
    filled = 0
    pos = 0
    for i in range(n):
        k = np.int64(nbits[i])
        if k == 0:
            continue
        v = np.uint64(raw[i])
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


#: Statuses of :func:`read_tables`, for the caller's error messages.
TABLE_FAULTS = {1: "the payload ends inside its side information",
                2: "a varint in the payload's side information is too long",
                3: "the payload declares a context with more values than the grid holds",
                4: "a token table in the payload is malformed",
                5: "the payload's side information has trailing bytes"}


@njit(cache=True, nogil=True)
def _read_varint(side, pos):
    """(value, position after it, status) of the varint at ``pos``."""
    value = 0
    shift = 0
    while True:
        if pos >= side.size:
            return value, pos, 1
        byte = np.int64(side[pos])
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, pos, 0
        if shift > 49:                  # 8 bytes, 56 bits: far above any count
            return value, pos, 2


@njit(cache=True, nogil=True)
def read_tables(side, n_contexts, max_values, absent, total_only=False):
    """(per-context value counts, (n_contexts, MAX_TOKENS) table codes, status) of a
    section's inflated side information (layout in :mod:`.entropy`); status 0 or a
    key of TABLE_FAULTS.  With ``total_only`` (a walk-order section of format 3) the
    side information has the total count first and a context's size 0 when it is
    empty, and the counts returned are that total (in the first context) and zeros.
    One compiled pass: the per-context loop in Python cost about as much as decoding
    a small frame's residuals."""
    counts = np.zeros(n_contexts, np.int64)
    code = np.full((n_contexts, MAX_TOKENS), absent, np.uint8)
    pos = 0
    if total_only:
        value, pos, status = _read_varint(side, pos)
        if status:
            return counts, code, status
        if value > max_values:
            return counts, code, 3
        if n_contexts:
            counts[0] = value
    for c in range(n_contexts):
        if not total_only:
            value, pos, status = _read_varint(side, pos)
            if status:
                return counts, code, status
            if value > max_values:
                return counts, code, 3
            counts[c] = value
            if value == 0:
                continue
        if pos >= side.size:
            return counts, code, 1
        size = np.int64(side[pos])
        pos += 1
        if total_only and size == 0:
            continue
        if size < 2 or size > MAX_TOKENS:
            return counts, code, 4
        if pos + size > side.size:
            return counts, code, 1
        present = False
        for k in range(size):
            entry = side[pos + k]
            if entry > absent:
                return counts, code, 4
            present |= entry != absent
            code[c, k] = entry
        if not present:
            return counts, code, 4
        pos += size
    if pos != side.size:
        return counts, code, 5
    return counts, code, 0


@njit(cache=True, nogil=True)
def _write_varint(out, pos, value):
    while value >= 0x80:
        out[pos] = np.uint8((value & 0x7F) | 0x80)
        pos += 1
        value >>= 7
    out[pos] = np.uint8(value)
    return pos + 1


@njit(cache=True, nogil=True)
def write_tables(histogram, absent, total_only=False):
    """(table codes, side information) of each context's token histogram: the
    side information :func:`read_tables` reads (each context's count as a varint,
    then, for a context with values, its alphabet size and codes; with
    ``total_only`` the total count once, then each context's size, 0 if empty, and
    codes); a code is -4 log2 of the token's frequency relative to the context's
    most frequent one, rounded, 0 .. absent - 1, and ``absent`` for a token that
    does not occur."""
    n_contexts, width = histogram.shape
    code = np.full((n_contexts, width), absent, np.uint8)
    out = np.empty(10 + n_contexts * (10 + 1 + width), np.uint8)
    pos = 0
    if total_only:
        pos = _write_varint(out, pos, histogram.sum())
    for c in range(n_contexts):
        count = top = 0
        last = -1
        for k in range(width):
            h = histogram[c, k]
            count += h
            if h > 0:
                top = max(top, h)
                last = k
        if not total_only:
            pos = _write_varint(out, pos, count)
        if last < 0:
            if total_only:
                out[pos] = 0
                pos += 1
            continue
        size = max(2, last + 1)                 # a table has two entries at least
        out[pos] = np.uint8(size)
        pos += 1
        for k in range(size):
            h = histogram[c, k]
            if h > 0:
                code[c, k] = np.uint8(min(max(np.rint(-4 * np.log2(h / top)), 0), absent - 1))
            out[pos] = code[c, k]
            pos += 1
    return code, out[:pos]
