"""Encode and decode time of the compact profile against JPEG-LS, frame by frame.

    python -m benchmarks.compact_speed [--data ../shared/data] [--rounds 200] [--out results]

Timings on a shared VM swing by a factor of two from second to second (another
tenant on the same core), so one best-of-3 says little.  This script interleaves
the codecs: each round times one call of every (frame, codec) pair, in an order
shuffled round by round, so a slow second slows them all alike, and reports the median and the 10th and 90th
percentiles over the rounds, with the ratio of compact's median to JPEG-LS's at the
same bound in the same rounds (below 1: compact is faster), and format 2 (as
surfpatch 0.4 wrote it) in the same rounds beside format 3.  Two rows time the
temporal coders the daemons use, on a still scene and on a live one (``STREAMS``).
The swings are contention for the core, not time taken from it: thread CPU time
moves with wall time here.  One thread, one process (numba's kernels compiled
beforehand).  Writes results/compact_speed.{json,md}.
"""

import argparse
import json
import platform
import random
import sys
from pathlib import Path
from time import perf_counter

import numpy as np

from surfpatch.codec import Grid, load_grid
from surfpatch.codec.compact import TemporalDecoder, TemporalEncoder, decode_compact, encode_compact, warm_up

FRAMES = ["kinect_pcl/capture0001_depth_mm.png", "kinect_pcl/capture0003_depth_mm.png",
          "kinect_pcl/person_depth_mm.png", "kinect_pcl/frame_20121214T142255.814212_depth.tiff",
          "azure_kinect_zdepth/TestVector0_Room0.png", "azure_kinect_zdepth/TestVector1_Ceiling0.png"]
BOUNDS_MM = (0.0, 1.0)
#: Streams for the temporal coders (the daemons' default): one frame over and over
#: (a still scene: delta frames) and three consecutive frames in turn (a live Kinect
#: scene: its noise makes delta frames lose, so key frames with an occasional try).
STREAMS = {"still": ["kinect_pcl/capture0001_depth_mm.png"],
           "live": ["kinect_pcl/frame_20121214T142255.814212_depth.tiff",
                    "kinect_pcl/frame_20121214T142256.068683_depth.tiff",
                    "kinect_pcl/frame_20121214T142256.332395_depth.tiff"]}


def _codecs(grid, raw):
    """(name, encode, decode) of every codec timed on one frame.  Compact gets the
    uint16 frame, as the encoder daemon does and as JPEG-LS does here (the same
    record as the float grid's: ``test_compact.py`` checks it)."""
    import imagecodecs
    frame = depth_frame(grid)
    for e in BOUNDS_MM:
        record = encode_compact(frame, e)
        yield f"compact e={e:g}", (lambda e=e: encode_compact(frame, e)), (lambda r=record: decode_compact(r))
        # Format 2 as 0.4 wrote it, in the same rounds: what format 3 costs in time.
        old = encode_compact(frame, e, version=2)
        yield (f"compact format 2 e={e:g}", (lambda e=e: encode_compact(frame, e, version=2)),
               (lambda r=old: decode_compact(r)))
        data = imagecodecs.jpegls_encode(raw, level=int(e))
        yield (f"jpegls e={e:g}", (lambda e=e: imagecodecs.jpegls_encode(raw, level=int(e))),
               (lambda d=data: imagecodecs.jpegls_decode(d)))


def depth_frame(grid):
    """The uint16 frame of an integer-mm grid, as a depth camera's frames arrive."""
    return Grid.of_depth(np.where(np.isnan(grid.z_mm), 0, grid.z_mm).astype(np.uint16), grid.k1_mm, grid.k2_mm)


def _stream(grids, name):
    """(name, encode, decode) of a temporal encoder and decoder at 1 mm on a stream:
    each encode codes the next frame, each decode the record just made."""
    encoder, decoder, state = TemporalEncoder(1.0, key_interval=30), TemporalDecoder(), {"frame": 0}

    def encode():
        state["record"] = encoder.encode(grids[state["frame"] % len(grids)])
        state["frame"] += 1

    encode()
    decoder.decode(state["record"])
    return f"compact e=1 temporal, {name}", encode, (lambda: decoder.decode(state["record"]))


