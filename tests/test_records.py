"""Tables 1-3 records: golden files, round trips on real frames, strict parsing."""

import numpy as np
import pytest

from support import EXAMPLES, GOLDEN, golden_grid, one_error, run, shared
from surfpatch.codec import Grid, RecordError, dumps, load_grid, loads
from surfpatch.codec.records import MAX_SAMPLES, parse_header

TRANSFORMS = ("dft", "dct", "dwt")


@pytest.mark.parametrize("transform", TRANSFORMS)
@pytest.mark.parametrize("q", [100, 50, 10])
def test_writer_matches_golden_byte_for_byte(transform, q):
    golden = GOLDEN / f"relief_{transform}_q{q}.txt"
    assert golden.is_file(), f"golden record {golden.name} is missing"
    assert dumps(Grid(golden_grid(), 3.0, 0.25), transform, q).encode("ascii") == golden.read_bytes()


@pytest.mark.parametrize("transform", TRANSFORMS)
def test_golden_decodes(transform):
    z = golden_grid()
    grid, header = loads((GOLDEN / f"relief_{transform}_q100.txt").read_text(), transform)
    assert (header.k1_mm, header.k2_mm, header.rows, header.cols, header.q) == (3.0, 0.25, 6, 13, 100)
    assert (grid.k1_mm, grid.k2_mm) == (3.0, 0.25)
    valid = ~np.isnan(z)
    assert np.max(np.abs(grid.z_mm[valid] - z[valid])) < 1e-3
    # Outside each row's span stays invalid; the hole inside row 1 comes back filled.
    assert np.array_equal(np.isnan(grid.z_mm[2]), np.arange(13) < 3)
    assert np.array_equal(np.isnan(grid.z_mm[3]), np.arange(13) >= 10)
    assert np.isnan(grid.z_mm[4]).all()
    np.testing.assert_allclose(grid.z_mm[1, 4:6], np.interp([4, 5], [3, 6], z[1, [3, 6]]), atol=1e-3)


def test_format_details():
    text = dumps(Grid(golden_grid(), 3.0, 0.25), "dct", 50)
    lines = text.split("\n")
    assert text.endswith("\n") and lines[-1] == ""
    assert lines[0] == "3.0 0.25 6 13 50"
    assert len(lines) - 1 == 6 + 1
    assert lines[5] == "0 0"
    assert lines[3].startswith("4 13 ") and lines[4].startswith("1 10 ")
    assert all(line == line.strip() and "  " not in line for line in lines)
    assert "-0.0000" not in text


def test_negative_zero_never_printed():
    z = np.full((1, 8), 1e-7)
    z[0, 0] = -1e-7
    assert "-0.0" not in dumps(Grid(z), "dct", 100)


def _check_round_trip(grid, transform, tolerance=1e-3):
    text = dumps(grid, transform, 100)
    decoded, _ = loads(text, transform)
    valid = grid.valid
    assert np.max(np.abs(decoded.z_mm[valid] - grid.z_mm[valid])) <= tolerance


@pytest.mark.parametrize("transform", TRANSFORMS)
def test_q100_round_trip_on_bundled_real_frames(transform, kinect_frame, azure_frame):
    _check_round_trip(kinect_frame, transform)
    _check_round_trip(azure_frame, transform)


@pytest.mark.parametrize("transform", TRANSFORMS)
@pytest.mark.parametrize("relative", ["kinect_pcl/frame_20121214T142255.814212_depth.tiff",
                                      "bunny_range/bun045.ply", "azure_kinect_zdepth/TestVector1_Ceiling0.png"])
def test_q100_round_trip_on_shared_data(transform, relative):
    _check_round_trip(load_grid(shared(relative)), transform)


def test_lower_q_is_smaller_and_worse(kinect_frame):
    sizes, errors = [], []
    for q in (100, 50, 10):
        text = dumps(kinect_frame, "dct", q)
        decoded, _ = loads(text, "dct")
        valid = kinect_frame.valid
        sizes.append(len(text))
        errors.append(np.sqrt(np.mean((decoded.z_mm[valid] - kinect_frame.z_mm[valid]) ** 2)))
    assert sizes[0] > sizes[1] > sizes[2]
    assert errors[0] < errors[1] < errors[2]


# ------------------------------------------------------------------- rejection

GOOD = {t: (GOLDEN / f"relief_{t}_q50.txt").read_text() for t in TRANSFORMS}


def _edit(text, line, new):
    lines = text.split("\n")
    lines[line - 1] = new(lines[line - 1]) if callable(new) else new
    return "\n".join(lines)


def _drop_last_token(line):
    return line.rsplit(" ", 1)[0]


