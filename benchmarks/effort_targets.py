"""Issue 15's targets for each compact effort, on every real frame at 0, 1 and 2 mm.

    python -m benchmarks.effort_targets [--data ../shared/data] [--rounds 30] [--out results]

The targets, armour included:

* ``--effort fast`` (the default): encode and decode each within 1.5 x JPEG-LS's
  time at the same bound, measured in the same interleaved rounds, and a record
  no larger than JPEG XL effort 2's;
* ``--effort max``: encode within 100 ms a frame, decode real-time, and a record no
  larger than JPEG XL effort 7's.

JPEG XL is lossless (one thread) on the frame quantised with step 2e + 1, as in
``surfpatch bench``; JPEG-LS is its own near-lossless mode at e.  Times are medians
over the rounds, which interleave every (frame, bound, codec) call in a shuffled
order as ``compact_speed.py`` does, so a noisy second slows all codecs alike; JPEG XL effort 7
is too slow to interleave and is timed once.  Compact is handed the uint16 frame, as
the encoder daemon gets it off the wire and as JPEG-LS gets it here (it makes the same
bytes as the float grid a file loads to: ``test_compact.py`` checks it).  Every record and peer output is
decoded and checked: the bound on every valid sample, the mask exact.  Writes
results/effort_targets.{json,md,png}.
"""

import argparse
import json
import platform
import sys
from pathlib import Path
from time import perf_counter

import numpy as np
from .compact_bench import FRAMES
from .compact_speed import depth_frame, measure

from surfpatch.bench import jpegxl_calls, measure_decoded
from surfpatch.codec import load_grid
from surfpatch.codec.compact import decode_compact, encode_compact, warm_up

BOUNDS_MM = (0, 1, 2)
FAST_FACTOR = 1.5
MAX_ENCODE_MS = 100.0


def _check(decoded_mm, grid, e, what):
    figures = measure_decoded(grid.z_mm, decoded_mm)
    if not figures["mask_exact"]:
        sys.exit(f"{what}: the mask did not come back exactly")
    if figures["max_error_mm"] > e:
        sys.exit(f"{what}: the bound {e} mm does not hold")


def _jxl(ic, raw, e, effort):
    """(bytes, encode call, decode call, decoded mm with NaN) of ``surfpatch bench``'s
    JPEG XL peer at ``effort``."""
    encode, decode, step = jpegxl_calls(ic, raw, e, effort)
    data = encode()
    back = np.asarray(decode(data)).astype(np.float64) * step
    return data, encode, (lambda: decode(data)), np.where(back > 0, back, np.nan)


def _cases(data_folder):
    """The timed cases (two calls each) and the sizes of every (frame, bound)."""
    import imagecodecs as ic
    cases, pairs = [], []
    for name in FRAMES:
        path = Path(data_folder) / name
        if not path.is_file():
            sys.exit(f"{path}: missing frame")
        grid = load_grid(path)
        frame = depth_frame(grid)
        raw = frame.depth_mm
        for e in BOUNDS_MM:
            pair = {"frame": name, "max_error_mm": e, "bytes": {}, "ms": {}}
            for effort in ("fast", "max"):
                record = encode_compact(frame, e, effort=effort)
                if record != encode_compact(grid, e, effort=effort):
                    sys.exit(f"{name} e={e} {effort}: the uint16 frame and the float grid code differently")
                _check(decode_compact(record).z_mm, grid, e, f"{name} e={e} {effort}")
                pair["bytes"][f"compact-{effort}"] = len(record)
                cases.append((pair, f"compact-{effort}", (lambda g=frame, e=e, f=effort: encode_compact(g, e, effort=f),
                                                          lambda r=record: decode_compact(r))))
            jpegls = ic.jpegls_encode(raw, level=e)
            cases.append((pair, "jpegls", (lambda raw=raw, e=e: ic.jpegls_encode(raw, level=e),
                                           lambda d=jpegls: ic.jpegls_decode(d))))
            data, encode, decode, back = _jxl(ic, raw, e, 2)
            _check(back, grid, e, f"{name} e={e} JPEG XL 2")
            pair["bytes"]["jpegxl-2"] = len(data)
            cases.append((pair, "jpegxl-2", (encode, decode)))
            started = perf_counter()
            data, _, decode, back = _jxl(ic, raw, e, 7)
            pair["ms"]["jpegxl-7"] = {"encode": round(1e3 * (perf_counter() - started), 1)}
            _check(back, grid, e, f"{name} e={e} JPEG XL 7")
            pair["bytes"]["jpegxl-7"] = len(data)
            pairs.append(pair)
        print(f"sizes: {name}", file=sys.stderr)
    return cases, pairs


