"""`surfpatch report`: the paper's experiments rerun on the user's data, as figures.

For every input the paper's sweep runs through the same :func:`surfpatch.codec.evaluate`
that `surfpatch eval` runs (meshes resampled as in section 2.1, with rows every
plane-spacing/(M+1) for the densified runs; depth frames and scans as they are), and
the report folder gets:

* ``rmse_vs_q.png``: mean RMSE against Q per transform, sparse and densified side by
  side (Fig. 13's layout), one line per densification method;
* ``rate_vs_q.png``: mean compression rate against Q vs OBJ and vs xyz text, sparse and
  densified (Fig. 14's layout);
* ``error_<input>_<transform>_q<Q>.png`` at Q = 100 and 50: the reconstructed surface
  shaded, and the signed error surface as a heat map in mm (Figs. 9-12);
* ``rate_distortion.png`` for the inputs that are integer-mm depth frames: record bytes
  against *measured* max error and RMSE for the compact profile, the paper profile and,
  when imagecodecs is installed, the peers of `surfpatch bench` (the same runs);
* ``results.json`` with every number plotted, and ``index.html``, a page with no
  network use that shows the figures (beside it) with a paragraph each and a table of
  this run's figures next to the paper's published ranges.

An input that cannot be read is reported and skipped; the others go on, and the
failures are listed at the end.  Plots use matplotlib's Agg backend (no display).
"""

import html
import json
import sys
import time
from pathlib import Path

import numpy as np

from surfpatch.codec import METHODS, PaperCodec, SurfpatchError, evaluate, is_mesh_path, load_dense
from surfpatch.base import import_extra

__all__ = ["run_report", "PAPER_RANGES"]

TRANSFORM_COLOURS = {"dft": "tab:blue", "dct": "tab:red", "dwt": "tab:green"}   # the paper's colours
METHOD_STYLES = {"laplace": "-", "cubic": "--", "directional": "-."}
ERROR_QUALITIES = (100, 50)
# The paper's published ranges (notes, last section), as (low, high) fractions.
PAPER_RANGES = {
    ("sparse", "obj"): {"dft": (0.90, 0.99), "dct": (0.90, 0.99), "dwt": (0.90, 0.99)},
    ("sparse", "xyz"): {"dft": (0.68, 0.98), "dct": (0.68, 0.98), "dwt": (0.68, 0.94)},
    ("dense", "obj"): {"dft": (0.975, 0.99), "dct": (0.975, 0.99), "dwt": (0.975, 0.99)},
    ("dense", "xyz"): {"dft": (0.91, 0.995), "dct": (0.91, 0.995), "dwt": (0.91, 0.985)},
}


