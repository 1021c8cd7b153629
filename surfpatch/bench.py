"""`surfpatch bench`: the compact profile against the paper profile and the depth
codecs a user would pick instead, on the same frames in one process.

Every figure is measured: each codec's output is decoded again and compared with the
input over its valid samples (max error, RMSE, and whether the validity mask came
back exactly).  Sizes are the bytes a codec emits; the compact record's include its
header line and base-91 armour.  ``compact`` is the default effort (fast) and
``compact-max`` the learned contexts of ``--effort max``.  Ratios are to the raw
uint16 frame (2 bytes per sample).  Peers come from `imagecodecs` (``pip install surfpatch[bench]``); without it
only surfpatch's own profiles run.
"""

import itertools
import re
import time

import numpy as np

from surfpatch.codec import CompactCodec, PaperCodec, load_grid
from surfpatch.base import SurfpatchError, import_extra

__all__ = ["measure_decoded", "run_bench", "bar_table", "plot_bench", "codec_styles", "peer_library", "jpegxl_calls", "PEERS",
           "FAST_FACTOR", "COMPACT_EFFORTS"]

PAPER_Q = (100, 50, 20)
#: The compact rows and the effort of each: the default, and the learned contexts.
COMPACT_EFFORTS = {"compact": "fast", "compact-max": "max"}
JPEGXL_EFFORTS = (1, 2, 3, 7)
FAST_FACTOR = 1.5                     # a "fast" peer encodes within 1.5 x JPEG-LS's time
ZDEPTH_BOUND = (1.0, 0.0025)          # about Zdepth's "lossless" depth steps (issue 5)


def _timed(function, *args, repeat=3, **kwargs):
    """Result and best-of-``repeat`` wall time in ms (the first call warms caches)."""
    best = float("inf")
    for _ in range(repeat):
        started = time.perf_counter()
        result = function(*args, **kwargs)
        best = min(best, time.perf_counter() - started)
    return result, 1e3 * best


def measure_decoded(z, decoded):
    """(max error, RMSE, mask exact) of ``decoded`` against ``z`` (NaN = invalid)."""
    valid = ~np.isnan(z)
    back = ~np.isnan(decoded)
    both = valid & back
    error = np.abs(decoded[both] - z[both])
    lost = int(np.count_nonzero(valid & ~back))
    return {"max_error_mm": float(error.max()) if error.size else 0.0,
            "rmse_mm": float(np.sqrt(np.mean(error ** 2))) if error.size else 0.0,
            "mask_exact": bool(np.array_equal(valid, back)), "valid_lost": lost}


# --------------------------------------------------------------------------- peers