def _summarise(cases, pairs):
    """The pairs with their median times and every ratio against the targets;
    ``cases`` are (pair, codec, calls, (encode times, decode times))."""
    for pair, codec, _, times in cases:
        pair["ms"][codec] = {way: round(float(np.median(t)), 2) for way, t in zip(("encode", "decode"), times)}
        pair["ms"][codec]["encode_p90"] = round(float(np.percentile(times[0], 90)), 2)
    for pair in pairs:
        b, ms = pair["bytes"], pair["ms"]
        pair["fast_vs_jpegxl2"] = round(b["compact-fast"] / b["jpegxl-2"], 3)
        pair["max_vs_jpegxl7"] = round(b["compact-max"] / b["jpegxl-7"], 3)
        pair["max_vs_jpegxl2"] = round(b["compact-max"] / b["jpegxl-2"], 3)
        for way in ("encode", "decode"):
            for effort in ("fast", "max"):
                pair[f"{effort}_{way}_vs_jpegls"] = round(ms[f"compact-{effort}"][way] / ms["jpegls"][way], 2)
        # Sizes compared in bytes, not by the rounded ratios: 6 bytes in 42,000 round to 1.000.
        pair["fast_no_larger_than_jpegxl2"] = b["compact-fast"] <= b["jpegxl-2"]
        pair["max_no_larger_than_jpegxl2"] = b["compact-max"] <= b["jpegxl-2"]
        pair["max_no_larger_than_jpegxl7"] = b["compact-max"] <= b["jpegxl-7"]
        pair["fast_met"] = bool(pair["fast_no_larger_than_jpegxl2"] and pair["fast_encode_vs_jpegls"] <= FAST_FACTOR
                                and pair["fast_decode_vs_jpegls"] <= FAST_FACTOR)
        pair["max_met"] = bool(pair["max_no_larger_than_jpegxl7"] and ms["compact-max"]["encode"] <= MAX_ENCODE_MS)
    return pairs