class _Progress:
    """A one-line progress bar on a terminal, a line per tenth otherwise."""

    def __init__(self, total, enabled=True):
        self.total, self.done, self.enabled = max(1, total), 0, enabled
        self.tty = sys.stderr.isatty()
        self.started = time.monotonic()

    def step(self, label):
        self.done += 1
        if not self.enabled:
            return
        share = self.done / self.total
        if self.tty:
            bar = "#" * int(30 * share)
            print(f"\r[{bar:<30}] {self.done}/{self.total} {label[:40]:<40}", end="", file=sys.stderr, flush=True)
            if self.done == self.total:
                print(file=sys.stderr)
        elif self.done == self.total or self.done % max(1, self.total // 10) == 0:
            print(f"report: {self.done}/{self.total} runs ({time.monotonic() - self.started:.0f} s) {label}",
                  file=sys.stderr)


def _name(path, taken):
    stem = Path(path).stem.replace(" ", "_")
    name, n = stem, 2
    while name in taken:
        name, n = f"{stem}_{n}", n + 1
    taken.add(name)
    return name


def run_report(inputs, out_dir, qualities=(5, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100),
               transforms=("dft", "dct", "dwt"), densify_m=3, methods=METHODS,
               plane_spacing_mm=3.0, sample_spacing_mm=0.25, progress=True, bench=True, fusion=None):
    """Run the sweep and write the report into ``out_dir``; return results.json's content.
    ``fusion``: a fusion result file (``python -m benchmarks.fusion``) to draw beside it."""
    matplotlib = import_extra("matplotlib", "report", "the report", SurfpatchError)
    matplotlib.use("Agg")
    from surfpatch.fusion_report import fusion_figure, read_fusion
    fusion_rows = None if fusion is None else read_fusion(fusion)     # a bad file fails before the sweep

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"qualities": list(qualities), "transforms": list(transforms), "densify": densify_m,
                "methods": list(methods), "plane_spacing_mm": plane_spacing_mm,
                "sample_spacing_mm": sample_spacing_mm}
    runs_per_input = len(transforms) * len(qualities) * (1 + (len(methods) if densify_m else 0))
    bar = _Progress(runs_per_input * len(inputs), progress)
    rows, failures, described, names = [], [], [], set()
    for path in inputs:
        name = _name(path, names)
        try:
            sparse_source = load_dense(path, 0, plane_spacing_mm, sample_spacing_mm)
            dense_source = load_dense(path, densify_m, plane_spacing_mm, sample_spacing_mm) if densify_m else None
        except (SurfpatchError, OSError) as exc:
            failures.append({"input": str(path), "error": str(exc)})
            print(f"report: skipped: {exc}", file=sys.stderr)
            bar.total -= runs_per_input          # the count says what runs, not what was planned
            continue
        described.append({"name": name, "input": str(path), "shape": list(sparse_source.shape),
                          "valid_points": int(sparse_source.valid.sum()), "depth_frame": _is_depth_frame(path)})
        rows += _sweep(name, sparse_source, dense_source, settings, bar)
        for q in ERROR_QUALITIES:
            if q in qualities:
                for transform in transforms:
                    _error_figure(sparse_source, transform, q, name, out / f"error_{name}_{transform}_q{q}.png",
                                  height_up=is_mesh_path(path))

    results = {"settings": settings, "inputs": described, "failures": failures, "rows": rows,
               "means": _means(rows, transforms, qualities, densify_m, methods)}
    frames = [d["input"] for d in described if d["depth_frame"]]
    if bench and frames:
        from surfpatch.bench import peer_library, run_bench
        if progress:
            print(f"report: rate-distortion runs on {len(frames)} depth frame(s)", file=sys.stderr)
        results["rate_distortion"] = run_bench(frames, temporal=False, peers=True)
        results["rate_distortion_peers"] = peer_library() is not None
    figures = []
    if rows:
        figures.append(_rmse_figure(results, out / "rmse_vs_q.png"))
        figures.append(_rate_figure(results, out / "rate_vs_q.png"))
    if results.get("rate_distortion"):
        figures.append(_rate_distortion_figure(results, out / "rate_distortion.png"))
    if fusion_rows is not None:
        results["fusion"] = fusion_rows
        figures.append(fusion_figure(fusion_rows, out / "fusion.png"))
    (out / "results.json").write_text(json.dumps(_finite(results), indent=1, allow_nan=False) + "\n")
    _index_html(results, out)
    if failures:
        print(f"report: {len(failures)} input(s) failed: " + "; ".join(f["input"] for f in failures), file=sys.stderr)
    return results


def _sweep(name, sparse_source, dense_source, settings, bar):
    """The rows of one input: every transform at every Q, sparse and densified."""
    rows, densify_m = [], settings["densify"]
    for transform in settings["transforms"]:
        for q in settings["qualities"]:
            rows.append({"input": name, **evaluate(sparse_source, transform, q, 0)})
            bar.step(f"{name} {transform} Q={q}")
            for method in settings["methods"] if densify_m else ():
                rows.append({"input": name, **evaluate(dense_source, transform, q, densify_m, method)})
                bar.step(f"{name} {transform} Q={q} M={densify_m} {method}")
    return rows


def _is_depth_frame(path):
    """A 16-bit depth image (integer mm): the kind of input the depth codecs take."""
    return Path(path).suffix.lower() in (".png", ".tif", ".tiff")


