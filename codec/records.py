"""The paper's three ASCII record formats (Tables 1-3): writer and reader.

A record is ``D1 + 1`` lines of text, tokens separated by one space, every line ending
in ``\\n``::

    k1 k2 D1 D2 Q                          header: row spacing (mm), column spacing (mm),
                                           rows, columns, quality 1..100
    v1 v2 <coefficients of row 1>          one line per row, D1 lines
    ...

``v1 v2`` are the 1-based first and last valid columns of the row; a row with no valid
sample is ``0 0`` and nothing else.  The row's N = v2 - v1 + 1 samples are transformed,
and the line goes on by transform (counts from :mod:`.quality`):

=====  ======================================  =============================================
DFT    ``v1 v2 a0 aN L a_1..a_M b_1..b_L``     M = floor((N-1)/2); L = floor(M Q / 100)
DCT    ``v1 v2 B_1..B_n``                      n = max(1, floor(N Q / 100))
DWT    ``v1 v2 L1 L2 L3 L4 L5 C_1..C_n``       L1..L4 = len(A3, D3, D2, D1), L5 = N;
                                               n = max(L1, floor((L1+L2+L3+L4) Q / 100))
=====  ======================================  =============================================

Coefficients are fixed-point with ``precision`` decimals; integers are plain integers.
Invalid samples strictly inside [v1, v2] are filled by linear interpolation before the
transform, and the decoder returns the filled values (paper notes).

The header names no transform, so the reader is told which format to expect.  It
checks everything it can before it allocates: header fields and ranges, the declared
size against ``max_samples``, the line count against D1, and per line the token
count, integer and finite-number syntax, spans inside [1, D2] and every length that
follows from N and Q.  Any mismatch raises :class:`RecordError` naming the line.
"""

from dataclasses import dataclass

import numpy as np

from .errors import RecordError
from .grid import Grid, fill_row_gaps, row_spans
from .hints import FloatArray
from .meshtext import round_for_print
from .names import TRANSFORMS
from .params import CODEC_PARAMS
from .quality import check_q, dct_kept, dft_kept, dft_terms, dwt_kept, dwt_lengths
from .transforms import dct_rows, dft_rows, dwt_rows, idct_rows, idft_rows, idwt_rows

__all__ = ["TRANSFORMS", "DEFAULT_PRECISION", "MAX_SAMPLES", "Header", "dumps", "loads", "record_lines",
           "resolve_precision", "row_coefficients", "row_samples", "parse_header"]


# Decimal places that keep the Q = 100 round trip within 0.001 mm on real frames.  The
# DFT needs one more: its a_n, b_n are amplitudes in mm, so the rounding errors of all
# 2M terms add up in every sample (error ~ sqrt(N/2) times that of one coefficient),
# where the orthonormal DCT and DWT carry one coefficient's error to a sample.
DEFAULT_PRECISION = {"dft": 5, "dct": 4, "dwt": 4}

# A reader refuses headers that declare more samples than this (2**26 samples are
# 512 MiB as float64): a record cannot make the reader allocate what a header claims.
MAX_SAMPLES = 2 ** 26


@dataclass(frozen=True)
class Header:
    k1_mm: float
    k2_mm: float
    rows: int
    cols: int
    q: int

    def dumps(self) -> str:
        return f"{self.k1_mm!r} {self.k2_mm!r} {self.rows} {self.cols} {self.q}"


def _check_transform(transform: str) -> None:
    CODEC_PARAMS["transform"].check(transform)


# --------------------------------------------------------------------------- writer

_POW10 = 10 ** np.arange(0, 19, dtype=np.int64)
# Beyond 2**53 an integer count of 10**-precision units is no longer exact in a double.
_EXACT_LIMIT = 2.0 ** 53