REJECTIONS = [
    # (transform, broken text, line, message fragment)
    ("dct", "", None, "empty record"),
    ("dct", _edit(GOOD["dct"], 1, "3.0 0.25 6 13"), 1, "5 fields"),
    ("dct", _edit(GOOD["dct"], 1, "3.0 0.25 6 13 101"), 1, "Q must be 1..100"),
    ("dct", _edit(GOOD["dct"], 1, "3.0 -1 6 13 50"), 1, "positive"),
    ("dct", _edit(GOOD["dct"], 1, "3.0 nan 6 13 50"), 1, "finite"),
    ("dct", _edit(GOOD["dct"], 1, "3.0 0.25 6.5 13 50"), 1, "D1 (rows) must be an integer"),
    ("dct", _edit(GOOD["dct"], 1, "3.0 0.25 7 13 50"), None, "declares D1=7 rows but the record has 6"),
    ("dct", _edit(GOOD["dct"], 1, "3.0 0.25 100000 100000 50"), 1, "exceeds the limit"),
    ("dct", _edit(GOOD["dct"], 2, _drop_last_token), 2, "expected 8 tokens"),
    ("dct", _edit(GOOD["dct"], 2, lambda l: l + " 1.0"), 2, "expected 8 tokens"),
    ("dct", _edit(GOOD["dct"], 3, lambda l: l.replace(" ", " x", 1)), 3, "v2 must be an integer"),
    ("dct", _edit(GOOD["dct"], 3, lambda l: l[:-3] + "abc"), 3, "not a number"),
    ("dct", _edit(GOOD["dct"], 3, lambda l: l.rsplit(" ", 1)[0] + " inf"), 3, "not a finite number"),
    ("dct", _edit(GOOD["dct"], 2, lambda l: "0 " + l.split(" ", 1)[1]), 2, "span v1=0"),
    ("dct", _edit(GOOD["dct"], 2, lambda l: "1 14 " + l.split(" ", 2)[2]), 2, "within 1..D2=13"),
    ("dct", _edit(GOOD["dct"], 2, lambda l: "9 3 " + l.split(" ", 2)[2]), 2, "v1 <= v2"),
    ("dct", _edit(GOOD["dct"], 6, "0 0 1.0"), 6, "empty row"),
    ("dct", "\n".join(GOOD["dct"].split("\n")[:-2]) + "\n", None, "has 5"),
    ("dwt", _edit(GOOD["dwt"], 2, lambda l: l.replace(" 7 7 8 10 13 ", " 7 7 8 9 13 ", 1)), 2,
     "do not fit N=13"),
    ("dwt", _edit(GOOD["dwt"], 2, _drop_last_token), 2, "expected 23 tokens"),
    ("dwt", _edit(GOOD["dwt"], 2, "1 13 7"), 2, "needs v1 v2 L1..L5"),
    ("dft", _edit(GOOD["dft"], 2, lambda l: l.replace(" 3 ", " 4 ", 1)), 2, "L=4 does not fit N=13"),
    ("dft", _edit(GOOD["dft"], 2, _drop_last_token), 2, "expected 14 tokens"),
    ("dft", _edit(GOOD["dft"], 2, "1 13 2.0"), 2, "needs v1 v2 a0 aN L"),
    ("dft", _edit(GOOD["dft"], 2, lambda l: l.replace(" 0.00000 ", " 1.00000 ", 1)), 2, "aN must be 0 for odd"),
]


@pytest.mark.parametrize("transform, text, line, fragment", REJECTIONS)
def test_malformed_records_are_rejected(transform, text, line, fragment):
    with pytest.raises(RecordError) as info:
        loads(text, transform, source="bad.rec")
    assert fragment in str(info.value)
    assert info.value.line == line
    assert str(info.value).startswith("bad.rec: ")
    assert "\n" not in str(info.value)


def test_the_wrong_transform_is_not_silently_decoded():
    for written in TRANSFORMS:
        for reader in TRANSFORMS:
            if reader != written:
                with pytest.raises(RecordError):
                    loads(GOOD[written], reader)


def test_header_size_is_checked_before_allocation():
    # A header that declares 2**26 + 1 samples is refused from its first line alone.
    with pytest.raises(RecordError, match="exceeds the limit"):
        parse_header(f"1 1 {MAX_SAMPLES // 4 + 1} 4 100")
    # Within the limit but the text has far fewer lines: refused before the grid exists.
    with pytest.raises(RecordError, match="declares D1=4000"):
        loads("1 1 4000 4000 100\n0 0\n", "dct")


def test_whitespace_variants_are_accepted():
    text = GOOD["dct"].replace("\n", "\r\n").replace(" ", "\t")
    a, _ = loads(text, "dct")
    b, _ = loads(GOOD["dct"], "dct")
    np.testing.assert_array_equal(a.z_mm, b.z_mm)


def test_fast_fixed_point_matches_percent_formatting():
    """The vectorised writer prints exactly what %-formatting of np.round prints,
    including ties, tiny negatives, and values too large for the fast path."""
    from surfpatch.codec.records import format_rows
    rng = np.random.default_rng(11)
    values = rng.normal(scale=3000, size=(7, 29))
    values[0, :8] = [-0.00001, 0.00004, -0.99996, 9.99995, 1e-9, 0.5, 1.5, -2.5]
    values[1, :2] = [1e17, -3e15]                      # beyond 2**53 units: the exact slow path
    for precision in (0, 1, 3, 4, 5, 8):
        template = " ".join([f"%.{precision}f"] * values.shape[1])
        expected = [template % tuple(r) for r in (np.round(values, precision) + 0.0).tolist()]
        assert format_rows(values, precision) == expected
        assert format_rows(values[2:], precision) == expected[2:]


@pytest.mark.parametrize("named, hint", [
    ("frame.dft", "(read as a dft record, from its suffix .dft; it parses as a dct record: pass --transform dct "
                  "or rename it)"),
    ("frame.txt", "(read as a dwt record, from --transform; it parses as a dct record: pass --transform dct"),
])
def test_a_paper_record_read_as_the_wrong_transform_says_which_it_was_read_as(capsys, tmp_path, named, hint):
    """0.6: a DCT record named .dft failed with "line N: L must be an integer" and never
    named the transform it had been read as."""
    status, _ = run(capsys, "encode", EXAMPLES / "kinect_capture0001_depth_mm.png", "-o", tmp_path / "frame.dct",
                    "--profile", "paper", "--transform", "dct", "--q", "20")
    assert status == 0
    (tmp_path / "frame.dct").rename(tmp_path / named)
    (tmp_path / "frame.dct.json").unlink()                   # no sidecar to say dct
    extra = ["--transform", "dwt"] if named.endswith(".txt") else []
    one_error(capsys, "decode", tmp_path / named, "-o", tmp_path / "out.npy", *extra, expect=hint)
