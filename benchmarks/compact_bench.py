"""The compact profile against the depth codecs on every real frame in ../shared/data.

    python -m benchmarks.compact_bench [--data ../shared/data] [--out results]

Writes results/compact_bench.json (every run), results/compact_bench.md (the bar per
frame and bound, the Zdepth check, speed) and results/compact_bench.png.  The same
runs as `surfpatch bench FILES --plot ...`.
"""

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from surfpatch.bench import JPEGXL_EFFORTS as EFFORTS
from surfpatch.bench import ZDEPTH_BOUND, bar_table, plot_bench, run_bench

FRAMES = ["kinect_pcl/capture0001_depth_mm.png", "kinect_pcl/capture0002_depth_mm.png",
          "kinect_pcl/capture0003_depth_mm.png", "kinect_pcl/capture0004_depth_mm.png",
          "kinect_pcl/capture0005_depth_mm.png", "kinect_pcl/person_depth_mm.png",
          "kinect_pcl/frame_20121214T142255.814212_depth.tiff", "kinect_pcl/frame_20121214T142256.068683_depth.tiff",
          "kinect_pcl/frame_20121214T142256.332395_depth.tiff",
          "azure_kinect_zdepth/TestVector0_Room0.png", "azure_kinect_zdepth/TestVector0_Room1.png",
          "azure_kinect_zdepth/TestVector1_Ceiling0.png", "azure_kinect_zdepth/TestVector1_Ceiling1.png"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results"))
    args = parser.parse_args()
    files = [Path(args.data) / name for name in FRAMES]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        sys.exit(f"missing frames: {', '.join(missing)}")
    started = time.perf_counter()
    rows = run_bench([str(f) for f in files], progress=lambda text: print(text, file=sys.stderr))
    elapsed = time.perf_counter() - started
    for row in rows:
        row["file"] = str(Path(row["file"]).relative_to(args.data))
    table = bar_table(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = f"{platform.processor() or platform.machine()}, Python {platform.python_version()}"
    (out / "compact_bench.json").write_text(json.dumps({"machine": machine, "elapsed_s": round(elapsed, 1),
                                                        "runs": rows, "bar": table}, indent=1) + "\n")
    plot_bench(rows, out / "compact_bench.png")
    (out / "compact_bench.md").write_text(report(rows, table, machine))
    print(f"wrote {out}/compact_bench.{{json,md,png}} in {elapsed:.0f} s", file=sys.stderr)


def _bar_lines(table):
    lines = ["## The bar: compact against the smallest peer within the same measured max error", "",
             "Against every peer at any speed, and against the *fast* ones: those that encode the frame within "
             "1.5 x JPEG-LS's time at that bound (the speed class the compact default is held to). Times are "
             "best of 3 calls, one thread, in ms.", "",
             "| frame | max error mm | compact ratio | enc / dec ms | best peer | ratio | enc / dec ms | compact / peer "
             "| best fast peer | ratio | enc / dec ms | compact / fast peer |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in table:
        cells = []
        for key in ("", "fast_"):
            if t[key + "peer_bytes"]:
                cells.append(f"{t['best_' + key + 'peer']} | {t[key + 'peer_ratio']:.2f} | "
                             f"{t[key + 'peer_encode_ms']:.1f} / {t[key + 'peer_decode_ms']:.1f} | "
                             f"{t['compact_bytes'] / t[key + 'peer_bytes']:.2f}")
            else:
                cells.append("- | - | - | -")
        lines.append(f"| {t['file']} | {t['max_error_mm']:g} | {t['compact_ratio']:.2f} | "
                     f"{t['compact_encode_ms']:.1f} / {t['compact_decode_ms']:.1f} | {cells[0]} | {cells[1]} |")
    compared = [t for t in table if t["compact_wins"] is not None]        # cases with a peer to compare with
    fast = [t for t in table if t["compact_wins_fast"] is not None]
    wins, fast_wins = sum(t["compact_wins"] for t in compared), sum(t["compact_wins_fast"] for t in fast)
    return lines + ["", f"Compact is no larger than the best peer in **{wins} of {len(compared)}** cases, and no "
                        f"larger than the best fast peer in **{fast_wins} of {len(fast)}**.", ""]


def _jpegxl_lines(rows, table):
    lines = ["## JPEG XL, effort by effort (lossless on the frame quantised with step 2e + 1)", "",
             "Compact at its default effort (fast) and at `--effort max`, against JPEG XL at each effort; the "
             "targets of each effort are checked in `effort_targets.md`.", "",
             "| frame | max error mm | compact bytes (enc ms) | compact max bytes (enc ms) | "
             + " | ".join(f"JPEG XL {k} bytes (enc ms)" for k in EFFORTS) + " |",
             "|---|---|---|---|" + "---|" * len(EFFORTS)]
    for t in table:
        runs = {r["codec"]: r for r in rows if r["file"] == t["file"] and r["setting"] == f"e={t['max_error_mm']:g}"
                and "bytes" in r}
        cells = [f"{runs[name]['bytes']} ({runs[name]['encode_ms']:.0f})" if name in runs else "-"
                 for name in ["compact", "compact-max"] + [f"jpegxl-{k}" for k in EFFORTS]]
        lines.append(f"| {t['file']} | {t['max_error_mm']:g} | " + " | ".join(cells) + " |")
    return lines


def report(rows, table, machine):
    lines = ["# Compact profile against the depth codecs", "",
             "Written by `benchmarks/compact_bench.py` (the runs of `surfpatch bench`) on every real frame in "
             f"`../shared/data`; {machine}, one process, one core per codec call. Sizes count every byte a codec "
             "emits; the compact record's include its header line and base-91 armour. Ratios are to the raw uint16 "
             "frame. Errors are measured by decoding, over the input's valid samples; *mask* says whether the "
             "validity mask came back exactly.", ""]
    lines += _bar_lines(table) + _jpegxl_lines(rows, table)
    lines += ["",
              "## Zdepth's bar: max error 1 mm + 0.25 % of depth on its own test vectors", "",
              "| frame | compact ratio | max error mm | RMSE mm | ≥ 7.8:1 |", "|---|---|---|---|---|"]
    for r in rows:
        if r["codec"] == "compact" and r.get("relative_error") == ZDEPTH_BOUND[1] and "azure" in r["file"]:
            lines.append(f"| {r['file']} | {r['ratio']:.2f} | {r['max_error_mm']:.3g} | {r['rmse_mm']:.3g} | "
                         f"{'yes' if r['ratio'] >= 7.8 else 'NO'} |")
    lines += ["", "## Temporal frames (consecutive frames of one scene, key frame first)", "",
              "| frame | bound | frame type | ratio | intra ratio |", "|---|---|---|---|---|"]
    intra = {(r["file"], r["setting"]): r["ratio"] for r in rows if r["codec"] == "compact"}
    for r in rows:
        if r["codec"] == "compact-temporal":
            lines.append(f"| {r['file']} | {r['setting']} | {r['frame']} | {r['ratio']:.2f} | "
                         f"{intra.get((r['file'], r['setting']), float('nan')):.2f} |")
    lines += ["", "## Speed (best of 3 calls, ms)", "",
              "| frame | codec | setting | encode | decode |", "|---|---|---|---|---|"]
    for r in rows:
        timed = ("compact", "compact-max", "jpegls", "jpegxl-2", "rvl", "png-1")
        if "bytes" in r and r["codec"] in timed and r["setting"] in ("e=0", "e=1"):
            lines.append(f"| {r['file']} | {r['codec']} | {r['setting']} | {r['encode_ms']:.1f} | "
                         f"{r['decode_ms']:.1f} |")
    lines += ["", "## Every run", "", "| frame | codec | setting | bytes | ratio | max error mm | RMSE mm | mask |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "bytes" not in r:
            lines.append(f"| {r['file']} | {r['codec']} | {r['setting']} | failed: {r['error']} | | | | |")
            continue
        lines.append(f"| {r['file']} | {r['codec']} | {r['setting']} | {r['bytes']} | {r['ratio']:.2f} | "
                     f"{r['max_error_mm']:.3g} | {r['rmse_mm']:.3g} | {'yes' if r['mask_exact'] else 'no'} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
