"""RVL (Wilson, "Fast lossless depth image compression", ISS 2017), as
``compressed_depth_image_transport`` writes it: runs of zeros and of non-zeros, each
count and each non-zero's zigzag delta from the previous non-zero in a variable-length
code of 4-bit nibbles (3 value bits, low first, and a continuation bit), 8 nibbles to a
32-bit word, most significant nibble first.  Compiled: it is a loop over every pixel.
Decoding checks every read and every run against the buffers, so a damaged message is
a status, never a read out of bounds."""

import numpy as np
from numba import njit

__all__ = ["rvl_decode", "rvl_encode"]


@njit(cache=True, nogil=True)
def _next_value(words, state):
    """The next variable-length value; ``state`` = [word index, nibbles left in the
    word, the word shifted so far]; -1 past the end of ``words``."""
    value = 0
    shift = 0
    while True:
        if state[1] == 0:
            if state[0] >= words.size:
                return -1
            state[2] = words[state[0]]
            state[0] += 1
            state[1] = 8
        nibble = (state[2] >> 28) & 0xF
        state[2] = (state[2] << 4) & 0xFFFFFFFF
        state[1] -= 1
        value |= (nibble & 0x7) << shift
        shift += 3
        if not nibble & 0x8 or shift > 33:
            return value


@njit(cache=True, nogil=True)
def rvl_decode(words, out):
    """Decode into ``out`` (uint16, the image's pixel count); 0 when it adds up, 1 if
    the code ends early, 2 if a run overflows the image."""
    state = np.zeros(3, np.int64)
    n = out.size
    k = 0
    previous = 0
    while k < n:
        zeros = _next_value(words, state)
        if zeros < 0:
            return 1
        if zeros > n - k:
            return 2
        for _ in range(zeros):
            out[k] = 0
            k += 1
        nonzeros = _next_value(words, state)
        if nonzeros < 0:
            return 1
        if nonzeros > n - k:
            return 2
        for _ in range(nonzeros):
            positive = _next_value(words, state)
            if positive < 0:
                return 1
            delta = (positive >> 1) ^ -(positive & 1)
            previous = (previous + delta) & 0xFFFF
            out[k] = previous
            k += 1
    return 0


@njit(cache=True, nogil=True)
def _put(words, state, value):
    while True:
        nibble = value & 0x7
        value >>= 3
        if value:
            nibble |= 0x8
        state[2] = ((state[2] << 4) | nibble) & 0xFFFFFFFF
        state[1] += 1
        if state[1] == 8:
            words[state[0]] = state[2]
            state[0] += 1
            state[1] = 0
            state[2] = 0
        if not value:
            return


@njit(cache=True, nogil=True)
def rvl_encode(image):
    """The 32-bit words of a uint16 image's RVL code (what the ROS publisher writes)."""
    n = image.size
    words = np.zeros(n + 4, np.uint32)      # at most 3 nibbles a pixel plus two counts a run
    state = np.zeros(3, np.int64)
    k = 0
    previous = 0
    while k < n:
        zeros = 0
        while k < n and image[k] == 0:
            zeros += 1
            k += 1
        _put(words, state, zeros)
        nonzeros = 0
        while k + nonzeros < n and image[k + nonzeros] != 0:
            nonzeros += 1
        _put(words, state, nonzeros)
        for _ in range(nonzeros):
            current = np.int64(image[k])
            delta = current - previous
            _put(words, state, (delta << 1) ^ (delta >> 63))
            previous = current
            k += 1
    if state[1]:
        words[state[0]] = (state[2] << (4 * (8 - state[1]))) & 0xFFFFFFFF
        state[0] += 1
    return words[:state[0]]
