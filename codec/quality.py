"""How the quality Q (an integer percentage, 1..100) maps to coefficients kept.

This is the only place where Q is interpreted.  For a row of N samples:

=========  ==========================================  ==============================
transform  coefficients                                kept at quality Q
=========  ==========================================  ==============================
DFT        a0, aN, a_1..a_M, b_1..b_M,                 all a_n; b_1..b_L with
           M = floor((N - 1) / 2)                      L = floor(M * Q / 100)
DCT        B_1..B_N (unitary DCT-II)                   n = max(1, floor(N * Q / 100))
DWT        C = [A3 D3 D2 D1], 3-level db4 'symmetric'  n = max(L1, floor(len(C) * Q / 100))
=========  ==========================================  ==============================

The DWT keeps the first n entries of C, so it drops D1 first, then D2, then D3, and
never any of A3 (paper, section 2.4).  Floors are computed in integers, so no
floating-point rounding can move a count.
"""

import pywt

from .params import CODEC_PARAMS

__all__ = ["check_q", "dft_terms", "dft_kept", "dct_kept", "dwt_lengths", "dwt_kept",
           "DWT_WAVELET", "DWT_MODE", "DWT_LEVELS"]

DWT_WAVELET = "db4"
DWT_MODE = "symmetric"
DWT_LEVELS = 3
_DB4_FILTER_LEN = pywt.Wavelet(DWT_WAVELET).dec_len


def check_q(q: object) -> int:
    """Return Q as an int, or raise ValueError if it is not an integer in 1..100
    (its declaration, :data:`.params.CODEC_PARAMS`)."""
    return int(CODEC_PARAMS["q"].check(q, "quality Q"))


def dft_terms(n_samples: int) -> int:
    """M, the number of (a_n, b_n) pairs of a real Fourier series of N samples."""
    return (n_samples - 1) // 2


def dft_kept(n_samples: int, q: int) -> int:
    """L, how many b_n a DFT line keeps."""
    return dft_terms(n_samples) * q // 100


def dct_kept(n_samples: int, q: int) -> int:
    """n, how many DCT coefficients a DCT line keeps (at least one)."""
    return max(1, n_samples * q // 100)


def dwt_lengths(n_samples: int) -> "tuple[int, int, int, int]":
    """(L1, L2, L3, L4): lengths of A3, D3, D2, D1 for a row of N samples.

    Each level of a db4 'symmetric' decomposition maps a length n to
    floor((n + 7) / 2), as pywt.dwt_coeff_len says; D1 is the first level.
    """
    detail = []
    n = n_samples
    for _ in range(DWT_LEVELS):
        n = (n + _DB4_FILTER_LEN - 1) // 2
        detail.append(n)
    d1, d2, d3 = detail
    return (d3, d3, d2, d1)


def dwt_kept(n_samples: int, q: int) -> int:
    """n, how many entries of C = [A3 D3 D2 D1] a DWT line keeps."""
    lengths = dwt_lengths(n_samples)
    return max(lengths[0], sum(lengths) * q // 100)