def _cases(data):
    """One case a (frame, codec) pair and a temporal stream, with its two calls."""
    cases = []
    for name in FRAMES:
        path = Path(data) / name
        if not path.is_file():
            sys.exit(f"{path}: missing frame")
        grid = load_grid(path)
        raw = np.where(np.isnan(grid.z_mm), 0, grid.z_mm).astype(np.uint16)
        for codec, encode, decode in _codecs(grid, raw):
            cases.append({"frame": name, "shape": "x".join(map(str, grid.shape)), "codec": codec,
                          "calls": (encode, decode), "ms": ([], [])})
    for stream, names in STREAMS.items():
        missing = [name for name in names if not (Path(data) / name).is_file()]
        if missing:
            sys.exit(f"{Path(data) / missing[0]}: missing frame")
        grids = [depth_frame(load_grid(Path(data) / name)) for name in names]
        codec, encode, decode = _stream(grids, stream)
        cases.append({"frame": names[0], "shape": "x".join(map(str, grids[0].shape)), "codec": codec,
                      "calls": (encode, decode), "ms": ([], [])})
    return cases


def measure(cases, rounds):
    """Time every call of every case, interleaved: each round runs every case once,
    in an order shuffled round by round.  In a fixed order a case that follows its
    own kind (format 3 after format 2, say) ran up to 10 % faster than one that
    follows another codec, whose code and tables the core has just loaded."""
    for case in cases:                       # first calls touch caches and buffers
        for call in case["calls"]:
            call()
    order = random.Random(15)
    for round_ in range(rounds):
        for case in order.sample(cases, len(cases)):
            for call, times in zip(case["calls"], case["ms"]):
                started = perf_counter()
                call()
                times.append(1e3 * (perf_counter() - started))
        print(f"round {round_ + 1}/{rounds}", file=sys.stderr, end="\r")
    print(file=sys.stderr)


def _rows(cases):
    """Median and 10th-90th percentiles per case, and compact's ratio to JPEG-LS."""
    rows = []
    for case in cases:
        row = {"frame": case["frame"], "shape": case["shape"], "codec": case["codec"]}
        for way, times in zip(("encode", "decode"), case["ms"]):
            for label, q in (("median", 50), ("p10", 10), ("p90", 90)):
                row[f"{way}_ms_{label}"] = round(float(np.percentile(np.array(times), q)), 2)
        rows.append(row)
    by_case = {(row["frame"], row["codec"]): row for row in rows}
    for row in rows:
        peer = by_case.get((row["frame"], row["codec"].split(" temporal")[0].replace(" format 2", "")
                            .replace("compact", "jpegls")))
        if row["codec"].startswith("compact") and peer:
            for way in ("encode", "decode"):
                row[f"{way}_vs_jpegls"] = round(row[f"{way}_ms_median"] / peer[f"{way}_ms_median"], 2)
    return rows


def _write(rows, rounds, out):
    out.mkdir(parents=True, exist_ok=True)
    meta = {"rounds": rounds, "machine": platform.processor() or platform.machine(),
            "python": platform.python_version()}
    (out / "compact_speed.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    lines = ["# Compact profile speed against JPEG-LS", "",
             f"`python -m benchmarks.compact_speed --rounds {rounds}`: {rounds} interleaved rounds in shuffled "
             "order, one thread; ms, median (10th-90th percentile); \"/ JPEG-LS\" is compact's median over "
             "JPEG-LS's at the same bound in the same rounds.", "",
             "| frame | shape | codec | encode ms | / JPEG-LS | decode ms | / JPEG-LS |",
             "|---|---|---|---|---|---|---|"]
    for row in rows:
        lines.append(f"| {Path(row['frame']).name} | {row['shape']} | {row['codec']} | "
                     f"{row['encode_ms_median']:.2f} ({row['encode_ms_p10']:.2f}-{row['encode_ms_p90']:.2f}) | "
                     f"{row.get('encode_vs_jpegls', '')} | "
                     f"{row['decode_ms_median']:.2f} ({row['decode_ms_p10']:.2f}-{row['decode_ms_p90']:.2f}) | "
                     f"{row.get('decode_vs_jpegls', '')} |")
    (out / "compact_speed.md").write_text("\n".join(lines) + "\n")
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    parser.add_argument("--rounds", type=int, default=200)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results"))
    args = parser.parse_args()
    warm_up()
    cases = _cases(args.data)
    measure(cases, args.rounds)
    print("\n".join(_write(_rows(cases), args.rounds, Path(args.out))))


if __name__ == "__main__":
    main()
