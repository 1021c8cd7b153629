"""Issue 15's groundwork: where compact's bytes go against JPEG XL, and what single
modelling ideas would buy, each measured alone on every real frame.

    python -m benchmarks.model_ideas [--data ../shared/data] [--out results]

Each idea is an estimate, not a format: the compact walk's residuals of the lossless
index image (the walk of ``surfpatch.codec._walk``, re-run here with the numbers kept),
costed as each context's empirical token entropy, plus the raw bits, plus 12 bits for
each (context, token) a table has to hold.  The same estimate for the shipped layout
("base") is within a few per cent of the real payload, and ideas are compared with it,
so what matters is each idea's change from base.  Ideas:

* ``msb1``/``msb2``: the top 1 or 2 mantissa bits of a large residual in its token
  (JPEG XL's hybrid integers), not in raw bits;
* ``prev``: the residual context also by the size of the residual just coded in the
  same step (3 classes more per context);
* ``nb+2prev``: the same, by the neighbours' residuals plus twice the previous one;
* ``raster MED``: a raster-order coder with LOCO-I's median predictor and 15 classes of
  local activity, instead of the walk;
* ``learned tree``: the contexts as the leaves of a tree learned for the frame (what
  JPEG XL's MA trees are), grown greedily on six properties (stride, neighbour spread,
  the previous two residuals of the step, the neighbours' residuals, the level) while a
  split saves more than a byte, each node costed at 2 bytes;
* ``smoothed``: the walk's vertical steps predicted from the two neighbours and the four
  diagonal ones (weights 3/4 and 1/4) where those agree;
* ``cubic``: a sample whose two neighbours and the two beyond them (3 half-strides
  out) are valid predicted by 4-tap cubic interpolation, (9 (a + b) - a' - b') / 16,
  clipped to [a, b];
* ``select``: where the two neighbours differ by 8 levels or more (an edge), the one
  nearer the sample coded before it along its row, when that one's value is final.

The armour: an ASCII record cannot carry 8 bits a character.  Base 91 (format 3's)
costs 23.1 %, base 85 (format 2's) 25 %; the densest printable alphabet (94
characters, 11 for 9 bytes) 22.2 %.
Writes results/model_ideas.md and .json.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from numba import njit

from surfpatch.codec import load_grid
from surfpatch.codec.compact import encode_compact
from surfpatch.codec.compact.bound import step_arrays
from surfpatch.codec.compact.levels import quantise

FRAMES = ["kinect_pcl/capture0001_depth_mm.png", "kinect_pcl/person_depth_mm.png",
          "kinect_pcl/frame_20121214T142255.814212_depth.tiff", "azure_kinect_zdepth/TestVector0_Room0.png",
          "azure_kinect_zdepth/TestVector1_Ceiling0.png"]


@njit(cache=True, inline="always")
def _step_geometry(axis, half, cols):
    """(first row, row step, first column, column step, neighbour offset) of a step."""
    if axis == 1:
        return 0, 2 * half, half, 2 * half, half
    return half, 2 * half, 0, half, half * cols


@njit(cache=True, inline="always")
def _spread_class(a, va, b, vb):
    """The shipped walk's context within a stride: the bit length of |a - b| (at most
    10), 11 with one neighbour valid, 12 with none."""
    if not (va and vb):
        return 11 if (va or vb) else 12
    d, length = abs(a - b), 0
    while d:
        length += 1
        d >>= 1
    return min(length, 10)


@njit(cache=True, inline="always")
def _smoothed(f, v, i, off, half, c, cols, a, b, p):
    """A vertical step's prediction with the four diagonal neighbours (weights 3/4 on
    the two neighbours, 1/4 on the diagonals) where those agree with them."""
    if c < half or c + half >= cols or i + off >= f.size:
        return p
    ul, ur, dl, dr = i - off - half, i - off + half, i + off - half, i + off + half
    if not (v[ul] and v[ur] and v[dl] and v[dr]):
        return p
    if abs(f[ul] + f[ur] - 2 * a) > 2 or abs(f[dl] + f[dr] - 2 * b) > 2:
        return p
    return (12 * (a + b) + 2 * (f[ul] + f[ur] + f[dl] + f[dr]) + 16) // 32


@njit(cache=True, inline="always")
def _cubic(f, v, i, off, lo, hi, a, b, p):
    """4-tap cubic interpolation from a, b and the samples beyond them, where valid."""
    if not (lo and hi and v[i - 3 * off] and v[i + 3 * off]):
        return p
    q = (9 * (a + b) - f[i - 3 * off] - f[i + 3 * off] + 8) >> 4
    return min(max(q, min(a, b)), max(a, b))


@njit(cache=True, inline="always")
def _idea_prediction(f, v, final, i, off, half, r, c, rows, cols, c0, dc, axis, a, b, p, smooth, mode):
    """The prediction of a sample with both neighbours valid under the idea measured."""
    if smooth and axis == 0:
        return _smoothed(f, v, i, off, half, c, cols, a, b, p)
    if mode == 1:
        lo = (c - 3 * half >= 0) if axis == 1 else (r - 3 * half >= 0)
        hi = (c + 3 * half < cols) if axis == 1 else (r + 3 * half < rows)
        return _cubic(f, v, i, off, lo, hi, a, b, p)
    if mode == 2 and abs(a - b) >= 8 and c - dc >= c0 and v[i - dc] and final[i - dc]:
        w = f[i - dc]
        return a if abs(w - a) <= abs(w - b) else b
    return p


@njit(cache=True)
def _walk_residuals(image, valid, axes, halves, smooth=False, mode=0):
    """Each valid sample's residual and context in the shipped walk (intra); with
    ``smooth`` the vertical steps are predicted by :func:`_smoothed`; ``mode`` 1 is
    ``cubic``, 2 ``select`` (see the module doc)."""
    rows, cols = image.shape
    f = image.ravel().copy()
    v = valid.ravel()
    res = np.zeros(f.size, np.int64)
    cls = np.full(f.size, -1, np.int64)
    final = np.ones(f.size, np.bool_)       # the value is known within the step: no raw bits
    if not v[0]:
        f[0] = 0
    for step in range(axes.size):
        axis, half = axes[step], halves[step]
        r0, dr, c0, dc, off = _step_geometry(axis, half, cols)
        stride = 0 if half == 1 else (1 if half == 2 else 2)
        for r in range(r0, rows, dr):
            limit = r * cols + cols if axis == 1 else rows * cols
            for c in range(c0, cols, dc):
                i = r * cols + c
                a, va = f[i - off], v[i - off]
                b, vb = (f[i + off], v[i + off]) if i + off < limit else (a, False)
                p = (a + b) >> 1 if va == vb else (a if va else b)
                if va and vb:
                    p = _idea_prediction(f, v, final, i, off, half, r, c, rows, cols, c0, dc, axis, a, b, p, smooth,
                                         mode)
                cls[i] = stride * 13 + _spread_class(a, va, b, vb)
                if v[i]:
                    res[i] = f[i] - p
                    final[i] = ((res[i] << 1) ^ (res[i] >> 63)) < 16
                else:
                    f[i] = p
    return res, cls


@njit(cache=True)
def _raster_residuals(image, valid):
    """Residuals and activity of a raster coder with LOCO-I's median predictor."""
    rows, cols = image.shape
    f = image.copy()
    res = np.zeros(rows * cols, np.int64)
    act = np.zeros(rows * cols, np.int64)
    err = np.zeros((rows, cols), np.int64)
    for r in range(rows):
        for c in range(cols):
            w = f[r, c - 1] if c > 0 else (f[r - 1, c] if r > 0 else 0)
            n = f[r - 1, c] if r > 0 else w
            nw = f[r - 1, c - 1] if (r > 0 and c > 0) else n
            ne = f[r - 1, c + 1] if (r > 0 and c + 1 < cols) else n
            if nw >= max(w, n):
                p = min(w, n)
            elif nw <= min(w, n):
                p = max(w, n)
            else:
                p = w + n - nw
            act[r * cols + c] = (abs(w - nw) + abs(n - nw) + abs(ne - n) + abs(err[r, c - 1] if c > 0 else 0)
                                 + abs(err[r - 1, c] if r > 0 else 0))
            if valid[r, c]:
                res[r * cols + c] = f[r, c] - p
                err[r, c] = res[r * cols + c]
            else:
                f[r, c] = p
    return res, act


