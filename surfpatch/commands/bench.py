"""`surfpatch bench`: the compact profile against the paper profile and the depth codecs."""

import json
import os
import sys
from pathlib import Path

from surfpatch.codec.params import CODEC_PARAMS

from .common import UsageError, add_recording_options, codec_value, int_in, list_of


def register(commands):
    bench = commands.add_parser(
        "bench", help="compare the compact profile with the paper profile and other depth codecs",
        description="On each FILE (depth frames: uint16 mm PNG/TIFF, or any grid): the compact profile at each "
                    "--max-error (and at 1 mm + 0.25 % of depth, Zdepth's bound) at its default effort and at "
                    "--effort max (compact-max), temporal compact over consecutive frames of one scene (same "
                    "folder and shape, names differing only in digits), the paper profile and compact DCT at "
                    "Q = 100, 50, 20, and, when imagecodecs is installed (pip install 'surfpatch[bench]'), "
                    "JPEG-LS, LERC, SZ3, zfp, PNG (levels 9 and 1), zstd, RVL and JPEG XL (efforts 1, 2, 3, 7) "
                    "at the same bounds. Every error is measured by decoding. Prints one line per run, then the "
                    "table of the default compact record against the best peer and the best fast peer. Exit "
                    "status 0; 2 when no input could be read; 3 when the results are out but --plot could not be "
                    "written.")
    bench.add_argument("files", nargs="+", metavar="FILES",
                       help="depth frames or grids; one that cannot be read is reported and skipped")
    bench.add_argument("--max-error", type=list_of(codec_value("max-error"), what="max error"),
                       default=[0.0, 1.0, 2.0], metavar="MM,MM,...",
                       help=f"bounds to run at, each {CODEC_PARAMS['max-error'].describe()} (default 0,1,2)")
    bench.add_argument("--json", action="store_true", help="print one JSON object (runs and the bar table)")
    bench.add_argument("--plot", metavar="PNG", help="draw ratio against measured max error per codec")
    bench.add_argument("--no-peers", action="store_true", help="only surfpatch's own profiles")
    bench.add_argument("--no-temporal", action="store_true", help="skip the temporal runs")
    group = add_recording_options(bench)
    group.add_argument("--recording-frames", type=int_in(1, 100000, "--recording-frames"), default=None, metavar="N",
                       help="a recording: bench its first N frames (default 30), as consecutive frames of one scene")
    bench.set_defaults(func=cmd_bench)


#: The exit status when the table is out but --plot could not be drawn or written.
PLOT_FAILED = 3


def cmd_bench(args):
    from surfpatch.bench import bar_table, run_bench
    if args.plot:
        _check_plot(args.plot, args.files)      # before a long run, not after it
    _check_recording_options(args)
    rows = run_bench(_inputs(args), args.max_error, temporal=not args.no_temporal, peers=not args.no_peers,
                     progress=lambda text: print(text, file=sys.stderr))
    table = bar_table(rows, args.max_error)
    unread = [r for r in rows if r["codec"] == "-"]
    if args.json:                               # the results first: a failed plot loses none of them
        print(json.dumps({"runs": rows, "bar": table}, indent=1))
    else:
        _print_runs(rows)
        print()
        _print_bar(table)
    sys.stdout.flush()
    for r in unread:
        print(f"surfpatch: error: {r['error']}", file=sys.stderr)
    if table and not any(t["peer_bytes"] for t in table):
        why = "--no-peers" if args.no_peers else "imagecodecs is not installed: pip install 'surfpatch[bench]'"
        print(f"surfpatch: note: no peer codec ran ({why}), so compact is compared with nothing", file=sys.stderr)
    if len(unread) == len(args.files):
        return 2                                # as the report: 2 when nothing could be read
    return _plot(rows, args.plot) if args.plot else 0