def format_rows(values: FloatArray, precision: int) -> "list[str]":
    """Fixed-point text of each row of a 2-D float array, one string per row.

    The same bytes as ``"%.{precision}f"`` of each value rounded with ``np.round``
    (tiny negatives print as 0.000, never -0.000), but built in one vectorised pass:
    every number is k = rint(x * 10**precision) units, its characters are written into
    one byte buffer at offsets from a cumulative sum of widths, digit by digit.  About
    twice as fast as %-formatting, which dominated the encoder's time.
    """
    rows, cols = values.shape
    if cols == 0:
        return [""] * rows
    scaled = values * 10.0 ** precision
    if not np.all(np.abs(scaled) < _EXACT_LIMIT):
        template = " ".join([f"%.{precision}f"] * cols)
        return [template % tuple(row) for row in round_for_print(values, precision).tolist()]
    units = np.rint(scaled).astype(np.int64).ravel()
    negative = units < 0
    whole, fraction = np.divmod(np.abs(units), _POW10[precision])
    digits = 1 + np.searchsorted(_POW10[1:], whole, side="right")
    width = negative + digits + (precision + 1 if precision else 0)
    start = np.empty(units.size, np.int64)
    start[0] = 0
    np.cumsum(width[:-1] + 1, out=start[1:])           # one separator after each number
    total = int(start[-1] + width[-1] + 1)
    text = np.full(total + 1, ord(" "), np.uint8)       # the extra byte takes unused digit slots
    text[start.reshape(rows, cols)[:, -1] + width.reshape(rows, cols)[:, -1]] = ord("\n")
    text[np.where(negative, start, total)] = ord("-")
    last_digit = start + negative + digits - 1
    for d in range(int(digits.max())):
        whole, digit = np.divmod(whole, 10)
        text[np.where(d < digits, last_digit - d, total)] = digit + ord("0")
    if precision:
        point = start + negative + digits
        text[point] = ord(".")
        for d in range(precision):
            fraction, digit = np.divmod(fraction, 10)
            text[point + precision - d] = digit + ord("0")
    return text[:total].tobytes().decode("ascii").split("\n")[:-1]


def _join(*parts: str) -> str:
    return " ".join(p for p in parts if p != "")


def resolve_precision(transform: str, precision: "int | None") -> int:
    """The decimal places for ``transform``: ``precision``, or the transform's default."""
    checked = CODEC_PARAMS["precision"].check(precision)
    return DEFAULT_PRECISION[transform] if checked is None else int(checked)


def row_coefficients(transform: str, segments: FloatArray, q: int) -> FloatArray:
    """The coefficients a record keeps for each row of ``segments`` (rows of one
    length N), in the record's order: DCT B_1..B_n, DWT C_1..C_n (A3 D3 D2 D1),
    DFT a0 aN a_1..a_M b_1..b_L."""
    n = segments.shape[1]
    if transform == "dct":
        return dct_rows(segments)[:, :dct_kept(n, q)]
    if transform == "dwt":
        return dwt_rows(segments)[:, :dwt_kept(n, q)]
    a0, a_nyquist, a, b = dft_rows(segments)
    return np.column_stack([a0, a_nyquist, a, b[:, :dft_kept(n, q)]])


def row_samples(transform: str, coefficients: FloatArray, n: int) -> FloatArray:
    """Rows of N = ``n`` samples from :func:`row_coefficients`' layout (the inverse)."""
    if transform == "dct":
        return idct_rows(coefficients, n=n)
    if transform == "dwt":
        return idwt_rows(coefficients, n)
    m = dft_terms(n)
    return idft_rows(coefficients[:, 0], coefficients[:, 1], coefficients[:, 2:2 + m], coefficients[:, 2 + m:], n)


