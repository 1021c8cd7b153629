"""Compiled armours of the compact profile, base 85 and base 91 (see :mod:`.armour`).

The numpy version built five int64 digits per 4-byte group, which cost half a
millisecond a frame each way; these loops touch each byte once.
"""

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def encode85(data, alphabet):
    """Base-85 characters (uint8) of ``data``: 5 per 4-byte big-endian group, the
    last group zero-padded and cut to its length + 1 characters."""
    n = data.size
    groups = (n + 3) // 4
    out = np.empty(groups * 5, np.uint8)
    for g in range(groups):
        word = 0
        for k in range(4):
            i = 4 * g + k
            word = (word << 8) | (np.int64(data[i]) if i < n else 0)
        for k in range(4, -1, -1):
            out[5 * g + k] = alphabet[word % 85]
            word //= 85
    return out[:out.size - (-n % 4)]


@njit(cache=True, nogil=True)
def decode85(text, digit_of):
    """(bytes of base-85 ``text`` (uint8), status): 0 = fine; 1 = a character outside
    the alphabet, its index in ``bad``; 2 = a group above 2**32.  Returns
    (data, status, bad)."""
    n = text.size
    groups = (n + 4) // 5
    pad = -n % 5
    out = np.empty(groups * 4, np.uint8)
    for g in range(groups):
        word = 0
        for k in range(5):
            i = 5 * g + k
            d = 84
            if i < n:
                d = digit_of[text[i]]
                if d < 0:
                    return out[:0], 1, i
            word = word * 85 + d
        if word > 0xFFFFFFFF:
            return out[:0], 2, 5 * g
        for k in range(3, -1, -1):
            out[4 * g + k] = word & 0xFF
            word >>= 8
    return out[:out.size - pad], 0, 0


# Format 3's armour: 52-bit groups in 8 base-91 digits (91**8 > 2**52), 13 bytes in
# 16 characters, 23 % over the bytes where base 85 costs 25 %.  A 52-bit group is
# a whole number of nibbles, so two groups are exactly 13 bytes and a group is
# built with shifts, no wide arithmetic.
_GROUP_BITS = 52
_DIGITS = 8


@njit(cache=True, inline="always")
def _group_of(data, n, start, nibble):
    """The 52 bits of ``data`` (zero past ``n``) from byte ``start``, shifted by a
    nibble when ``nibble``."""
    word = np.int64(0)
    for k in range(7):
        i = start + k
        word = (word << 8) | (np.int64(data[i]) if i < n else 0)
    # 56 bits read; keep the top 52 (first group) or the low 52 (second).
    return (word >> 4) if not nibble else (word & ((np.int64(1) << 52) - 1))


@njit(cache=True, nogil=True)
def encode91(data, alphabet):
    """Base-91 characters (uint8) of ``data``: its bits, big-endian and zero-padded
    to whole 52-bit groups, 8 characters a group, most significant first."""
    n = data.size
    groups = (8 * n + _GROUP_BITS - 1) // _GROUP_BITS
    out = np.empty(groups * _DIGITS, np.uint8)
    for g in range(groups):
        # Group 2p starts at byte 13p; group 2p + 1 at byte 13p + 6, a nibble in.
        word = _group_of(data, n, 13 * (g // 2) + 6 * (g % 2), g % 2 == 1)
        for k in range(_DIGITS - 1, -1, -1):
            out[_DIGITS * g + k] = alphabet[word % 91]
            word //= 91
    return out


@njit(cache=True, nogil=True)
def decode91(text, digit_of, n):
    """(``n`` bytes of :func:`encode91` text, status, index): 0 = fine; 1 = a
    character outside the alphabet (its index); 2 = a group of 2**52 or more (its
    first character); 3 = padding bits that are not zero (the text is not the
    canonical spelling of any ``n`` bytes).  The caller checks the length."""
    groups = text.size // _DIGITS
    out = np.zeros(13 * ((groups + 1) // 2), np.uint8)
    for g in range(groups):
        word = np.int64(0)
        for k in range(_DIGITS):
            i = _DIGITS * g + k
            d = digit_of[text[i]]
            if d < 0:
                return out[:0], 1, i
            word = word * 91 + d
        if word >> _GROUP_BITS:
            return out[:0], 2, _DIGITS * g
        start = 13 * (g // 2)
        if g % 2 == 0:                       # bytes start .. start + 5, and the high nibble of start + 6
            for k in range(6):
                out[start + k] = (word >> (44 - 8 * k)) & 0xFF
            out[start + 6] = (word & 0xF) << 4
        else:                                # the low nibble of start + 6, then bytes start + 7 .. + 12
            out[start + 6] |= (word >> 48) & 0xF
            for k in range(6):
                out[start + 7 + k] = (word >> (40 - 8 * k)) & 0xFF
    for i in range(n, out.size):
        if out[i]:
            return out[:0], 3, 0
    return out[:n], 0, 0
