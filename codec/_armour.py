"""Compiled base-85 armour of the compact profile (see :func:`.entropy.armour`).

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
