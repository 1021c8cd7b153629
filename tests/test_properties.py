"""Property-based round trips over random grids with holes (hypothesis)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from support import GOLDEN
from surfpatch.codec import Grid, RecordError, dumps, loads
from surfpatch.codec.grid import row_spans

TRANSFORMS = st.sampled_from(["dft", "dct", "dwt"])


@st.composite
def grids_with_holes(draw):
    rows = draw(st.integers(1, 6))
    cols = draw(st.integers(1, 40))
    z = draw(arrays(np.float64, (rows, cols), elements=st.floats(-5000, 5000, allow_nan=False)))
    holes = draw(arrays(np.bool_, (rows, cols)))
    z = np.where(holes, np.nan, z)
    k1 = draw(st.floats(0.01, 100))
    k2 = draw(st.floats(0.01, 100))
    return Grid(z, k1, k2)


@settings(max_examples=150, deadline=None)
@given(grids_with_holes(), TRANSFORMS)
def test_q100_round_trip_within_half_a_micron_per_unit(grid, transform):
    decoded, header = loads(dumps(grid, transform, 100, precision=6), transform)
    assert decoded.shape == grid.shape and header.q == 100
    assert (decoded.k1_mm, decoded.k2_mm) == (grid.k1_mm, grid.k2_mm)
    valid = grid.valid
    # Six decimals: the rounding of at most 2N coefficients of 5e-7 each.
    assert np.all(np.abs(decoded.z_mm[valid] - grid.z_mm[valid]) <= 2 * grid.shape[1] * 5e-7 + 1e-9)


@settings(max_examples=150, deadline=None)
@given(grids_with_holes(), TRANSFORMS, st.integers(1, 100))
def test_any_q_keeps_the_spans(grid, transform, q):
    decoded, _ = loads(dumps(grid, transform, q), transform)
    first, last = row_spans(grid.valid)
    cols = np.arange(grid.shape[1])
    inside = (cols >= first[:, None]) & (cols <= last[:, None]) & (first[:, None] >= 0)
    # Decoded samples are valid exactly on each row's [v1, v2] span and finite there.
    assert np.array_equal(decoded.valid, inside)
    assert np.all(np.isfinite(decoded.z_mm[inside]))


@settings(max_examples=60, deadline=None)
@given(grids_with_holes(), TRANSFORMS, st.integers(1, 100))
def test_writing_is_deterministic_and_reparses_identically(grid, transform, q):
    text = dumps(grid, transform, q)
    assert text == dumps(grid, transform, q)
    decoded, _ = loads(text, transform)
    # Re-encoding the decoded grid at Q = 100 and decoding again changes nothing
    # beyond the printing precision.
    again, _ = loads(dumps(decoded, transform, 100, precision=6), transform)
    np.testing.assert_allclose(again.z_mm, decoded.z_mm, atol=2 * grid.shape[1] * 5e-7 + 1e-9)


GOLDEN_TEXTS = {t: (GOLDEN / f"relief_{t}_q50.txt").read_text() for t in ("dft", "dct", "dwt")}


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(["dft", "dct", "dwt"]), st.data())
def test_mutated_records_fail_only_with_record_error(transform, data):
    """Any edit of a valid record either still decodes to a grid of the declared shape
    or raises RecordError: no other exception, no crash."""
    text = GOLDEN_TEXTS[transform]
    position = data.draw(st.integers(0, len(text) - 1))
    edit = data.draw(st.sampled_from(["delete", "insert", "replace"]))
    char = data.draw(st.sampled_from(list("0123456789 .-+e\nxnaif\t")))
    if edit == "delete":
        mutated = text[:position] + text[position + 1:]
    elif edit == "insert":
        mutated = text[:position] + char + text[position:]
    else:
        mutated = text[:position] + char + text[position + 1:]
    try:
        grid, header = loads(mutated, transform)
    except RecordError:
        return
    assert grid.shape == (header.rows, header.cols)
    assert np.all(np.isfinite(grid.z_mm[grid.valid]))
