"""The three densifiers on every real input, and the directional fill's tuning by
leave-one-out.

    python -m benchmarks.densifiers          # writes results/densifiers.{json,md}

Each input is loaded as ``surfpatch report`` loads it (a mesh resampled with planes
3 mm apart and 0.75 mm dense rows, M = 3; a depth frame or scan as it is), its sparse
planes encoded by the paper codec at every transform and Q in ``--q``, decoded, and
densified by ``laplace``, ``cubic`` and ``directional``; the figure is the RMSE of the
densified grid against the dense input over the samples both have, which is what
``surfpatch eval`` and the report print (``codec.experiment.evaluate``).  The three
fill exactly the same samples (asserted here), so their RMSEs compare sample for sample.

Tuning: the directional fill's reach D and sharpness S are picked from ``GRID`` by
leave-one-out: for each input, the setting with the lowest mean error relative to the
better of Laplace and the cubic on the *other* inputs, then that setting's error on the
held-out one.  The shipped default (``DIRECTIONAL_REACH``, ``DIRECTIONAL_SHARPNESS``) is
the setting picked with every input in.
"""

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from surfpatch.codec import PaperCodec, densify, error_stats, load_dense, sparse_rows
from surfpatch.codec.densification import DIRECTIONAL_REACH, DIRECTIONAL_SHARPNESS

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
INPUTS = ([SHARED / "bunny_range" / f"bun{a:03d}.ply" for a in (0, 45, 90)] + [SHARED / "face_james" / "james.obj"]
          + [SHARED / "kinect_pcl" / n for n in ("frame_20121214T142255.814212_depth.tiff", "capture0001_depth_mm.png",
                                                  "person_depth_mm.png")]
          + [SHARED / "azure_kinect_zdepth" / n for n in ("TestVector0_Room0.png", "TestVector1_Ceiling0.png")])
GRID = [(reach, sharpness) for reach in (2, 3, 4) for sharpness in (2, 4)]
M = 3


def timings(decoded, rounds=7):
    """Median ms of one thread densifying ``decoded`` at M = 3, per method."""
    out = {}
    for method in ("laplace", "cubic", "directional"):
        densify(decoded, M, method)                     # compiled and warm
        samples = []
        for _ in range(rounds):
            start = time.thread_time()
            densify(decoded, M, method)
            samples.append(1e3 * (time.thread_time() - start))
        out[method] = statistics.median(samples)
    return out


def measure(paths, qualities, transforms):
    """({input: {"T/Q": {"laplace": rmse, "cubic": rmse, "D,S": rmse, ...}}}, {input: ms by method})"""
    table, speed = {}, {}
    for path in paths:
        dense = load_dense(path, M, 3.0, 0.25)
        sparse = sparse_rows(dense, M)
        rows = table[path.stem] = {}
        for transform in transforms:
            for q in qualities:
                codec = PaperCodec(transform, q)
                decoded = codec.decode(codec.encode(sparse), origin_mm=sparse.origin_mm, pose=sparse.pose)
                laplace = densify(decoded, M, "laplace")
                reference = dense.z_mm[:laplace.shape[0]]
                fills = {"laplace": laplace, "cubic": densify(decoded, M, "cubic")}
                for reach, sharpness in GRID:
                    fills[f"{reach},{sharpness}"] = densify(decoded, M, "directional", reach=reach, sharpness=sharpness)
                holes = np.isnan(laplace.z_mm)
                for name, grid in fills.items():
                    if not np.array_equal(np.isnan(grid.z_mm), holes):
                        raise AssertionError(f"{path.name}: {name} fills other samples than laplace")
                rows[f"{transform}/{q}"] = {name: error_stats(reference, grid)["rmse_mm"]
                                            for name, grid in fills.items()}
        speed[path.stem] = {"shape": list(decoded.shape), **timings(decoded)}
        print(f"{path.stem}: done", flush=True)
    return table, speed


def relative(cell, setting):
    """A setting's error over the better of the paper's two fills (below 1: better than both)."""
    return cell[setting] / min(cell["laplace"], cell["cubic"])