def _lines(pairs, rounds, machine):
    n = len(pairs)
    count = lambda key: sum(key(p) for p in pairs)                                         # noqa: E731
    worst = lambda key: max(p[key] for p in pairs)                                         # noqa: E731
    lines = ["# Compact efforts against their targets (issue 15)", "",
             f"Written by `python -m benchmarks.effort_targets --rounds {rounds}` on every real frame in "
             f"`../shared/data` at 0, 1 and 2 mm; {machine}, one thread. Sizes are whole records (header line and "
             "base-91 armour included) and JPEG XL's and JPEG-LS's output; times are medians over interleaved "
             "rounds (JPEG XL 7: one call). Every output was decoded and checked: bound held, mask exact.", "",
             "## Summary", "",
             "| target | met | closest / worst |", "|---|---|---|",
             f"| fast record <= JPEG XL 2 | {count(lambda p: p['fast_no_larger_than_jpegxl2'])} of {n} | worst "
             f"{worst('fast_vs_jpegxl2'):.3f} x |",
             f"| fast encode <= 1.5 x JPEG-LS | {count(lambda p: p['fast_encode_vs_jpegls'] <= FAST_FACTOR)} of {n} "
             f"| worst {worst('fast_encode_vs_jpegls'):.2f} x |",
             f"| fast decode <= 1.5 x JPEG-LS | {count(lambda p: p['fast_decode_vs_jpegls'] <= FAST_FACTOR)} of {n} "
             f"| worst {worst('fast_decode_vs_jpegls'):.2f} x |",
             f"| max record <= JPEG XL 7 | {count(lambda p: p['max_no_larger_than_jpegxl7'])} of {n} | best "
             f"{min(p['max_vs_jpegxl7'] for p in pairs):.3f} x, worst {worst('max_vs_jpegxl7'):.3f} x |",
             f"| max encode <= 100 ms | {count(lambda p: p['ms']['compact-max']['encode'] <= MAX_ENCODE_MS)} of {n} "
             f"| worst {max(p['ms']['compact-max']['encode'] for p in pairs):.1f} ms |",
             f"| (max record <= JPEG XL 2) | {count(lambda p: p['max_no_larger_than_jpegxl2'])} of {n} | worst "
             f"{worst('max_vs_jpegxl2'):.3f} x |",
             f"| all of fast's targets at once | {count(lambda p: p['fast_met'])} of {n} | |",
             f"| all of max's targets at once | {count(lambda p: p['max_met'])} of {n} | |", "",
             "## Every frame and bound", "",
             "| frame | e mm | fast bytes | max bytes | JPEG XL 2 | JPEG XL 7 | fast / JXL 2 | max / JXL 7 | "
             "max / JXL 2 | fast enc / dec vs JPEG-LS | max enc / dec ms | max dec vs JPEG-LS | JPEG-LS enc / dec ms "
             "| JXL 2 enc / dec ms | JXL 7 enc ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in pairs:
        b, ms = p["bytes"], p["ms"]
        lines.append(
            f"| {p['frame']} | {p['max_error_mm']} | {b['compact-fast']} | {b['compact-max']} | {b['jpegxl-2']} | "
            f"{b['jpegxl-7']} | {p['fast_vs_jpegxl2']:.3f} | {p['max_vs_jpegxl7']:.3f} | {p['max_vs_jpegxl2']:.3f} | "
            f"{p['fast_encode_vs_jpegls']:.2f} / {p['fast_decode_vs_jpegls']:.2f} | "
            f"{ms['compact-max']['encode']:.1f} / {ms['compact-max']['decode']:.1f} | "
            f"{p['max_decode_vs_jpegls']:.2f} | "
            f"{ms['jpegls']['encode']:.1f} / {ms['jpegls']['decode']:.1f} | "
            f"{ms['jpegxl-2']['encode']:.1f} / {ms['jpegxl-2']['decode']:.1f} | {ms['jpegxl-7']['encode']:.0f} |")
    return lines


def _plot(pairs, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels = [f"{Path(p['frame']).stem.replace('_depth_mm', '').replace('_depth', '')[-16:]} e{p['max_error_mm']}"
              for p in pairs]
    x = np.arange(len(pairs))
    figure, (sizes, times) = plt.subplots(2, 1, figsize=(13, 7.5), sharex=True)
    sizes.plot(x, [p["fast_vs_jpegxl2"] for p in pairs], "o-", label="fast / JPEG XL 2")
    sizes.plot(x, [p["max_vs_jpegxl2"] for p in pairs], "s-", label="max / JPEG XL 2")
    sizes.plot(x, [p["max_vs_jpegxl7"] for p in pairs], "^-", label="max / JPEG XL 7")
    sizes.axhline(1.0, color="k", lw=1)
    sizes.set_ylabel("record / JPEG XL bytes (target <= 1)")
    sizes.legend(fontsize=8)
    sizes.grid(alpha=0.3)
    times.plot(x, [p["fast_encode_vs_jpegls"] for p in pairs], "o-", label="fast encode / JPEG-LS")
    times.plot(x, [p["fast_decode_vs_jpegls"] for p in pairs], "s-", label="fast decode / JPEG-LS")
    times.plot(x, [p["max_decode_vs_jpegls"] for p in pairs], "^-", label="max decode / JPEG-LS")
    times.axhline(FAST_FACTOR, color="k", lw=1)
    times.set_ylabel("time / JPEG-LS's (fast target <= 1.5)")
    times.set_xticks(x, labels, rotation=80, fontsize=7)
    times.legend(fontsize=8)
    times.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results"))
    args = parser.parse_args()
    warm_up()
    cases, pairs = _cases(args.data)
    timed = [{"calls": calls, "ms": ([], [])} for _, _, calls in cases]
    measure(timed, args.rounds)
    pairs = _summarise([(pair, codec, calls, t["ms"]) for (pair, codec, calls), t in zip(cases, timed)], pairs)
    machine = f"{platform.processor() or platform.machine()}, Python {platform.python_version()}"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "effort_targets.json").write_text(json.dumps({"machine": machine, "rounds": args.rounds, "pairs": pairs},
                                                        indent=1) + "\n")
    (out / "effort_targets.md").write_text("\n".join(_lines(pairs, args.rounds, machine)) + "\n")
    _plot(pairs, out / "effort_targets.png")
    print(f"wrote {out}/effort_targets.{{json,md,png}}", file=sys.stderr)


if __name__ == "__main__":
    main()
