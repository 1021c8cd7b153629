"""The paper's three row transforms, vectorised over rows.

Every function transforms along ``axis`` (default: the last), so a batch of rows of
equal length is one call with no Python loop.  Inverses are paired by name.

DFT (section 2.2), as a real Fourier series in millimetres.  For N samples f_k::

    f_k = a0 + sum_{n=1..M} [a_n cos(2 pi n k / N) + b_n sin(2 pi n k / N)] + aN cos(pi k)

with F = rfft(f), a0 = F_0 / N, a_n = 2 Re F_n / N, b_n = -2 Im F_n / N,
M = floor((N - 1) / 2), and aN = F_{N/2} / N for even N (0 for odd N).

DCT (section 2.3): the unitary DCT-II of MATLAB's ``dct`` (eq. 11-13), which is
``scipy.fft.dct(type=2, norm='ortho')``.

DWT (section 2.4): a 3-level db4 decomposition with symmetric extension (MATLAB
``wavedec`` with 'sym'), flattened in ``wavedec`` order C = [A3 D3 D2 D1].  Rows too
short for three levels are still decomposed to three levels; the lengths keep the
inverse exact.
"""

import warnings

import numpy as np
from numpy.typing import ArrayLike

# scipy.fft and pywt are imported where used: they cost an encoder that never runs the
# paper profile 0.4 s of start-up.

from .quality import DWT_LEVELS, DWT_MODE, DWT_WAVELET, dft_terms, dwt_lengths
from .hints import FloatArray

__all__ = ["dft_rows", "idft_rows", "dct_rows", "idct_rows", "dwt_rows", "idwt_rows"]


def dft_rows(z: ArrayLike, axis: int = -1) -> "tuple[FloatArray, FloatArray, FloatArray, FloatArray]":
    """Real Fourier series of each row: (a0, aN, a, b), a and b of length M."""
    import scipy.fft
    z = np.moveaxis(np.asarray(z, dtype=np.float64), axis, -1)
    n = z.shape[-1]
    m = dft_terms(n)
    spectrum = scipy.fft.rfft(z, axis=-1)
    a0 = spectrum[..., 0].real / n
    a = 2.0 * spectrum[..., 1:m + 1].real / n
    b = -2.0 * spectrum[..., 1:m + 1].imag / n
    if n % 2 == 0:
        a_nyquist = spectrum[..., n // 2].real / n
    else:
        a_nyquist = np.zeros_like(a0)
    return (a0, a_nyquist, np.moveaxis(a, -1, axis), np.moveaxis(b, -1, axis))


def idft_rows(a0: ArrayLike, a_nyquist: ArrayLike, a: ArrayLike, b: ArrayLike, n: int, axis: int = -1) -> FloatArray:
    """Rows of n samples from a real Fourier series (inverse of :func:`dft_rows`).

    ``b`` may be shorter than ``a``: the missing b_n are taken as zero.
    """
    import scipy.fft
    a = np.moveaxis(np.asarray(a, dtype=np.float64), axis, -1)
    b = np.moveaxis(np.asarray(b, dtype=np.float64), axis, -1)
    m = dft_terms(n)
    if a.shape[-1] != m or b.shape[-1] > m:
        raise ValueError(f"a row of {n} samples has {m} Fourier terms, got {a.shape[-1]} a_n "
                         f"and {b.shape[-1]} b_n")
    spectrum = np.zeros(a.shape[:-1] + (n // 2 + 1,), dtype=np.complex128)
    spectrum[..., 0] = np.asarray(a0) * n
    spectrum[..., 1:m + 1] = a * (n / 2.0)
    spectrum[..., 1:b.shape[-1] + 1] -= 1j * b * (n / 2.0)
    if n % 2 == 0:
        spectrum[..., n // 2] = np.asarray(a_nyquist) * n
    z = scipy.fft.irfft(spectrum, n=n, axis=-1)
    return np.moveaxis(z, -1, axis)


def dct_rows(z: ArrayLike, axis: int = -1) -> FloatArray:
    """Unitary DCT-II along ``axis`` (MATLAB ``dct``)."""
    import scipy.fft
    return scipy.fft.dct(np.asarray(z, dtype=np.float64), type=2, norm="ortho", axis=axis)


def idct_rows(c: ArrayLike, n: "int | None" = None, axis: int = -1) -> FloatArray:
    """Inverse of :func:`dct_rows`; a shorter ``c`` is zero-padded to ``n``."""
    import scipy.fft
    c = np.asarray(c, dtype=np.float64)
    return scipy.fft.idct(c, type=2, n=n, norm="ortho", axis=axis)


def dwt_rows(z: ArrayLike, axis: int = -1) -> FloatArray:
    """3-level db4 decomposition of each row, flattened as C = [A3 D3 D2 D1]."""
    import pywt
    z = np.moveaxis(np.asarray(z, dtype=np.float64), axis, -1)
    with warnings.catch_warnings():
        # Short rows: pywt warns that all coefficients see boundary effects.  The
        # decomposition is still exactly invertible, which is all the format needs.
        warnings.simplefilter("ignore", UserWarning)
        coeffs = pywt.wavedec(z, DWT_WAVELET, mode=DWT_MODE, level=DWT_LEVELS, axis=-1)
    return np.moveaxis(np.concatenate(coeffs, axis=-1), -1, axis)


def idwt_rows(c: ArrayLike, n: int, axis: int = -1) -> FloatArray:
    """Rows of n samples from C = [A3 D3 D2 D1] (inverse of :func:`dwt_rows`).

    A shorter ``c`` is zero-padded: the missing detail coefficients are zero.
    """
    import pywt
    c = np.moveaxis(np.asarray(c, dtype=np.float64), axis, -1)
    lengths = dwt_lengths(n)
    total = sum(lengths)
    if c.shape[-1] > total:
        raise ValueError(f"a row of {n} samples has {total} DWT coefficients, got {c.shape[-1]}")
    if c.shape[-1] < total:
        pad = np.zeros(c.shape[:-1] + (total - c.shape[-1],))
        c = np.concatenate([c, pad], axis=-1)
    bounds = np.cumsum(lengths)[:-1]
    coeffs = np.split(c, bounds, axis=-1)
    z = pywt.waverec(coeffs, DWT_WAVELET, mode=DWT_MODE, axis=-1)
    return np.moveaxis(z[..., :n], -1, axis)