def _tokens(residuals, msb):
    u = (residuals << 1) ^ (residuals >> 63)
    k = np.where(u < 16, 0, np.floor(np.log2(np.maximum(u, 1))).astype(np.int64))
    if msb == 0:
        return np.where(u < 16, u, 12 + k), k
    top = np.where(u < 16, 0, (u >> np.maximum(k - msb, 0)) & ((1 << msb) - 1))
    return np.where(u < 16, u, 16 + (k - 4) * (1 << msb) + top), np.where(u < 16, 0, k - msb)


def cost_bytes(residuals, contexts, msb=0, table_bits=12):
    """Estimated coded bytes of residuals in contexts (see the module doc)."""
    tokens, raw = _tokens(residuals, msb)
    keys, counts = np.unique(contexts * 256 + tokens, return_counts=True)
    totals = np.bincount(keys // 256, weights=counts)
    entropy = -(counts * np.log2(counts / totals[keys // 256])).sum()
    return (entropy + raw.sum() + table_bits * keys.size) / 8


def _bit_class(x, top):
    x = np.abs(x)
    return np.minimum(np.where(x > 0, np.floor(np.log2(np.maximum(x, 1))) + 1, 0).astype(np.int64), top)


def _step_neighbours(residuals, rows, cols, axes, halves):
    """|residual| of the two predicting neighbours, and of the sample coded just before
    in the same step, for every sample."""
    size = np.abs(residuals)
    neighbours, previous = np.zeros(rows * cols, np.int64), np.zeros(rows * cols, np.int64)
    for axis, half in zip(axes, halves):
        if axis == 1:
            rr, cc, off = np.arange(0, rows, 2 * half), np.arange(half, cols, 2 * half), half
            at = rr[:, None] * cols + cc[None, :]
            b = np.where(cc[None, :] + half < cols, at + off, at - off)
            before = np.where(rr[:, None] >= 2 * half, at - 2 * half * cols, at)
        else:
            rr, cc, off = np.arange(half, rows, 2 * half), np.arange(0, cols, half), half * cols
            at = rr[:, None] * cols + cc[None, :]
            b = np.where(at + off < rows * cols, at + off, at - off)
            before = np.where(cc[None, :] >= half, at - half, at)
        neighbours[at] = size[at - off] + size[b]
        previous[at] = np.where(before != at, size[before], 0)
    return neighbours, previous


def _leaf_bytes(tokens, raw_bits, table_bits=12):
    if tokens.size == 0:
        return 0.0
    _, counts = np.unique(tokens, return_counts=True)
    return (-(counts * np.log2(counts / tokens.size)).sum() + raw_bits + table_bits * counts.size) / 8


def learned_tree_bytes(residuals, properties, depth=10, min_gain=8.0):
    """Estimated bytes with a context tree grown greedily on ``properties`` (columns),
    splitting at their deciles and quartiles."""
    tokens, raw = _tokens(residuals, 0)

    def grow(selected, depth):
        here = _leaf_bytes(tokens[selected], raw[selected].sum())
        if depth == 0 or selected.size < 200:
            return here
        best = None
        for column in properties[selected].T:
            for threshold in np.unique(np.quantile(column, [0.1, 0.25, 0.5, 0.75, 0.9])):
                left = column <= threshold
                if left.all() or not left.any():
                    continue
                split = (_leaf_bytes(tokens[selected[left]], raw[selected[left]].sum())
                         + _leaf_bytes(tokens[selected[~left]], raw[selected[~left]].sum()))
                if best is None or split < best[0]:
                    best = (split, left)
        if best is None or here - best[0] < min_gain / 8:
            return here
        left = best[1]
        return grow(selected[left], depth - 1) + grow(selected[~left], depth - 1) + 2
    return grow(np.arange(residuals.size), depth)


def _two_before(residuals, rows, cols, axes, halves):
    """|residual| of the sample two before in the same step (same row, or same column)."""
    size = np.abs(residuals)
    out = np.zeros(rows * cols, np.int64)
    for axis, half in zip(axes, halves):
        if axis == 1:
            rr, cc = np.arange(0, rows, 2 * half), np.arange(half, cols, 2 * half)
            at = rr[:, None] * cols + cc[None, :]
            before = np.where(cc[None, :] >= 3 * half, at - 2 * half, at)
        else:
            rr, cc = np.arange(half, rows, 2 * half), np.arange(0, cols, half)
            at = rr[:, None] * cols + cc[None, :]
            before = np.where(rr[:, None] >= 3 * half, at - 2 * half * cols, at)
        out[at] = np.where(before != at, size[before], 0)
    return out


def ideas(path):
    grid = load_grid(path)
    _, _, image, valid, table, low = quantise(grid, 0.0, 0.0)
    index = np.where(valid, table[np.clip(image - low, 0, table.size - 1)], 0) if table.size else image.copy()
    index = index.astype(np.int64)
    rows, cols = index.shape
    axes, halves = step_arrays(rows, cols)
    residuals, contexts = _walk_residuals(index, valid.copy(), axes, halves)
    mask = valid.ravel() & (contexts >= 0)
    r, c = residuals[mask], contexts[mask]
    neighbours, previous = _step_neighbours(residuals, rows, cols, axes, halves)
    base = cost_bytes(r, c)
    out = {"base": base, "msb1": cost_bytes(r, c, 1), "msb2": cost_bytes(r, c, 2),
           "prev": cost_bytes(r, c * 4 + _bit_class(previous, 3)[mask]),
           "nb+2prev": cost_bytes(r, c * 4 + _bit_class(neighbours + 2 * previous, 3)[mask])}
    level = index.ravel()[mask]
    before_previous = _two_before(residuals, rows, cols, axes, halves)[mask]
    properties = np.stack([c // 13, c % 13, previous[mask], neighbours[mask], before_previous, level], axis=1)
    out["learned tree"] = learned_tree_bytes(r, properties.astype(np.int64))
    smoothed, smoothed_contexts = _walk_residuals(index, valid.copy(), axes, halves, True)
    out["smoothed"] = cost_bytes(smoothed[mask], smoothed_contexts[mask])
    for mode, name in ((1, "cubic"), (2, "select")):
        other, other_contexts = _walk_residuals(index, valid.copy(), axes, halves, False, mode)
        out[name] = cost_bytes(other[mask], other_contexts[mask])
    raster, activity = _raster_residuals(index, valid)
    edges = np.array([0, 1, 2, 3, 5, 7, 10, 14, 20, 30, 50, 80, 140, 250, 500])
    out["raster MED"] = cost_bytes(raster[valid.ravel()], np.searchsorted(edges, activity, "right")[valid.ravel()])
    return {k: round(v) for k, v in out.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results"))
    args = parser.parse_args()
    bench = json.loads((Path(args.out) / "compact_bench.json").read_text())["runs"]
    rows = []
    for name in FRAMES:
        path = Path(args.data) / name
        if not path.is_file():
            sys.exit(f"missing frame: {path}")
        runs = {r["codec"]: r for r in bench if r["file"] == name and r.get("setting") == "e=0" and "bytes" in r}
        record = runs["compact"]["bytes"]
        header = encode_compact(load_grid(path), 0.0).split("\n", 1)[0]
        payload = int(header.rsplit(" bytes=", 1)[1].split()[0])     # the record less its header and armour
        rows.append({"file": name, "record": record, "payload": payload, "jpegxl2": runs["jpegxl-2"]["bytes"],
                     "jpegxl7": runs["jpegxl-7"]["bytes"], "ideas": ideas(path)})
        print(f"{name}: {rows[-1]['ideas']}", file=sys.stderr)
    out = Path(args.out)
    (out / "model_ideas.json").write_text(json.dumps(rows, indent=1) + "\n")
    names = list(rows[0]["ideas"])
    lines = ["# Compact against JPEG XL: the armour, and single modelling ideas (lossless)", "",
             "Written by `benchmarks/model_ideas.py`; the estimate and the ideas are in its docstring. The record is "
             "format 3 at its default effort. *payload / JPEG XL* is compact's binary payload (the record less its "
             "header line and base-91 armour) over JPEG XL's bytes; *needed* is the modelling gain that would put "
             "the record at JPEG XL effort 2's size with base 91 and with the densest printable armour (22.2 %). "
             "The learned tree is what `--effort max` now ships (`results/effort_targets.md` has what it gives).", "",
             "| frame | record / JPEG XL 2 | payload / JPEG XL 2 | payload / JPEG XL 7 | needed for effort 2 "
             "(base 91 / 94) | " + " | ".join(f"{n} vs base" for n in names[1:]) + " |",
             "|---|---|---|---|---|" + "---|" * (len(names) - 1)]
    for r in rows:
        base = r["ideas"]["base"]
        need91 = 1 - r["jpegxl2"] / (16 / 13) / r["payload"]
        need94 = 1 - r["jpegxl2"] / 1.2222 / r["payload"]
        lines.append(f"| {r['file']} | {r['record'] / r['jpegxl2']:.2f} | {r['payload'] / r['jpegxl2']:.2f} | "
                     f"{r['payload'] / r['jpegxl7']:.2f} | {max(0, need91):.1%} / {max(0, need94):.1%} | "
                     + " | ".join(f"{r['ideas'][n] / base - 1:+.1%}" for n in names[1:]) + " |")
    (out / "model_ideas.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out}/model_ideas.md and .json", file=sys.stderr)


if __name__ == "__main__":
    main()