def dumps(grid: Grid, transform: str, q: int, precision: "int | None" = None) -> str:
    """Encode a :class:`Grid` as record text in the paper's format for ``transform``."""
    _check_transform(transform)
    q = check_q(q)
    precision = resolve_precision(transform, precision)
    z = fill_row_gaps(grid.z_mm)
    first, last = row_spans(~np.isnan(z))
    lines = [""] * grid.shape[0]
    for r in np.nonzero(first < 0)[0]:
        lines[r] = "0 0"
    lengths = last - first + 1
    present = np.nonzero(first >= 0)[0]
    # Rows of equal length are transformed together, in one vectorised call.
    for n in np.unique(lengths[present]):
        rows = present[lengths[present] == n]
        segments = z[rows[:, None], first[rows, None] + np.arange(n)]
        spans = [f"{v1} {v2}" for v1, v2 in zip((first[rows] + 1).tolist(), (last[rows] + 1).tolist())]
        coefficients = row_coefficients(transform, segments, q)
        if transform == "dct":
            body = format_rows(coefficients, precision)
            row_lines = [_join(s, b) for s, b in zip(spans, body)]
        elif transform == "dwt":
            lengths_text = " ".join(map(str, dwt_lengths(n) + (n,)))
            body = format_rows(coefficients, precision)
            row_lines = [_join(s, lengths_text, b) for s, b in zip(spans, body)]
        else:
            scalars = format_rows(coefficients[:, :2], precision)
            body = format_rows(coefficients[:, 2:], precision)
            row_lines = [_join(s, c, str(dft_kept(n, q)), b) for s, c, b in zip(spans, scalars, body)]
        for r, line in zip(rows.tolist(), row_lines):
            lines[r] = line
    header = Header(grid.k1_mm, grid.k2_mm, grid.shape[0], grid.shape[1], q)
    return "\n".join([header.dumps()] + lines) + "\n"


# --------------------------------------------------------------------------- reader

