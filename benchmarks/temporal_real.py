"""The temporal coder on consecutive frames: real pairs, and still scenes of the simulator.

    python -m benchmarks.temporal_real [--data ../shared/data] [--out results] [--frames 30]

For each sequence and each max error (0, 1, 2 mm) the compact temporal coder runs with
one key frame and the rest delta frames; every frame is also coded alone (the
key-frame-only record) and by JPEG XL lossless at efforts 2 and 7 on the frame
quantised with step 2e + 1, one thread.  Sequences:

* the Azure Kinect pairs in ../shared/data (Room0 -> Room1, Ceiling0 -> Ceiling1);
* still scenes from the simulator (tabletop, pinhole 640 x 480, fixed pose) with its
  structured-light and time-of-flight noise models, ``--frames`` frames each, rounded
  to integer mm as a scanner's uint16 frames are.

Writes results/temporal.json and results/temporal.md.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from surfpatch.bench import PEERS
from surfpatch.codec import CompactCodec, Grid, load_grid
from surfpatch.codec.compact import TemporalDecoder, TemporalEncoder

BOUNDS = (0, 1, 2)
EFFORTS = (2, 7)
PAIRS = (("Azure Kinect Room", ["TestVector0_Room0.png", "TestVector0_Room1.png"]),
         ("Azure Kinect Ceiling", ["TestVector1_Ceiling0.png", "TestVector1_Ceiling1.png"]))


def _jpegxl(raw, e, effort):
    """Bytes of `surfpatch bench`'s JPEG XL peer on the frame, its bound checked."""
    import imagecodecs
    data, back, _, _ = PEERS[f"jpegxl-{effort}"](imagecodecs, raw, e)
    valid = raw > 0
    assert np.abs(back[valid] - raw[valid]).max() <= e          # measured, not assumed
    return len(data)


def _raw(grid):
    """The uint16 frame of an integer-mm grid (0 = invalid), as a scanner writes it."""
    return np.where(np.isnan(grid.z_mm), 0, grid.z_mm).astype(np.uint16)


def run_sequence(name, grids):
    rows = []
    for e in BOUNDS:
        encoder, decoder = TemporalEncoder(float(e), key_interval=len(grids)), TemporalDecoder()
        for index, grid in enumerate(grids):
            started = time.perf_counter()
            text = encoder.encode(grid)
            encode_ms = 1e3 * (time.perf_counter() - started)
            back = decoder.decode(text)
            valid = ~np.isnan(grid.z_mm)
            assert np.array_equal(valid, ~np.isnan(back.z_mm))
            assert np.abs(back.z_mm[valid] - grid.z_mm[valid]).max() <= e + 1e-9
            intra = len(CompactCodec(float(e)).encode(grid))
            raw = _raw(grid)
            rows.append({"sequence": name, "frame": index, "max_error_mm": e, "bytes": len(text),
                         "type": "delta" if " frame=delta " in text.split("\n", 1)[0] else "key",
                         "intra_bytes": intra, "encode_ms": round(encode_ms, 2),
                         **{f"jpegxl{k}_bytes": _jpegxl(raw, e, k) for k in EFFORTS}})
    return rows


def simulated(sensor, frames):
    from surfpatch.simulators import build_simulator
    simulator = build_simulator("tabletop", "pinhole", sensor, pose="fixed", seed=3)
    grids = []
    for index in range(frames):
        depth = simulator.render(index).depth_mm
        grids.append(Grid(np.where(np.isnan(depth), np.nan, np.rint(depth)), 1.0, 1.0))
    return grids


def summary(rows):
    out = []
    for name in dict.fromkeys(r["sequence"] for r in rows):
        for e in BOUNDS:
            deltas = [r for r in rows if r["sequence"] == name and r["max_error_mm"] == e and r["frame"] > 0]
            if not deltas:
                continue
            out.append({"sequence": name, "max_error_mm": e, "frames": len(deltas) + 1,
                        "delta_frames": sum(r["type"] == "delta" for r in deltas),
                        "gain_vs_intra": [round(1 - r["bytes"] / r["intra_bytes"], 4) for r in deltas],
                        **{f"vs_jpegxl{k}": [round(r["bytes"] / r[f"jpegxl{k}_bytes"], 3) for r in deltas]
                           for k in EFFORTS}})
    return out


def _span(values, percent=False):
    """'low-high' of a list (one number when they agree), as percentages or ratios."""
    scale, digits = (100, 0) if percent else (1, 2)
    low, high = (round(min(values) * scale, digits), round(max(values) * scale, digits))
    unit = " %" if percent else ""
    if low == high:
        return f"{low:.{digits}f}{unit}"
    return f"{low:.{digits}f} to {high:.{digits}f}{unit}" if percent else f"{low:.{digits}f}-{high:.{digits}f}"


def report(rows, table):
    lines = ["# The temporal coder on consecutive frames", "",
             "Written by `benchmarks/temporal_real.py`. One key frame, then delta frames (`TemporalEncoder` with "
             "the key interval the sequence's length); each frame is also coded alone by compact and by JPEG XL "
             "lossless on the frame quantised with step 2e + 1 (efforts 2 and 7, one thread). Bytes are whole "
             "records, armour included. The bound and the exact mask are checked on every frame.", "",
             "| sequence | max error mm | frames (delta) | delta frame's gain vs key-only | delta / JPEG XL 2 "
             "| delta / JPEG XL 7 |", "|---|---|---|---|---|---|"]
    for t in table:
        lines.append(f"| {t['sequence']} | {t['max_error_mm']} | {t['frames']} ({t['delta_frames']}) | "
                     f"{_span(t['gain_vs_intra'], True)} | {_span(t['vs_jpegxl2'])} | {_span(t['vs_jpegxl7'])} |")
    lines += ["", "## Every frame", "", "| sequence | frame | max error mm | type | bytes | key-only bytes | "
              "JPEG XL 2 | JPEG XL 7 | encode ms |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['sequence']} | {r['frame']} | {r['max_error_mm']} | {r['type']} | {r['bytes']} | "
                     f"{r['intra_bytes']} | {r['jpegxl2_bytes']} | {r['jpegxl7_bytes']} | {r['encode_ms']} |")
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results"))
    parser.add_argument("--frames", type=int, default=30, help="frames of each simulated still scene")
    args = parser.parse_args()
    rows = []
    for name, files in PAIRS:
        paths = [Path(args.data) / "azure_kinect_zdepth" / f for f in files]
        if all(p.is_file() for p in paths):
            rows += run_sequence(name, [load_grid(p) for p in paths])
            print(f"{name}: done", file=sys.stderr)
    for sensor in ("structured-light", "tof"):
        rows += run_sequence(f"simulated still tabletop, {sensor}", simulated(sensor, args.frames))
        print(f"simulated {sensor}: done", file=sys.stderr)
    table = summary(rows)
    out = Path(args.out)
    (out / "temporal.json").write_text(json.dumps({"summary": table, "frames": rows}, indent=1) + "\n")
    (out / "temporal.md").write_text(report(rows, table))
    print(f"wrote {out}/temporal.json and temporal.md", file=sys.stderr)


if __name__ == "__main__":
    main()