def _quantised(raw, e):
    step = 2 * e + 1
    return ((raw.astype(np.int64) + e) // step).astype(np.uint16), step


def _peer_jpegls(ic, raw, e):
    data, enc = _timed(ic.jpegls_encode, raw, level=e)
    back, dec = _timed(ic.jpegls_decode, data)
    return data, back, enc, dec


def _peer_lerc(ic, raw, e):
    mask = raw > 0
    level = 0.5 if e == 0 else float(e)     # LERC's MaxZError; 0.5 is lossless for integers
    data, enc = _timed(ic.lerc_encode, raw, level=level, masks=mask)
    (back, back_mask), dec = _timed(ic.lerc_decode, data, masks=True)
    return data, np.where(back_mask, back, 0), enc, dec


def _peer_sz3(ic, raw, e):
    z = raw.astype(np.float32)
    data, enc = _timed(ic.sz3_encode, z, mode="abs", abs=max(float(e), 1e-6) if e else 0.49)
    back, dec = _timed(ic.sz3_decode, data, shape=z.shape, dtype=z.dtype)
    return data, np.rint(back) if e == 0 else back, enc, dec


def _peer_zfp(ic, raw, e):
    z = raw.astype(np.float32)
    data, enc = _timed(ic.zfp_encode, z, level=float(e) if e else 0.49, mode="a")
    back, dec = _timed(ic.zfp_decode, data)
    return data, np.rint(back) if e == 0 else back, enc, dec


def _peer_png(ic, raw, e, level=9):
    q, step = _quantised(raw, e)
    data, enc = _timed(ic.png_encode, q, level=level)
    back, dec = _timed(ic.png_decode, data)
    return data, back.astype(np.int64) * step, enc, dec


def _peer_png1(ic, raw, e):
    """PNG at zlib level 1: ROS image_transport's compressed default for 16-bit depth."""
    return _peer_png(ic, raw, e, level=1)


def jpegxl_calls(ic, raw, e, effort):
    """(encode, decode, step) of the JPEG XL peer: libjxl's modular mode, lossless at
    ``effort``, one thread, on the frame quantised with step 2e + 1.  ``encode()``
    gives the bytes, ``decode(data)`` the quantised frame, to multiply by ``step``."""
    q, step = _quantised(raw, e)
    return (lambda: ic.jpegxl_encode(q, lossless=True, effort=effort, numthreads=1),
            lambda data: ic.jpegxl_decode(data, numthreads=1), step)


def _peer_jpegxl(effort):
    """The JPEG XL peer at ``effort`` (:func:`jpegxl_calls`)."""
    def peer(ic, raw, e):
        encode, decode, step = jpegxl_calls(ic, raw, e, effort)
        data, enc = _timed(encode)
        back, dec = _timed(decode, data)
        return data, np.asarray(back).astype(np.int64) * step, enc, dec
    return peer


def _peer_rvl(ic, raw, e):
    """RVL, the ROS compressedDepth codec (Wilson 2017; surfpatch's implementation,
    word for word what compressed_depth_image_transport writes), on the quantised frame."""
    from surfpatch.rvl import rvl_decode, rvl_encode
    q, step = _quantised(raw, e)
    words, enc = _timed(rvl_encode, q.ravel())
    out = np.empty(q.size, np.uint16)
    status, dec = _timed(rvl_decode, words, out)
    if status:
        raise RuntimeError(f"RVL did not decode its own words (status {status})")
    return words.tobytes(), out.reshape(q.shape).astype(np.int64) * step, enc, dec


def _peer_zstd(ic, raw, e):
    q, step = _quantised(raw, e)
    data, enc = _timed(ic.zstd_encode, q.tobytes(), level=19)
    back, dec = _timed(ic.zstd_decode, data)
    return data, np.frombuffer(back, np.uint16).reshape(raw.shape).astype(np.int64) * step, enc, dec


#: name -> function(imagecodecs, raw uint16 frame, max error) -> (bytes, decoded, enc ms, dec ms).
#: For uint16 peers an invalid sample is 0, as the scanners write it.
PEERS = {"jpegls": _peer_jpegls, "lerc": _peer_lerc, "sz3": _peer_sz3, "zfp": _peer_zfp,
         "png": _peer_png, "png-1": _peer_png1, "zstd": _peer_zstd, "rvl": _peer_rvl,
         **{f"jpegxl-{effort}": _peer_jpegxl(effort) for effort in JPEGXL_EFFORTS}}


def peer_library():
    """imagecodecs, which runs the peers, or None when it is not installed."""
    try:
        import imagecodecs
    except ImportError:
        return None
    return imagecodecs


# --------------------------------------------------------------------------- the run

def _frame(path):
    """(grid, uint16 frame for the peers or None) of a file, a source's frame (with
    ``load()``), or a recording's frame (a ``(name, grid)`` pair)."""
    grid = path[1] if isinstance(path, tuple) else path.load() if hasattr(path, "load") else load_grid(path)
    z = grid.z_mm
    values = z[~np.isnan(z)]
    integral = values.size and np.all(values == np.rint(values)) and values.min() >= 1 and values.max() < 65536
    raw = np.where(np.isnan(z), 0, z).astype(np.uint16) if integral else None
    return grid, raw


def _row(path, codec, setting, nbytes, figures, encode_ms, decode_ms, bound_mm, samples, **extra):
    return {"file": str(path), "codec": codec, "setting": setting, "bytes": int(nbytes),
            "ratio": round(2 * samples / nbytes, 3), **{k: (round(v, 6) if isinstance(v, float) else v)
                                                        for k, v in figures.items()},
            "encode_ms": round(encode_ms, 2), "decode_ms": round(decode_ms, 2), "bound_mm": bound_mm, **extra}


def run_bench(files, max_errors=(0, 1, 2), paper_q=PAPER_Q, temporal=True, peers=True, progress=None):
    """Rows of figures, one per (file, codec, setting); see the module doc."""
    ic = peer_library() if peers else None
    rows = []
    sequence = []          # (path, grid) of frames for the temporal run, in order
    for index, item in enumerate(files):
        path = item[0] if isinstance(item, tuple) else item.name if hasattr(item, "load") else item
        try:
            grid, raw = _frame(item)
        except SurfpatchError as error:          # reported on its row; the other files go on
            rows.append({"file": str(path), "codec": "-", "setting": "-", "error": str(error)})
            continue
        z = grid.z_mm
        samples = z.size
        bounds = [(float(e), 0.0) for e in max_errors]
        if ZDEPTH_BOUND not in bounds:
            bounds.append(ZDEPTH_BOUND)
        for (e, r), (name, effort) in itertools.product(bounds, COMPACT_EFFORTS.items()):
            codec = CompactCodec(e, r, effort=effort)
            setting = f"e={e:g}" + (f" R={r:g}" if r else "")
            try:
                text, enc = _timed(codec.encode, grid)
            except SurfpatchError as error:      # lossless on a fractional grid, say
                rows.append({"file": str(path), "codec": name, "setting": setting, "error": str(error)})
                continue
            back, dec = _timed(codec.decode, text)
            rows.append(_row(path, name, setting, len(text), measure_decoded(z, back.z_mm), enc, dec, e, samples,
                             relative_error=r))
        for q in paper_q:
            codec = PaperCodec("dct", q)
            text, enc = _timed(codec.encode, grid, repeat=1)
            back, dec = _timed(codec.decode, text, repeat=1)
            rows.append(_row(path, "paper-dct", f"Q={q}", len(text), measure_decoded(z, back.z_mm), enc, dec, None, samples))
            codec = CompactCodec(transform="dct", q=q)
            text, enc = _timed(codec.encode, grid, repeat=1)
            back, dec = _timed(codec.decode, text, repeat=1)
            rows.append(_row(path, "compact-dct", f"Q={q}", len(text), measure_decoded(z, back.z_mm), enc, dec, None,
                             samples))
        if ic is not None and raw is not None:
            for name, peer in PEERS.items():
                for e in max_errors:
                    try:
                        data, back, enc, dec = peer(ic, raw, int(e))
                    except Exception as error:          # a peer that cannot do this setting
                        rows.append({"file": str(path), "codec": name, "setting": f"e={e:g}",
                                     "error": f"{type(error).__name__}: {error}"})
                        continue
                    back = np.where(np.asarray(back) > 0, np.asarray(back, np.float64), np.nan)
                    rows.append(_row(path, name, f"e={e:g}", len(data), measure_decoded(z, back), enc, dec, float(e),
                                     samples))
        sequence.append((path, grid))
        if progress:
            progress(f"bench: {index + 1}/{len(files)} {path}")
    if temporal:
        rows += _temporal_rows(sequence, max_errors)
    return rows


def _temporal_rows(sequence, max_errors):
    """Compact temporal frames over runs of consecutive frames of one scene."""
    from pathlib import Path
    rows = []
    groups = []
    for path, grid in sequence:
        # One scene's frames: same folder and shape, names that differ only in digits.
        key = (Path(path).parent, grid.shape, re.sub(r"\d+", "#", Path(path).name))
        if groups and groups[-1][0] == key:
            groups[-1][1].append((path, grid))
        else:
            groups.append((key, [(path, grid)]))
    for _, members in groups:
        if len(members) < 2:
            continue
        for e, r in [(float(e), 0.0) for e in max_errors] + [ZDEPTH_BOUND]:
            codec = CompactCodec(e, r)                  # its stream coders: delta frames against the last
            encoder, decoder = codec.stream_encoder(key_interval=len(members)), codec.stream_decoder()
            for path, grid in members:
                started = time.perf_counter()
                try:
                    text = encoder.encode(grid)
                except SurfpatchError as error:   # lossless on fractional frames: this bound is skipped
                    rows.append({"file": str(path), "codec": "compact-temporal", "setting": f"e={e:g}",
                                 "error": str(error)})
                    break
                enc = 1e3 * (time.perf_counter() - started)
                started = time.perf_counter()
                back = decoder.decode(text)
                dec = 1e3 * (time.perf_counter() - started)
                frame = "delta" if " frame=delta " in text.split("\n", 1)[0] else "key"
                setting = f"e={e:g}" + (f" R={r:g}" if r else "")
                rows.append(_row(path, "compact-temporal", setting, len(text), measure_decoded(grid.z_mm, back.z_mm),
                                 enc, dec, e, grid.z_mm.size, relative_error=r, frame=frame))
    return rows


def bar_table(rows, max_errors=(0, 1, 2)):
    """Per file and bound: compact's record against the smallest peer within the same
    measured max error, at any speed and among the fast ones (encoding the frame within
    :data:`FAST_FACTOR` times JPEG-LS's time at that bound), with the times."""
    table = []
    for path in dict.fromkeys(r["file"] for r in rows):
        mine = [r for r in rows if r["file"] == path and "bytes" in r]
        for e in max_errors:
            compact = [r for r in mine if r["codec"] == "compact" and r["bound_mm"] == float(e)
                       and not r.get("relative_error")]
            if compact:
                table.append(_bar_entry(path, e, compact[0], mine))
    return table


def _bar_entry(path, e, compact, mine):
    rivals = [r for r in mine if r["codec"] in PEERS and r["max_error_mm"] <= e + 1e-9]
    jpegls = [r["encode_ms"] for r in mine if r["codec"] == "jpegls" and r["setting"] == f"e={e:g}"]
    fast_ms = FAST_FACTOR * jpegls[0] if jpegls else float("inf")
    entry = {"file": path, "max_error_mm": e, "compact_bytes": compact["bytes"], "compact_ratio": compact["ratio"],
             "compact_encode_ms": compact["encode_ms"], "compact_decode_ms": compact["decode_ms"],
             "fast_encode_ms": round(fast_ms, 2) if jpegls else None}
    for key, pool in (("", rivals), ("fast_", [r for r in rivals if r["encode_ms"] <= fast_ms])):
        best = min(pool, key=lambda r: r["bytes"]) if pool else None
        entry.update({f"best_{key}peer": f"{best['codec']} {best['setting']}" if best else None,
                      f"{key}peer_bytes": best["bytes"] if best else None,
                      f"{key}peer_ratio": best["ratio"] if best else None,
                      f"{key}peer_encode_ms": best["encode_ms"] if best else None,
                      f"{key}peer_decode_ms": best["decode_ms"] if best else None,
                      # None: no peer to compare with (none ran, or none within the bound)
                      "compact_wins" + ("_fast" if key else ""): None if best is None else
                      compact["bytes"] <= best["bytes"]})
    return entry


def codec_styles(codecs, colours):
    """(colour, line style) per codec, no two alike: compact the black line, the others
    tab20's ten dark colours solid, then their light pairs dashed (the bench runs 17)."""
    palette = [colours[k] for k in (*range(0, 20, 2), *range(1, 20, 2))]
    others = [c for c in codecs if c != "compact"]
    return {"compact": ("black", "-"),
            **{codec: (palette[i % 20], "-" if i < 10 else "--") for i, codec in enumerate(others)}}


def plot_bench(rows, out_path):
    """Ratio against measured max error, one panel per frame, one line per codec."""
    matplotlib = import_extra("matplotlib", "report", "bench --plot", SurfpatchError)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pathlib import Path
    files = list(dict.fromkeys(r["file"] for r in rows if "bytes" in r))
    columns = min(4, len(files))
    lines = (len(files) + columns - 1) // columns
    figure, axes = plt.subplots(lines, columns, figsize=(4 * columns, 3.2 * lines), squeeze=False)
    codecs = list(dict.fromkeys(r["codec"] for r in rows if "bytes" in r and r["codec"] != "compact-temporal"))
    styles = codec_styles(codecs, plt.get_cmap("tab20").colors)
    for ax, path in zip(axes.ravel(), files):
        for codec in codecs:
            points = sorted((r["max_error_mm"], r["ratio"]) for r in rows
                            if r["file"] == path and r["codec"] == codec and "bytes" in r
                            and not r.get("relative_error"))
            if points:
                x, y = zip(*points)
                colour, style = styles[codec]
                ax.plot(np.maximum(x, 0.05), y, marker="o", ms=3, lw=2.2 if codec == "compact" else 1,
                        color=colour, linestyle=style, label=codec)
        ax.set_xscale("log")
        ax.set_title(Path(path).name[:34], fontsize=8)
        ax.set_xlabel("measured max error, mm (0 plotted at 0.05)", fontsize=7)
        ax.set_ylabel("ratio to raw uint16", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(files):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=6)
    figure.tight_layout()
    figure.savefig(out_path, dpi=110)
    plt.close(figure)
