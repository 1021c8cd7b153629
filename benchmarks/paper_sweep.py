"""The paper's sweep over the real inputs in ../shared/data: every transform at several
Q, sparse (M = 0) and densified (M = 3, Laplace and cubic), through the same
``evaluate`` that ``surfpatch eval`` runs.

    python -m benchmarks.paper_sweep [--data DIR] [--out results/paper_sweep]

Writes ``<out>.json`` (every figure) and ``<out>.md`` (tables).  Progress goes to stderr.
"""

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from surfpatch.codec import evaluate, load_dense

INPUTS = [
    # (name, path under the data folder, loader options)
    ("bun000", "bunny_range/bun000.ply", {}),
    ("bun045", "bunny_range/bun045.ply", {}),
    ("bun090", "bunny_range/bun090.ply", {}),
    ("james", "face_james/james.obj", {"plane_spacing_mm": 3.0, "sample_spacing_mm": 0.25}),
    ("kinect", "kinect_pcl/frame_20121214T142255.814212_depth.tiff", {}),
    ("azure_room0", "azure_kinect_zdepth/TestVector0_Room0.png", {}),
]
TRANSFORMS = ("dft", "dct", "dwt")
QUALITIES = (5, 10, 20, 50, 100)
SETTINGS = ((0, "laplace"), (3, "laplace"), (3, "cubic"))


def run(data, quiet=False):
    rows = []
    for name, relative, options in INPUTS:
        path = data / relative
        if not path.is_file():
            print(f"skip {name}: {path} not found", file=sys.stderr)
            continue
        grids = {m: load_dense(path, m, **options) for m in {m for m, _ in SETTINGS}}
        for m, method in SETTINGS:
            for transform in TRANSFORMS:
                for q in QUALITIES:
                    result = evaluate(grids[m], transform, q, m, method)
                    rows.append({"input": name, **result})
            if not quiet:
                print(f"{name}: M={m} {method} done", file=sys.stderr)
    return rows


def _fmt(value, digits=3):
    return "-" if value is None else f"{value:.{digits}f}"


def summary(rows):
    """One line per input, transform and Q: sparse figures beside the densified ones."""
    index = {(r["input"], r["transform"], r["q"], r["densify"], r["method"]): r for r in rows}
    out = ["| input | T | Q | bytes | RMSE mm | max mm | vs OBJ | vs xyz | M=3 bytes | dense RMSE laplace | "
           "dense RMSE cubic | M=3 vs OBJ | M=3 vs xyz |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (name, transform, q, m, _), r in index.items():
        if m != 0:
            continue
        lap = index.get((name, transform, q, 3, "laplace"))
        cub = index.get((name, transform, q, 3, "cubic"))
        if lap is None or cub is None:
            continue
        out.append(f"| {name} | {transform} | {q} | {r['bytes']} | {_fmt(r['rmse_mm'])} | {_fmt(r['max_abs_mm'], 1)} | "
                   f"{100 * r['rate_vs_obj']:.1f} % | {100 * r['rate_vs_xyz']:.1f} % | {lap['bytes']} | "
                   f"{_fmt(lap['dense_rmse_mm'])} | {_fmt(cub['dense_rmse_mm'])} | "
                   f"{100 * lap['rate_vs_obj']:.1f} % | {100 * lap['rate_vs_xyz']:.1f} % |")
    return "\n".join(out) + "\n"


def markdown(rows):
    out = ["## Summary\n", summary(rows), "## Full tables"]
    for (m, method) in SETTINGS:
        title = "sparse mesh (no densification)" if m == 0 else f"densified, M = {m}, {method}"
        out.append(f"\n### {title}\n")
        if m == 0:
            out.append("| input | transform | Q | bytes | RMSE mm | max mm | rate vs OBJ | rate vs xyz | enc ms | dec ms |")
            out.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        else:
            out.append("| input | transform | Q | bytes | sparse RMSE mm | dense RMSE mm | dense max mm | "
                       "rate vs OBJ | rate vs xyz | densify ms |")
            out.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            if r["densify"] != m or (m and r["method"] != method):
                continue
            if m == 0:
                out.append(f"| {r['input']} | {r['transform']} | {r['q']} | {r['bytes']} | {_fmt(r['rmse_mm'])} | "
                           f"{_fmt(r['max_abs_mm'])} | {100 * r['rate_vs_obj']:.1f} % | {100 * r['rate_vs_xyz']:.1f} % | "
                           f"{r['encode_ms']:.0f} | {r['decode_ms']:.0f} |")
            else:
                out.append(f"| {r['input']} | {r['transform']} | {r['q']} | {r['bytes']} | {_fmt(r['rmse_mm'])} | "
                           f"{_fmt(r['dense_rmse_mm'])} | {_fmt(r['dense_max_abs_mm'])} | "
                           f"{100 * r['rate_vs_obj']:.1f} % | {100 * r['rate_vs_xyz']:.1f} % | {r['densify_ms']:.0f} |")
    return "\n".join(out) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    root = Path(__file__).resolve().parent.parent
    parser.add_argument("--data", type=Path, default=root.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=root / "results" / "paper_sweep")
    args = parser.parse_args(argv)
    started = time.time()
    rows = run(args.data)
    meta = {"machine": platform.platform(), "python": platform.python_version(), "numpy": np.__version__,
            "seconds": round(time.time() - started, 1)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{args.out}.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    Path(f"{args.out}.md").write_text(markdown(rows))
    print(f"wrote {args.out}.json and {args.out}.md ({len(rows)} runs, {meta['seconds']} s)", file=sys.stderr)


if __name__ == "__main__":
    main()
