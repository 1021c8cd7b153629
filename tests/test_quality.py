"""Exact coefficient counts per row (paper sections 2.2-2.4 as the notes read them)."""

import numpy as np
import pytest

from surfpatch.codec import Grid, dumps
from surfpatch.codec.quality import check_q, dct_kept, dft_kept, dft_terms, dwt_kept, dwt_lengths

# (N, Q, M, L) worked by hand: M = floor((N-1)/2), L = floor(M Q / 100).
DFT_CASES = [(1, 100, 0, 0), (2, 100, 0, 0), (3, 100, 1, 1), (3, 99, 1, 0), (10, 50, 4, 2),
             (11, 50, 5, 2), (640, 100, 319, 319), (640, 30, 319, 95), (639, 5, 319, 15), (7, 1, 3, 0)]
# (N, Q, n) with n = max(1, floor(N Q / 100)).
DCT_CASES = [(1, 1, 1), (1, 100, 1), (2, 50, 1), (3, 50, 1), (10, 50, 5), (11, 50, 5), (640, 100, 640),
             (640, 20, 128), (639, 33, 210), (99, 1, 1)]
# (N, (L1, L2, L3, L4)) with db4: each level n -> floor((n + 7) / 2), D1 first.
DWT_LENGTHS = [(1, (6, 6, 5, 4)), (2, (6, 6, 5, 4)), (7, (7, 7, 7, 7)), (8, (7, 7, 7, 7)),
               (10, (7, 7, 7, 8)), (11, (7, 7, 8, 9)), (640, (86, 86, 165, 323)), (639, (86, 86, 165, 323))]
# (N, Q, n) with n = max(L1, floor((L1+L2+L3+L4) Q / 100)).
DWT_CASES = [(1, 100, 21), (1, 50, 10), (1, 5, 6), (10, 50, 14), (11, 50, 15), (640, 100, 660),
             (640, 50, 330), (640, 10, 86), (639, 20, 132)]


@pytest.mark.parametrize("n, q, m, kept", DFT_CASES)
def test_dft_counts(n, q, m, kept):
    assert dft_terms(n) == m
    assert dft_kept(n, q) == kept


@pytest.mark.parametrize("n, q, kept", DCT_CASES)
def test_dct_counts(n, q, kept):
    assert dct_kept(n, q) == kept


@pytest.mark.parametrize("n, lengths", DWT_LENGTHS)
def test_dwt_lengths_match_pywt(n, lengths):
    import warnings

    import pywt
    assert dwt_lengths(n) == lengths
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        coeffs = pywt.wavedec(np.zeros(n), "db4", mode="symmetric", level=3)
    assert tuple(len(c) for c in coeffs) == lengths


@pytest.mark.parametrize("n, q, kept", DWT_CASES)
def test_dwt_counts(n, q, kept):
    assert dwt_kept(n, q) == kept


@pytest.mark.parametrize("q", [0, 101, 50.5, True, -3])
def test_bad_quality_is_rejected(q):
    with pytest.raises(ValueError, match="quality Q"):
        check_q(q)


@pytest.mark.parametrize("transform", ["dft", "dct", "dwt"])
@pytest.mark.parametrize("n", [1, 2, 3, 7, 10, 11, 64])
@pytest.mark.parametrize("q", [1, 5, 20, 50, 99, 100])
def test_written_lines_carry_the_counts(transform, n, q):
    """The record lines a writer emits have exactly the token counts above."""
    row = 100.0 + np.arange(n, dtype=float) ** 1.5
    line = dumps(Grid(row[None, :]), transform, q).split("\n")[1].split(" ")
    assert line[:2] == ["1", str(n)]
    if transform == "dct":
        assert len(line) == 2 + dct_kept(n, q)
    elif transform == "dwt":
        assert tuple(map(int, line[2:7])) == dwt_lengths(n) + (n,)
        assert len(line) == 7 + dwt_kept(n, q)
    else:
        assert int(line[4]) == dft_kept(n, q)
        assert len(line) == 5 + dft_terms(n) + dft_kept(n, q)
