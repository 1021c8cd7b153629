"""The three row transforms: definitions, perfect reconstruction, axis handling."""

import numpy as np
import pytest

from surfpatch.codec.quality import dft_terms
from surfpatch.codec.transforms import dct_rows, dft_rows, dwt_rows, idct_rows, idft_rows, idwt_rows

rng = np.random.default_rng(7)


@pytest.mark.parametrize("n", [1, 2, 5, 8, 33])
def test_dct_is_matlab_unitary_dct2(n):
    """Eq. 11-12 written out as a matrix."""
    z = rng.normal(size=n)
    k = np.arange(1, n + 1)[:, None]
    i = np.arange(1, n + 1)[None, :]
    w = np.where(k == 1, 1 / np.sqrt(n), np.sqrt(2 / n))
    expected = (w * np.cos(np.pi * (2 * i - 1) * (k - 1) / (2 * n))) @ z
    np.testing.assert_allclose(dct_rows(z), expected, atol=1e-12)
    np.testing.assert_allclose(idct_rows(dct_rows(z)), z, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 9, 10, 31])
def test_dft_real_series(n):
    """f_k = a0 + sum a_n cos + b_n sin + aN cos(pi k), as the notes define it."""
    z = rng.normal(size=(2, n))
    a0, an, a, b = dft_rows(z)
    k = np.arange(n)
    harmonics = np.arange(1, dft_terms(n) + 1)[:, None]
    series = (a0[:, None] + a @ np.cos(2 * np.pi * harmonics * k / n)
              + b @ np.sin(2 * np.pi * harmonics * k / n) + an[:, None] * np.cos(np.pi * k))
    np.testing.assert_allclose(series, z, atol=1e-12)
    if n % 2:
        assert np.all(an == 0)
    np.testing.assert_allclose(idft_rows(a0, an, a, b, n), z, atol=1e-12)


def test_dft_truncating_b_pads_zeros():
    z = rng.normal(size=(3, 12))
    a0, an, a, b = dft_rows(z)
    full = b.copy()
    full[:, 2:] = 0
    np.testing.assert_allclose(idft_rows(a0, an, a, b[:, :2], 12), idft_rows(a0, an, a, full, 12))


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 13, 50, 641])
def test_dwt_perfect_reconstruction_any_length(n):
    z = rng.normal(size=(4, n)) * 100
    np.testing.assert_allclose(idwt_rows(dwt_rows(z), n), z, atol=1e-9)


@pytest.mark.filterwarnings("ignore:Level value")
def test_dwt_is_wavedec_order():
    import pywt
    z = rng.normal(size=40)
    expected = np.concatenate(pywt.wavedec(z, "db4", mode="symmetric", level=3))
    np.testing.assert_allclose(dwt_rows(z), expected)


def test_axis_argument():
    z = rng.normal(size=(6, 5))
    np.testing.assert_allclose(dct_rows(z, axis=0), dct_rows(z.T).T)
    np.testing.assert_allclose(dwt_rows(z, axis=0), dwt_rows(z.T).T)
    np.testing.assert_allclose(idwt_rows(dwt_rows(z, axis=0), 6, axis=0), z, atol=1e-12)
    a0, an, a, b = dft_rows(z, axis=0)
    np.testing.assert_allclose(idft_rows(a0, an, a, b, 6, axis=0), z, atol=1e-12)