RD_COLOURS = {"compact": "black", "compact-max": "dimgray", "compact-dct": "tab:gray", "paper-dct": "tab:red", "jpegls": "tab:blue",
              "lerc": "tab:orange", "sz3": "tab:green", "zfp": "tab:purple", "png": "tab:brown", "zstd": "tab:pink",
              "png-1": "rosybrown", "rvl": "tab:olive", "jpegxl-1": "paleturquoise", "jpegxl-2": "mediumturquoise",
              "jpegxl-3": "darkturquoise", "jpegxl-7": "teal"}


def _rate_distortion_figure(results, path):
    """Total record bytes over the depth frames against the worst measured max error and
    the mean RMSE, one line per codec through its settings."""
    import matplotlib.pyplot as plt
    runs = [r for r in results["rate_distortion"] if "bytes" in r and not r.get("relative_error")]
    frames = sorted({r["file"] for r in runs})
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for codec in dict.fromkeys(r["codec"] for r in runs):
        points = _codec_points(runs, codec, len(frames))
        if not points:
            continue
        style = dict(marker="o", ms=4, lw=2.4 if codec in ("compact", "compact-max") else 1.2, color=RD_COLOURS.get(codec),
                     label=codec)
        floor = 0.02                                # lossless (and near-lossless) runs sit at 0.02 mm on the log axis
        left.plot([max(p[0], floor) for p in points], [p[2] for p in points], **style)
        right.plot([max(p[1], floor) for p in points], [p[2] for p in points], **style)
    for ax, label in ((left, "worst measured max error over the frames, mm"), (right, "mean RMSE, mm")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label + " (below 0.02 drawn at 0.02)")
        ax.grid(True, which="both", alpha=0.3)
    left.set_ylabel("bytes, all frames together")
    left.legend(fontsize=7)
    fig.suptitle(f"Rate against distortion on {len(frames)} depth frame(s): compact and paper profiles"
                 + (" and the depth codecs" if results.get("rate_distortion_peers") else ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


def _codec_points(runs, codec, n_frames):
    """(worst max error, mean RMSE, total bytes) of each of a codec's settings that ran
    on every frame (a peer cannot run some settings on some frames), sorted."""
    points = []
    for setting in dict.fromkeys(r["setting"] for r in runs if r["codec"] == codec):
        group = [r for r in runs if r["codec"] == codec and r["setting"] == setting]
        if len(group) == n_frames:
            points.append((max(r["max_error_mm"] for r in group), float(np.mean([r["rmse_mm"] for r in group])),
                           sum(r["bytes"] for r in group)))
    return sorted(points)


def _finite(value):
    """results.json has no NaN: a figure with nothing to measure is null."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _mean(values):
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else None


def _means(rows, transforms, qualities, m, methods):
    """Means over inputs per (transform, Q, setting): what the line plots show."""
    means = {}
    for transform in transforms:
        for q in qualities:
            pick = [r for r in rows if r["transform"] == transform and r["q"] == q]
            sparse = [r for r in pick if r["densify"] == 0]
            entry = {"rmse_mm": _mean([r["rmse_mm"] for r in sparse]),
                     "rate_vs_obj": _mean([r["rate_vs_obj"] for r in sparse]),
                     "rate_vs_xyz": _mean([r["rate_vs_xyz"] for r in sparse])}
            for method in methods if m else ():
                dense = [r for r in pick if r["densify"] == m and r["method"] == method]
                entry[method] = {"dense_rmse_mm": _mean([r["dense_rmse_mm"] for r in dense]),
                                 "rate_vs_obj": _mean([r["rate_vs_obj"] for r in dense]),
                                 "rate_vs_xyz": _mean([r["rate_vs_xyz"] for r in dense])}
            means[f"{transform}/q{q}"] = entry
    return means


def _series(results, transform, getter):
    qualities = results["settings"]["qualities"]
    return qualities, [getter(results["means"][f"{transform}/q{q}"]) for q in qualities]


def _inputs_title(results):
    names = [d["name"] for d in results["inputs"]]
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


def _rmse_figure(results, path):
    import matplotlib.pyplot as plt
    settings = results["settings"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4), sharey=False)
    for transform in settings["transforms"]:
        q, y = _series(results, transform, lambda e: e["rmse_mm"])
        left.plot(q, y, "o-", color=TRANSFORM_COLOURS[transform], label=transform.upper())
        for method in settings["methods"] if settings["densify"] else ():
            q, y = _series(results, transform, lambda e: e[method]["dense_rmse_mm"])
            right.plot(q, y, "o" + METHOD_STYLES.get(method, ":"), color=TRANSFORM_COLOURS[transform],
                       label=f"{transform.upper()}, {method}")
    left.set_title("Sparse planes: decoded vs encoded")
    right.set_title(f"Densified (M = {settings['densify']}) vs dense grid")
    for ax in (left, right):
        ax.set_yscale("log")
    return _finish(fig, (left, right), "mean RMSE (mm)",
                   f"RMSE against Q, mean over {len(results['inputs'])} inputs ({_inputs_title(results)})", path)


def _finish(fig, axes, ylabel, title, path, legend_size=8):
    """Axis labels, grid, legends and title of a Q-sweep figure; save and close it."""
    import matplotlib.pyplot as plt
    for ax in axes:
        ax.set_xlabel("quality Q (% of coefficients kept)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:        # a panel with no line (no densified runs) has no legend
            ax.legend(fontsize=legend_size)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


def _rate_figure(results, path):
    import matplotlib.pyplot as plt
    settings = results["settings"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    method = settings["methods"][0] if settings["methods"] else None
    for transform in settings["transforms"]:
        colour = TRANSFORM_COLOURS[transform]
        for key, style, label in (("rate_vs_obj", "-", "vs OBJ"), ("rate_vs_xyz", "--", "vs xyz text")):
            q, y = _series(results, transform, lambda e: None if e[key] is None else 100 * e[key])
            left.plot(q, y, "o" + style, color=colour, label=f"{transform.upper()} {label}")
            if settings["densify"] and method:
                q, y = _series(results, transform,
                               lambda e: None if e[method][key] is None else 100 * e[method][key])
                right.plot(q, y, "o" + style, color=colour, label=f"{transform.upper()} {label}")
    left.set_title("Sparse mesh")
    right.set_title(f"Densified (M = {settings['densify']}, {method}), dense-mesh references")
    return _finish(fig, (left, right), "compression rate (%)",
                   f"Compression rate against Q, mean over {len(results['inputs'])} inputs", path, legend_size=7)


def _hillshade(z, k1, k2):
    """Lambertian shading of a height grid lit from the upper left (NaN stays NaN)."""
    filled = np.where(np.isnan(z), np.nanmean(z) if np.isfinite(z).any() else 0.0, z)
    dz_dy, dz_dx = np.gradient(filled, k1, k2)
    normal = np.stack([-dz_dx, -dz_dy, np.ones_like(z)])
    normal /= np.linalg.norm(normal, axis=0)
    light = np.array([-0.5, -0.5, 0.7])
    shade = np.clip(np.tensordot(light / np.linalg.norm(light), normal, axes=1), 0, 1)
    return np.where(np.isnan(z), np.nan, shade)


def _error_figure(sparse, transform, q, name, path, height_up):
    """The decoded surface shaded, and the signed error decoded - original in mm.

    A resampled mesh is a height field seen from +z, so y goes up; a depth frame is seen
    from its camera looking along +z, so its rows run down the picture as in the frame."""
    import matplotlib.pyplot as plt
    codec = PaperCodec(transform, q)
    decoded = codec.decode(codec.encode(sparse))
    error = decoded.z_mm - sparse.z_mm
    error[np.isnan(sparse.z_mm)] = np.nan
    origin = "lower" if height_up else "upper"
    height_mm = sparse.shape[0] * sparse.k1_mm
    extent = (0, sparse.shape[1] * sparse.k2_mm) + ((0, height_mm) if height_up else (height_mm, 0))
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    left.imshow(_hillshade(decoded.z_mm, decoded.k1_mm, decoded.k2_mm), cmap="gray", extent=extent,
                aspect="equal", interpolation="nearest", origin=origin)
    left.set_title(f"{name}: reconstructed surface, {transform.upper()} Q = {q}", fontsize=9)
    finite = np.abs(error[np.isfinite(error)])
    limit = float(np.percentile(finite, 99)) if finite.size else 1.0
    limit = limit if limit > 0 else 1e-3
    shown = right.imshow(error, cmap="RdBu_r", vmin=-limit, vmax=limit, extent=extent, aspect="equal",
                         interpolation="nearest", origin=origin)
    rmse = float(np.sqrt(np.mean(finite ** 2))) if finite.size else float("nan")
    right.set_title(f"signed error, RMSE {rmse:.3g} mm, max {finite.max() if finite.size else 0:.3g} mm "
                    "(scale: 99th pct.)", fontsize=9)
    fig.colorbar(shown, ax=right, label="decoded - input (mm)")
    for ax in (left, right):
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=60)
    plt.close(fig)


def _range_text(values):
    values = [v for v in values if v is not None]
    return f"{100 * min(values):.1f}-{100 * max(values):.1f} %" if values else "-"


def _paper_table(results):
    """Rows (mesh, figure, transform, this run, paper) of this run's ranges beside the paper's."""
    settings = results["settings"]
    rows = results["rows"]
    m = settings["densify"]
    method = settings["methods"][0] if settings["methods"] else None
    table = []
    for (kind, reference), by_transform in PAPER_RANGES.items():
        if kind == "dense" and not m:
            continue
        wanted = (lambda r: r["densify"] == 0) if kind == "sparse" else (
            lambda r: r["densify"] == m and r["method"] == method)
        for transform in settings["transforms"]:
            pick = [r for r in rows if r["transform"] == transform and wanted(r)]
            low, high = by_transform[transform]
            table.append((f"{'sparse mesh' if kind == 'sparse' else f'densified (M = {m}, {method})'}",
                          f"vs {'OBJ' if reference == 'obj' else 'xyz text'}", transform.upper(),
                          _range_text([r[f"rate_vs_{reference}"] for r in pick]),
                          f"{100 * low:.1f}-{100 * high:.1f} %"))
    return table + _rmse_rows(results)


def _rmse_rows(results):
    """The mean-RMSE rows of the comparison table: the paper says about 0.5 mm for Q >= 20."""
    settings, table = results["settings"], []
    rmse_q = [q for q in settings["qualities"] if q >= 20]
    for transform in settings["transforms"]:
        values = [results["means"][f"{transform}/q{q}"]["rmse_mm"] for q in rmse_q]
        values = [v for v in values if v is not None]
        table.append(("sparse mesh", "mean RMSE for Q >= 20", transform.upper(),
                      f"{min(values):.3g}-{max(values):.3g} mm" if values else "-", "about 0.5 mm"))
    return table


#: (image, title, paragraph) of each figure the page shows when it exists.
_SECTIONS = [
    ("rmse_vs_q.png", "RMSE against Q",
     "Mean RMSE over the inputs, in mm (log scale). Left: the decoded sparse planes against the planes that "
     "were encoded, the codec's own error. Right: the densified grid against the dense input, which adds the "
     "error of filling the rows between planes; solid lines are the Laplace fill (paper, section 2.5), dashed "
     "the 4-plane cubic the paper proposes as its improvement. Paper, Fig. 13."),
    ("rate_vs_q.png", "Compression rate against Q",
     "Mean compression rate 1 - record bytes / reference bytes, against a Wavefront OBJ of the reconstructed "
     "mesh (solid) and a plain x y z list of its vertices (dashed), both printed with the record's decimals. "
     "Right: the references are the densified mesh the receiver ends up with. Paper, Fig. 14."),
    ("rate_distortion.png", "Rate against distortion, beside the depth codecs",
     "On the inputs that are depth frames: the bytes of every codec's output, all frames together, against "
     "the worst max error (left) and the mean RMSE (right) measured by decoding, over the valid samples. "
     "compact is this project's error-bounded profile at max error 0, 1 and 2 mm (base-91 armour "
     "included) at its default effort, compact-max at --effort max; paper-dct the paper's records at "
     "Q = 100, 50, 20; compact-dct the paper's DCT with entropy-coded coefficients; the others are what "
     "`surfpatch bench` runs (JPEG-LS near-lossless, LERC, SZ3, zfp, PNG at levels 9 and 1, zstd, RVL and "
     "JPEG XL at efforts 1, 2, 3 and 7 on quantised values). Lower and further left is better."),
]


def _index_html(results, out):
    settings = results["settings"]
    m = settings["densify"]
    table = _paper_table(results)
    errors = sorted(p.name for p in out.glob("error_*.png"))
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>surfpatch report</title>"
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
             "img{max-width:100%;border:1px solid #ccc}table{border-collapse:collapse}"
             "td,th{border:1px solid #bbb;padding:3px 8px;text-align:left}</style></head><body>",
             "<h1>surfpatch report: the paper's experiments on this data</h1>",
             f"<p>Inputs: {html.escape(', '.join(d['name'] + ' (' + 'x'.join(map(str, d['shape'])) + ')' for d in results['inputs'])) or 'none'}. "
             f"Transforms {', '.join(t.upper() for t in settings['transforms'])}; Q = "
             f"{', '.join(map(str, settings['qualities']))}; densification M = {m} "
             f"({', '.join(settings['methods'])}). Every number is in <a href='results.json'>results.json</a>.</p>"]
    if results["failures"]:
        parts.append("<p><b>Inputs that could not be read:</b></p><ul>" + "".join(
            f"<li>{html.escape(f['input'])}: {html.escape(f['error'])}</li>" for f in results["failures"]) + "</ul>")
    for image, title, text in _SECTIONS:
        if (out / image).is_file():
            parts.append(f"<h2>{title}</h2><p>{text}</p><img src='{image}' alt='{title}'>")
    parts.append("<h2>This run beside the paper</h2><p>Ranges over all inputs and Q of this run, next to the "
                 "ranges the paper publishes for its 16 face models.</p><table><tr><th>mesh</th><th>figure</th>"
                 "<th>transform</th><th>this run</th><th>paper</th></tr>" + "".join(
                     "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in table)
                 + "</table>")
    if results.get("fusion"):
        from surfpatch.fusion_report import fusion_table
        parts.append("<h2>One scene from many frames: fusion against bits per frame</h2><p>The frames of a simulated "
                     "orbit fused into one TSDF surface (as <code>receiver --fuse tsdf</code>), raw and after a "
                     "compact record at each bound; the Chamfer distance and the F-scores at 2 and 5 mm are against "
                     "the scene's mesh, the dashed lines the raw frames'. From <code>python -m benchmarks.fusion"
                     "</code>'s results.</p><img src='fusion.png' alt='fusion against bits per frame'>")
        head = ("scene", "input", "KB/frame", "Chamfer mm", "F-score 2 mm", "F-score 5 mm", "F5 vs raw")
        cells = ["".join(f"<td>{html.escape(c)}</td>" for c in row) for row in fusion_table(results["fusion"])]
        parts.append("<table><tr>" + "".join(f"<th>{c}</th>" for c in head) + "</tr>"
                     + "".join(f"<tr>{row}</tr>" for row in cells) + "</table>")
    if errors:
        parts.append("<h2>Reconstructed surfaces and error surfaces</h2><p>For each input at Q = 100 and 50: left, "
                     "the decoded sparse surface, shaded; right, the signed error decoded - input in mm, red above "
                     "and blue below, the colour scale clipped at the 99th percentile of |error| so that a few "
                     "edge samples do not wash out the rest. Paper, Figs. 9-12.</p>")
        parts += [f"<h3>{html.escape(name[6:-4])}</h3><img src='{name}' alt='{html.escape(name)}'>" for name in errors]
    parts.append("</body></html>")
    (out / "index.html").write_text("\n".join(parts) + "\n")