def pick(table, names):
    scores = {f"{r},{s}": np.mean([relative(cell, f"{r},{s}") for n in names for cell in table[n].values()])
              for r, s in GRID}
    return min(scores, key=scores.get)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--q", default="20,50,100", help="qualities (default 20,50,100)")
    parser.add_argument("--transforms", default="dft,dct,dwt")
    parser.add_argument("--out", default=str(ROOT / "results"))
    args = parser.parse_args(argv)
    paths = [p for p in INPUTS if p.exists()]
    if not paths:
        raise SystemExit(f"densifiers: no input found under {SHARED}")
    start = time.perf_counter()
    table, speed = measure(paths, [int(q) for q in args.q.split(",")], args.transforms.split(","))
    names = list(table)
    everyone = pick(table, names)
    shipped = f"{DIRECTIONAL_REACH},{DIRECTIONAL_SHARPNESS}"
    held_out = {}
    for name in names:
        chosen = pick(table, [n for n in names if n != name])
        cells = table[name].values()
        held_out[name] = {"chosen": chosen,
                          "vs_best_paper": [relative(c, chosen) - 1 for c in cells],
                          "vs_laplace": [c[chosen] / c["laplace"] - 1 for c in cells],
                          "vs_cubic": [c[chosen] / c["cubic"] - 1 for c in cells]}
    result = {"inputs": [str(p.relative_to(SHARED)) for p in paths], "m": M, "grid": GRID, "table": table,
              "picked_with_all": everyone, "shipped": shipped, "leave_one_out": held_out, "densify_ms": speed,
              "seconds": time.perf_counter() - start}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "densifiers.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "densifiers.md").write_text(markdown(result))
    print((out / "densifiers.md").read_text())


def _range(values):
    low, high = 100 * min(values), 100 * max(values)
    return f"{low:+.1f} %" if abs(high - low) < 0.05 else f"{low:+.1f} to {high:+.1f} %"


def markdown(result):
    table, shipped = result["table"], result["shipped"]
    lines = ["# Densifiers on the real inputs", "",
             "`python -m benchmarks.densifiers`: RMSE (mm) of the densified grid against the dense input, M = 3, "
             "the paper codec at DFT, DCT and DWT; every fill has exactly Laplace's samples. Directional at "
             f"D,S = {shipped} (the shipped default).", "",
             "| input | T/Q | laplace | cubic | directional | vs the better of the two |", "|---|---|---|---|---|---|"]
    wins = losses = 0
    for name, cells in table.items():
        for key, cell in cells.items():
            rel = relative(cell, shipped) - 1
            wins, losses = wins + (rel < 0), losses + (rel >= 0)
            lines.append(f"| {name} | {key} | {cell['laplace']:.3f} | {cell['cubic']:.3f} | {cell[shipped]:.3f} | "
                         f"{100 * rel:+.1f} % |")
    lines += ["", f"Directional is below both paper fills in {wins} of {wins + losses} cells.", "",
              "## Leave-one-out", "",
              f"D,S picked from {', '.join(f'{r},{s}' for r, s in result['grid'])} on the other inputs, then "
              f"measured on the held-out one. With every input in, the pick is {result['picked_with_all']}.", "",
              "| held out | picked | vs laplace | vs cubic | vs the better |", "|---|---|---|---|---|"]
    for name, entry in result["leave_one_out"].items():
        lines.append(f"| {name} | {entry['chosen']} | {_range(entry['vs_laplace'])} | {_range(entry['vs_cubic'])} | "
                     f"{_range(entry['vs_best_paper'])} |")
    lines += ["", "## Time", "", "Median CPU ms of one thread densifying the decoded planes (the input's last "
              "transform at its last Q) at M = 3, 7 rounds; the directional fill reads 2 x 9 lines a new sample.", "",
              "| input | planes | laplace | cubic | directional |", "|---|---|---:|---:|---:|"]
    for name, entry in result["densify_ms"].items():
        lines.append(f"| {name} | {entry['shape'][0]} x {entry['shape'][1]} | {entry['laplace']:.1f} | "
                     f"{entry['cubic']:.1f} | {entry['directional']:.1f} |")
    lines += ["", f"{len(result['inputs'])} inputs in {result['seconds']:.0f} s, on {os.cpu_count()} cores.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