def _check_plot(plot, files):
    """UsageError now for a --plot that cannot be written (no folder, not writable, no
    matplotlib), rather than after the bench has run."""
    from surfpatch.base import import_extra
    target = Path(plot)
    if any(target.resolve() == Path(path).resolve() for path in files):
        raise UsageError(f"--plot {plot}: that is one of the input frames")
    folder = target.resolve().parent
    if not folder.is_dir():
        raise UsageError(f"--plot {plot}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise UsageError(f"--plot {plot}: the folder {folder} is not writable")
    import_extra("matplotlib", "report", f"--plot {plot}", UsageError)


def _plot(rows, plot):
    """0 when the plot is written; else a warning and :data:`PLOT_FAILED`."""
    from surfpatch.bench import plot_bench
    from surfpatch.base import SurfpatchError
    try:
        plot_bench(rows, plot)
    except (OSError, SurfpatchError) as exc:
        print(f"surfpatch: warning: --plot {plot}: not written ({getattr(exc, 'strerror', None) or exc}); the "
              "table above is complete", file=sys.stderr)
        return PLOT_FAILED
    print(f"wrote {plot}", file=sys.stderr)
    return 0


def _check_recording_options(args):
    from surfpatch.sources import is_stream
    if not any(is_stream(path) for path in args.files):
        given = [flag for flag, value in (("--topic", args.topic), ("--camera-info-topic", args.camera_info_topic),
                                          ("--world-frame", args.world_frame),
                                          ("--recording-frames", args.recording_frames)) if value is not None]
        if given:
            raise UsageError(f"{', '.join(given)}: for a recording (a ROS bag or MCAP), and no input is one")


def _inputs(args):
    """What to bench, through the sources' front door: each file's frame (loaded in the
    run, so one that cannot be read is that row's error), and each recording's first
    ``--recording-frames`` frames as ``("RECORDING#NNNNNN", grid)`` pairs."""
    from itertools import islice

    from surfpatch.sources import SourceOptions, open_source
    options = SourceOptions.of(args)
    inputs = []
    for path in args.files:                      # (the recording options were checked for all of them)
        source = open_source([path], options, command="bench", alone=False)
        if source.kind == "files":
            inputs.extend(source.frames())
            continue
        with source:
            inputs += [(frame.name, frame.load()) for frame in islice(source.frames(), args.recording_frames or 30)]
    return inputs


def _print_runs(rows):
    print(f"{'file':<34} {'codec':<17} {'setting':<14} {'bytes':>9} {'ratio':>7} {'max mm':>8} {'rmse mm':>8} "
          f"{'mask':>5} {'enc ms':>7} {'dec ms':>7}")
    for r in rows:
        name = Path(r["file"]).name[:34]
        if "error" in r:
            print(f"{name:<34} {r['codec']:<17} {r['setting']:<14} failed: {r['error']}")
            continue
        print(f"{name:<34} {r['codec']:<17} {r['setting']:<14} {r['bytes']:>9} {r['ratio']:>7.2f} "
              f"{r['max_error_mm']:>8.3g} {r['rmse_mm']:>8.3g} {'yes' if r['mask_exact'] else 'no':>5} "
              f"{r['encode_ms']:>7.1f} {r['decode_ms']:>7.1f}")


def _print_bar(table):
    print(f"{'file':<34} {'e mm':>5} {'compact':>8} {'enc ms':>7} | {'best peer':<14} {'ratio':>6} {'enc ms':>7} "
          f"{'no larger':>9} | {'best fast peer':<19} {'ratio':>6} {'enc ms':>7} {'no larger':>9}")
    for t in table:
        cells = []
        for key in ("", "fast_"):
            wins = t["compact_wins" + ("_fast" if key else "")]
            ratio = f"{t[key + 'peer_ratio']:>6.2f}" if t[key + "peer_ratio"] else f"{'-':>6}"
            enc = f"{t[key + 'peer_encode_ms']:>7.1f}" if t[key + "peer_encode_ms"] is not None else f"{'-':>7}"
            verdict = "-" if wins is None else "yes" if wins else "NO"      # "-": no peer to compare with
            cells.append(f"{(t['best_' + key + 'peer'] or '-'):<{14 if not key else 19}} {ratio} {enc} "
                         f"{verdict:>9}")
        print(f"{Path(t['file']).name[:34]:<34} {t['max_error_mm']:>5g} {t['compact_ratio']:>8.2f} "
              f"{t['compact_encode_ms']:>7.1f} | {cells[0]} | {cells[1]}")