def _int(token: str, what: str, line: int, source: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise RecordError(f"{what} must be an integer, got {token!r}", line, source) from None


def _floats(tokens: "list[str]", line: int, source: str) -> FloatArray:
    try:
        values = np.asarray(tokens, dtype=np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise RecordError(f"not a number: {bad!r}", line, source) from None
    if not np.all(np.isfinite(values)):
        bad = tokens[int(np.argmin(np.isfinite(values)))]
        raise RecordError(f"coefficient {bad!r} is not a finite number", line, source)
    return values


def _is_float(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def parse_header(line: str, source: str = "record", max_samples: int = MAX_SAMPLES) -> Header:
    """Parse and validate the header line ``k1 k2 D1 D2 Q``."""
    tokens = line.split()
    if len(tokens) != 5:
        raise RecordError(f"header must be 'k1 k2 D1 D2 Q' (5 fields), got {len(tokens)} fields", 1, source)
    k1, k2 = _floats(tokens[:2], 1, source)
    if not (k1 > 0 and k2 > 0):
        raise RecordError(f"spacings k1, k2 must be positive, got {tokens[0]} {tokens[1]}", 1, source)
    rows = _int(tokens[2], "D1 (rows)", 1, source)
    cols = _int(tokens[3], "D2 (columns)", 1, source)
    q = _int(tokens[4], "Q", 1, source)
    if rows < 1 or cols < 1:
        raise RecordError(f"D1 and D2 must be at least 1, got {rows} x {cols}", 1, source)
    if rows * cols > max_samples:
        raise RecordError(f"declared size {rows} x {cols} exceeds the limit of {max_samples} samples", 1, source)
    if not 1 <= q <= 100:
        raise RecordError(f"Q must be 1..100, got {q}", 1, source)
    return Header(float(k1), float(k2), rows, cols, q)


def _parse_line(tokens: "list[str]", transform: str, header: Header, line: int,
                source: str) -> "tuple[int, int, tuple[FloatArray]] | None":
    """Validate one data line; return (v1, v2, coefficient parts) or None for '0 0'."""
    if len(tokens) < 2:
        raise RecordError(f"a data line starts with 'v1 v2', got {len(tokens)} tokens", line, source)
    v1 = _int(tokens[0], "v1", line, source)
    v2 = _int(tokens[1], "v2", line, source)
    if v1 == 0 and v2 == 0:
        if len(tokens) != 2:
            raise RecordError(f"an empty row '0 0' has nothing after it, got {len(tokens)} tokens", line, source)
        return None
    if not 1 <= v1 <= v2 <= header.cols:
        raise RecordError(f"span v1={v1} v2={v2} is not within 1..D2={header.cols} with v1 <= v2", line, source)
    n = v2 - v1 + 1
    q = header.q

    def expect(count: int, layout: str) -> None:
        if len(tokens) != count:
            raise RecordError(f"expected {count} tokens ({layout}) for N={n} at Q={q}, got {len(tokens)}",
                              line, source)

    if transform == "dct":
        expect(2 + dct_kept(n, q), "v1 v2 B_1..B_n")
        return v1, v2, (_floats(tokens[2:], line, source),)
    if transform == "dwt":
        if len(tokens) < 7:
            raise RecordError(f"a DWT line needs v1 v2 L1..L5, got {len(tokens)} tokens", line, source)
        lengths = tuple(_int(t, f"L{i + 1}", line, source) for i, t in enumerate(tokens[2:7]))
        wanted = dwt_lengths(n) + (n,)
        if lengths != wanted:
            raise RecordError(f"lengths L1..L5 = {' '.join(map(str, lengths))} do not fit N={n}: "
                              f"expected {' '.join(map(str, wanted))}", line, source)
        expect(7 + dwt_kept(n, q), "v1 v2 L1..L5 C_1..C_n")
        return v1, v2, (_floats(tokens[7:], line, source),)
    # dft
    if len(tokens) < 5:
        raise RecordError(f"a DFT line needs v1 v2 a0 aN L, got {len(tokens)} tokens", line, source)
    kept = _int(tokens[4], "L", line, source)
    if kept != dft_kept(n, q):
        raise RecordError(f"L={kept} does not fit N={n} at Q={q}: expected {dft_kept(n, q)}", line, source)
    m = dft_terms(n)
    expect(5 + m + kept, "v1 v2 a0 aN L a_1..a_M b_1..b_L")
    values = _floats(tokens[2:4] + tokens[5:], line, source)
    if n % 2 == 1 and values[1] != 0:
        raise RecordError(f"aN must be 0 for odd N={n}, got {tokens[3]}", line, source)
    return v1, v2, (values,)             # a0 aN a_1..a_M b_1..b_L: row_coefficients' layout


def record_lines(text: object, source: str = "record") -> "list[str]":
    """The lines of a record's text, as a text channel may have changed them: CRLF or
    LF line ends, and any number of blank lines at the end (an editor's, or an
    ``echo``'s).  Nothing else is forgiven: within a line every byte counts."""
    if not isinstance(text, str):
        raise RecordError("a record is text", None, source)
    lines = text.split("\n")
    if any(line.endswith("\r") for line in lines):
        lines = [line.removesuffix("\r") for line in lines]
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise RecordError("empty record", None, source)
    return lines


def loads(text: str, transform: str, source: str = "record", max_samples: int = MAX_SAMPLES) -> "tuple[Grid, Header]":
    """Decode record text in the paper's format for ``transform`` to a :class:`Grid`.

    Raises :class:`RecordError` on any malformed or inconsistent content.
    """
    _check_transform(transform)
    lines = record_lines(text, source)
    header = parse_header(lines[0], source, max_samples)
    if len(lines) != header.rows + 1:
        raise RecordError(f"header declares D1={header.rows} rows but the record has {len(lines) - 1} data lines",
                          None, source)
    groups: "dict[int, list[tuple[int, int, tuple[FloatArray]]]]" = {}
    for index, line_text in enumerate(lines[1:]):
        parsed = _parse_line(line_text.split(), transform, header, index + 2, source)
        if parsed is not None:
            v1, v2, parts = parsed
            groups.setdefault(v2 - v1 + 1, []).append((index, v1, parts))

    z = np.full((header.rows, header.cols), np.nan)
    for n, members in groups.items():
        rows = np.array([m[0] for m in members])
        starts = np.array([m[1] - 1 for m in members])
        segments = row_samples(transform, np.stack([m[2][0] for m in members]), n)
        if not np.all(np.isfinite(segments)):
            bad = rows[~np.all(np.isfinite(segments), axis=1)][0]
            raise RecordError("coefficients overflow: the decoded row is not finite", int(bad) + 2, source)
        z[rows[:, None], starts[:, None] + np.arange(n)] = segments
    return Grid(z, header.k1_mm, header.k2_mm), header
