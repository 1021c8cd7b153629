"""The ``surfpatch`` command line.

Every subcommand has ``--help``.  Bad input ends with one line on stderr naming the
input and the problem, and exit status 2; a bug ends with one line and status 1
(``SURFPATCH_DEBUG=1`` shows the traceback).
"""

import argparse
import json
import os
import sys
from pathlib import Path

from surfpatch import __version__

# The choices below are spelled here, not imported from the codec, so that `surfpatch
# --help` loads no numerics; tests/test_cli.py checks that they match the codec's.
TRANSFORM_CHOICES = ("dft", "dct", "dwt")
METHOD_CHOICES = ("laplace", "cubic")
UNIT_CHOICES = ("mm", "m")
PROFILE_CHOICES = ("paper", "compact")
OUTPUT_FORMATS = ("npy", "npz", "png", "ply", "obj", "xyz")
# What `encode` takes from a folder, and `decode`.
INPUT_SUFFIXES = (".png", ".tif", ".tiff", ".npy", ".npz", ".ply", ".obj", ".stl", ".off")
RECORD_FILE_SUFFIXES = (".spc", ".dft", ".dct", ".dwt")


class UsageError(Exception):
    """Bad input found by the command line itself (exit status 2)."""


# ----------------------------------------------------------------- argument types

def _int_in(low, high, what):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{what} must be {low}..{high}, got {value}")
        return value
    return parse


def _float_in(what, low, high, low_open=True, high_open=True):
    """A parser for a number in an interval, with a one-line error naming it."""
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {text!r}") from None
        above = value > low if low_open else value >= low
        below = value < high if high_open else value <= high
        if not (above and below):
            bounds = f"{'>' if low_open else '>='} {low:g}" + (f" and {'<' if high_open else '<='} {high:g}"
                                                               if high != float("inf") else "")
            raise argparse.ArgumentTypeError(f"{what} must be {bounds}, got {text}")
        return value
    return parse


def _positive_float(what):
    return _float_in(what, 0, float("inf"))


_positive_mm = _positive_float("a length in mm")
_non_negative_mm = _float_in("a max error in mm", 0, float("inf"), low_open=False)
_fraction = _float_in("a relative error", 0, 1, low_open=False)


def _pitch(text):
    parts = text.split(",")
    if len(parts) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected MM or ROW_MM,COL_MM, got {text!r}")
    values = [_positive_mm(p) for p in parts]
    return (values[0], values[-1])


def _add_input_options(parser):
    group = parser.add_argument_group("input geometry")
    group.add_argument("--plane-spacing", type=_positive_mm, default=3.0, metavar="MM",
                       help="meshes: distance between the structured planes (rows) that are encoded "
                            "(default 3, the paper's face setting)")
    group.add_argument("--sample-spacing", type=_positive_mm, default=0.25, metavar="MM",
                       help="meshes: distance between samples along a plane (default 0.25)")
    group.add_argument("--align", choices=("pca", "none"), default="pca",
                       help="meshes: rotate so the smallest extent is z (pca, default) or keep the "
                            "mesh's own axes (none)")
    group.add_argument("--pitch", type=_pitch, default=None, metavar="MM[,MM]",
                       help="depth frames and arrays: row and column pitch in mm (default: from the "
                            "file, else 1)")
    group.add_argument("--units", choices=UNIT_CHOICES, default=None,
                       help="length unit of a mesh, range grid or .npy/.npz grid (default: mm, but m for a "
                            "Stanford range grid); depth frames are uint16 mm")


def _add_codec_options(parser, compact=False):
    group = parser.add_argument_group("codec (paper profile)")
    group.add_argument("--transform", choices=TRANSFORM_CHOICES, default=None if compact else "dct",
                       help="row transform (default dct" + ("; with --profile compact, codes that transform's "
                                                           "coefficients instead of bounding the error)"
                                                           if compact else ")"))
    group.add_argument("--q", type=_int_in(1, 100, "Q"), default=None if compact else 100,
                       help="quality: percentage of coefficients kept, 1..100 (default 100)")
    group.add_argument("--precision", type=_int_in(0, 12, "precision"), default=None, metavar="N",
                       help="decimal places of the coefficients (default: 5 for dft, 4 for dct and dwt, "
                            "which keep Q=100 within 0.001 mm)")


def _add_densify_options(parser):
    group = parser.add_argument_group("densification (section 2.5)")
    group.add_argument("--densify", type=_int_in(0, 64, "--densify"), default=0, metavar="M",
                       help="insert M new rows between adjacent planes (default 0: none; the paper uses 3)")
    group.add_argument("--method", choices=METHOD_CHOICES, default="laplace",
                       help="laplace: the paper's Laplace fill; cubic: its proposed 4-plane cubic "
                            "(default laplace)")


def build_parser():
    parser = argparse.ArgumentParser(
        prog="surfpatch",
        description="Compress single-valued 3-D surface patches (depth frames, range scans, meshes) "
                    "with the DFT/DCT/DWT structured-plane codec, and reconstruct them.")
    parser.add_argument("--version", action="version", version=f"surfpatch {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.required = True

    encode = commands.add_parser(
        "encode", help="encode depth frames, scans or meshes to ASCII records",
        description="Encode each INPUT to a record: the paper profile's ASCII text (Tables 1-3) or, with "
                    "--profile compact, an error-bounded compact record. Writes RECORD and RECORD.json, the "
                    "sidecar with the codec settings and the patch's pose. With several inputs or a folder, "
                    "-o is a folder and each record is named after its input (.dft/.dct/.dwt, or .spc for "
                    "compact); an input that fails is reported and the others are still encoded.")
    encode.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="depth frame (.png/.tif, uint16 mm), grid (.npy/.npz), range-grid .ply, "
                             "mesh (.obj/.ply/.stl/.off), or a folder of them")
    encode.add_argument("-o", "--output", required=True, metavar="RECORD",
                        help="record file to write (suggested suffix: .dft, .dct, .dwt, or .spc for compact); "
                             "a folder with several inputs")
    encode.add_argument("--profile", choices=PROFILE_CHOICES, default="paper",
                        help="paper: the paper's Tables 1-3 text (default); compact: an error-bounded, "
                             "entropy-coded record that is still ASCII (two lines: settings, base-85 payload)")
    _add_codec_options(encode, compact=True)
    group = encode.add_argument_group("compact profile")
    group.add_argument("--max-error", type=_non_negative_mm, default=None, metavar="MM",
                       help="every valid sample decodes within MM of the input (default 0: lossless, "
                            "for integer-mm frames); the errors are centred on 0")
    group.add_argument("--relative-error", type=_fraction, default=None, metavar="R",
                       help="...or within R * depth where that is larger: max(MM, R * z), the bound "
                            "time-of-flight and structured-light noise calls for (default 0)")
    _add_input_options(encode)
    encode.set_defaults(func=cmd_encode)

    decode = commands.add_parser(
        "decode", help="decode records, optionally densify, and write grids or meshes",
        description="Decode each RECORD and write OUTPUT by its extension: .npy (z in mm, NaN = invalid), "
                    ".npz (grid with spacing and pose), .png (uint16 mm, 0 = invalid), .ply/.obj "
                    "(mesh, two triangles per valid cell) or .xyz (points), in the input's own "
                    "coordinates when RECORD.json is present. With several records or a folder, -o is a "
                    "folder and --format names the output type.")
    decode.add_argument("records", nargs="+", metavar="RECORD",
                        help="a compact record, a paper record (.dft/.dct/.dwt or with its RECORD.json), "
                             "or a folder of them")
    decode.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                        help="file to write, its type by extension (.npy .npz .png .ply .obj .xyz); "
                             "a folder with several records")
    decode.add_argument("--format", choices=OUTPUT_FORMATS, default="npz",
                        help="output type when -o is a folder (default npz)")
    decode.add_argument("--transform", choices=TRANSFORM_CHOICES, default=None,
                        help="a paper record's transform (default: from RECORD.json, else the suffix)")
    decode.add_argument("--precision", type=_int_in(0, 12, "precision"), default=4, metavar="N",
                        help="decimal places for .obj/.xyz output (default 4)")
    _add_densify_options(decode)
    decode.set_defaults(func=cmd_decode)

    evaluate = commands.add_parser(
        "eval", help="run the paper's experiment on one input and print the figures",
        description="The dense grid is INPUT (a mesh is resampled with rows every "
                    "plane-spacing/(M+1) mm); the sparse grid is every (M+1)-th row of it. Encode "
                    "the sparse grid, decode it, and with M > 0 densify it back; print bytes, errors "
                    "(mm), compression rates against OBJ and xyz text, and timings.")
    evaluate.add_argument("input", metavar="INPUT",
                          help="depth frame (.png/.tif, uint16 mm), grid (.npy/.npz), range-grid .ply or mesh")
    _add_codec_options(evaluate)
    _add_densify_options(evaluate)
    _add_input_options(evaluate)
    evaluate.add_argument("--json", action="store_true", help="print one JSON object")
    evaluate.set_defaults(func=cmd_eval)
    _add_simulate_parser(commands)
    _add_daemon_parsers(commands)
    _add_keys_parser(commands)
    _add_demo_parsers(commands)
    _add_report_parser(commands)
    _add_bench_parser(commands)
    return parser


def _add_bench_parser(commands):
    bench = commands.add_parser(
        "bench", help="compare the compact profile with the paper profile and other depth codecs",
        description="On each FILE (depth frames: uint16 mm PNG/TIFF, or any grid): the compact profile at each "
                    "--max-error (and at 1 mm + 0.25 % of depth, Zdepth's bound), temporal compact over "
                    "consecutive frames of one scene (same folder and shape, names differing only in digits), "
                    "the paper profile and compact DCT at Q = 100, 50, 20, and, when imagecodecs is installed (pip install 'surfpatch[bench]'), JPEG-LS, "
                    "LERC, SZ3, zfp, PNG and zstd at the same bounds. Every error is measured by decoding. "
                    "Prints one line per run, then the compact-vs-best-peer table.")
    bench.add_argument("files", nargs="+", metavar="FILES",
                       help="depth frames or grids; one that cannot be read is reported and skipped")
    bench.add_argument("--max-error", type=_list_of(float, what="max error"), default=[0.0, 1.0, 2.0],
                       metavar="MM,MM,...", help="bounds to run at (default 0,1,2)")
    bench.add_argument("--json", action="store_true", help="print one JSON object (runs and the bar table)")
    bench.add_argument("--plot", metavar="PNG", help="draw ratio against measured max error per codec")
    bench.add_argument("--no-peers", action="store_true", help="only surfpatch's own profiles")
    bench.add_argument("--no-temporal", action="store_true", help="skip the temporal runs")
    bench.set_defaults(func=cmd_bench)


def cmd_bench(args):
    from surfpatch.bench import bar_table, plot_bench, run_bench
    if any(e < 0 for e in args.max_error):
        raise UsageError("--max-error: bounds must be >= 0 mm")
    if args.plot and any(Path(args.plot).resolve() == Path(path).resolve() for path in args.files):
        raise UsageError(f"--plot {args.plot}: that is one of the input frames")
    progress = (lambda text: print(text, file=sys.stderr)) if not args.json or sys.stderr.isatty() else None
    rows = run_bench(args.files, args.max_error, temporal=not args.no_temporal, peers=not args.no_peers,
                     progress=progress or (lambda text: print(text, file=sys.stderr)))
    table = bar_table(rows, args.max_error)
    unread = [r for r in rows if r["codec"] == "-"]
    if args.plot:
        plot_bench(rows, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    status = 2 if len(unread) == len(args.files) else 0       # as the report: 2 when nothing could be read
    if args.json:
        print(json.dumps({"runs": rows, "bar": table}, indent=1))
        return status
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
    print()
    print(f"{'file':<34} {'e mm':>5} {'compact':>8} {'best peer':<12} {'peer':>8}  compact no larger")
    for t in table:
        peer = f"{t['peer_ratio']:>8.2f}" if t["peer_ratio"] else f"{'-':>8}"
        print(f"{Path(t['file']).name[:34]:<34} {t['max_error_mm']:>5g} {t['compact_ratio']:>8.2f} "
              f"{(t['best_peer'] or '-'):<12} {peer}  {'yes' if t['compact_wins'] else 'NO'}")
    for r in unread:
        print(f"surfpatch: error: {r['error']}", file=sys.stderr)
    return status


def _list_of(parse, choices=None, what="value"):
    def parse_list(text):
        items = [item.strip() for item in text.split(",") if item.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of {what}s")
        if choices is not None:
            bad = [item for item in items if item not in choices]
            if bad:
                raise argparse.ArgumentTypeError(f"unknown {what} {bad[0]!r}: choose from {', '.join(choices)}")
            return items
        return [parse(item) for item in items]
    return parse_list


def _add_report_parser(commands):
    report = commands.add_parser(
        "report", help="rerun the paper's experiments on your inputs and write figures and a web page",
        description="Run the paper's sweep (every transform at every Q, sparse and densified) on each INPUT "
                    "with the same code as `surfpatch eval`, and write into DIR: rmse_vs_q.png, rate_vs_q.png, "
                    "error_<input>_<transform>_q<Q>.png at Q = 100 and 50, rate_distortion.png for the inputs that "
                    "are depth frames (the runs of `surfpatch bench`), results.json and index.html. "
                    "An input that cannot be read is reported and skipped.")
    report.add_argument("inputs", nargs="+", metavar="INPUTS", help="depth frames, grids, range grids or meshes")
    report.add_argument("--out", required=True, metavar="DIR", help="folder for the figures, results.json and "
                                                                     "index.html (made if missing)")
    report.add_argument("--q", type=_list_of(_int_in(1, 100, "Q"), what="Q"),
                        default=[5, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100], metavar="Q,Q,...",
                        help="qualities (default 5,10,20,...,100)")
    report.add_argument("--transforms", type=_list_of(str, TRANSFORM_CHOICES, "transform"),
                        default=["dft", "dct", "dwt"], metavar="T,T,...", help="default dft,dct,dwt")
    report.add_argument("--densify", type=_int_in(0, 64, "--densify"), default=3, metavar="M",
                        help="new rows between planes for the densified runs (default 3; 0: none)")
    report.add_argument("--method", type=_list_of(str, METHOD_CHOICES, "method"), default=["laplace", "cubic"],
                        metavar="M,M", help="densification methods (default laplace,cubic)")
    report.add_argument("--plane-spacing", type=_positive_mm, default=3.0, metavar="MM",
                        help="meshes: distance between encoded planes (default 3)")
    report.add_argument("--sample-spacing", type=_positive_mm, default=0.25, metavar="MM",
                        help="meshes: distance along a plane (default 0.25)")
    report.set_defaults(func=cmd_report)


def cmd_report(args):
    from surfpatch.report import run_report
    results = run_report(args.inputs, args.out, args.q, args.transforms, args.densify, args.method,
                         args.plane_spacing, args.sample_spacing)
    print(f"{args.out}/index.html: {len(results['inputs'])} inputs, {len(results['rows'])} runs, "
          f"{len(results['failures'])} failed", file=sys.stderr)
    return 0 if results["inputs"] else 2


def _add_demo_parsers(commands):
    demo = commands.add_parser(
        "demo", help="simulator -> encoder -> receiver on loopback, with a measured summary",
        description="Render frames with the simulator, start the encoder and receiver daemons on "
                    "tcp://127.0.0.1, stream the frames at --fps, compare every reconstruction with the "
                    "simulator's ground truth, shut everything down with SIGTERM and print a summary. The last "
                    "reconstructed mesh, frames.jsonl and the daemons' logs stay in --out.")
    demo.add_argument("--frames", type=_int_in(1, 100000, "--frames"), default=150, metavar="N",
                      help="frames to stream (default 150)")
    demo.add_argument("--fps", type=_positive_float("--fps"), default=30.0, metavar="F", help="rate (default 30)")
    demo.add_argument("--scene", default="tabletop", metavar="{face,tabletop,terrain,FILE}",
                      help="simulator scene (default tabletop)")
    demo.add_argument("--camera", choices=("ortho", "pinhole"), default="pinhole",
                      help="pinhole (z-depth per pixel) or ortho (a regular x-y grid in mm); default pinhole")
    demo.add_argument("--sensor", choices=("ideal", "tof", "structured-light"), default="structured-light",
                      help="sensor noise model (default structured-light, Kinect-like)")
    demo.add_argument("--size", type=_size, default=(640, 480), metavar="WxH", help="frame size (default 640x480)")
    demo.add_argument("--pose", choices=("fixed", "orbit", "scan", "rotate"), default="fixed",
                      help="camera/object motion over time (default fixed)")
    demo.add_argument("--profile", choices=PROFILE_CHOICES, default="compact",
                      help="codec profile (default compact, as the encoder daemon)")
    demo.add_argument("--transform", choices=TRANSFORM_CHOICES, default="dct",
                      help="paper profile transform (default dct)")
    demo.add_argument("--q", type=_int_in(1, 100, "Q"), default=20, help="paper profile quality (default 20)")
    demo.add_argument("--max-error", type=_non_negative_mm, default=1.0, metavar="MM",
                      help="compact profile bound (default 1)")
    demo.add_argument("--relative-error", type=_fraction, default=0.0, metavar="R",
                      help="compact profile depth-proportional bound (default 0)")
    demo.add_argument("--key-interval", type=_int_in(1, 100000, "--key-interval"), default=1, metavar="N",
                      help="compact profile: key frame every N, delta frames between (default 1)")
    demo.add_argument("--workers", type=_int_in(1, 64, "--workers"), default=2, metavar="N",
                      help="encoder worker processes (default 2)")
    _add_densify_options(demo)
    demo.add_argument("--seed", type=_int_in(0, 2 ** 63 - 1, "--seed"), default=0, metavar="S",
                      help="simulator noise seed: the same seed gives the same frames (default 0)")
    demo.add_argument("--out", default="demo-output", metavar="DIR", help="output folder (default demo-output)")
    demo.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    demo.set_defaults(func=cmd_demo)

    replay = commands.add_parser(
        "replay", help="publish recorded depth frames (PNG/TIFF/npz) to encoders",
        description="Bind ENDPOINT (XPUB), wait until a subscriber is present, publish FILES in order as "
                    "frame.<sensor> messages at --fps, and exit when all are sent.")
    replay.add_argument("files", nargs="+", metavar="FILES", help="depth frames (.png/.tif uint16 mm, .npy, .npz), "
                                                                  "sent in the order given")
    replay.add_argument("--endpoint", required=True, metavar="E", help="endpoint to bind, e.g. tcp://127.0.0.1:5555")
    replay.add_argument("--fps", type=_positive_float("--fps"), default=30.0, metavar="F",
                        help="frames per second to publish at (default 30)")
    replay.add_argument("--sensor", default="replay", metavar="NAME", help="sensor id (default replay)")
    replay.add_argument("--wait", type=_positive_float("--wait"), default=30.0, metavar="S",
                        help="seconds to wait for a subscriber (default 30)")
    replay.set_defaults(func=cmd_replay)


def cmd_demo(args):
    from surfpatch.daemon.demo import demo_verdict, run_demo
    summary = run_demo(frames=args.frames, fps=args.fps, scene=args.scene, camera=args.camera, sensor=args.sensor,
                       size=args.size, pose=args.pose, transform=args.transform, q=args.q, workers=args.workers,
                       densify=args.densify, method=args.method, seed=args.seed, out_dir=args.out,
                       profile=args.profile, max_error=args.max_error, relative_error=args.relative_error,
                       key_interval=args.key_interval)
    summary = _json_safe(summary)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        width = max(map(len, summary))
        for key, value in summary.items():
            print(f"{key:<{width}}  {value}")
    status, failure, warnings = demo_verdict(summary)
    for warning in warnings:
        print(f"surfpatch: warning: {warning}", file=sys.stderr)
    if failure:
        print(f"surfpatch: {failure}", file=sys.stderr)
    return status


def cmd_replay(args):
    from surfpatch.codec import load_grid
    from surfpatch.daemon.replay import publish_stream, replay_frames
    for path in args.files:                      # every file must load before anything is sent
        load_grid(path, allow_empty=True)
    _publish_to(args.endpoint, lambda socket: publish_stream(socket, replay_frames(args.files), args.fps,
                                                            args.sensor, args.wait, len(args.files)))
    return 0


def _publish_to(endpoint, send):
    """Bind an XPUB socket on ``endpoint``, run ``send(socket)``, print its summary."""
    import zmq

    from surfpatch.codec import InputError
    from surfpatch.daemon.replay import open_publisher
    context = zmq.Context()
    try:
        socket = open_publisher(context, endpoint)
        print(f"publishing on {socket.last_endpoint.decode()}, waiting for a subscriber", file=sys.stderr)
        summary = send(socket)
    except zmq.ZMQError as exc:
        raise InputError(f"{endpoint}: {exc}") from None
    except TimeoutError as exc:
        raise InputError(str(exc)) from None
    finally:
        context.term()
    print(json.dumps(summary))


def _add_keys_parser(commands):
    keys = commands.add_parser(
        "keys", help="CurveZMQ key files for the daemons",
        description="Make a CurveZMQ key pair: DIR/NAME.key (public: give it to the other side; a receiver's "
                    "goes into the encoder's --curve-clients folder) and DIR/NAME.key_secret (mode 0600; the "
                    "daemon refuses it if group or others can read it). Hand the secret to a unit with "
                    "LoadCredential= and pass --curve-secret credential:NAME.key_secret.")
    actions = keys.add_subparsers(dest="action", required=True, metavar="ACTION")
    generate = actions.add_parser("generate", help="write a new key pair", description=keys.description)
    generate.add_argument("folder", metavar="DIR", help="folder for the two files (made if missing)")
    generate.add_argument("--name", required=True, help="the key's name: the files' stem, e.g. encoder or rx1")
    generate.set_defaults(func=cmd_keys)


def cmd_keys(args):
    from surfpatch.daemon.security import generate_keys
    public, secret = generate_keys(args.folder, args.name)
    print(json.dumps({"public": str(public), "secret": str(secret)}))
    return 0


def _add_daemon_parsers(commands):
    from surfpatch.daemon.config import ENCODER_SETTINGS, RECEIVER_SETTINGS, add_arguments
    for name, table, help_text, description in (
            ("encoder", ENCODER_SETTINGS, "the streaming encoder daemon (frames in, records out)",
             "Subscribe (or PULL) to depth frames from scanners, encode each with the chosen transform and Q "
             "in a pool of worker processes, and publish the records in sequence order. Settings: defaults < "
             "--config TOML < SURFPATCH_* environment < these options. SIGTERM/SIGINT drain and stop; SIGHUP "
             "reloads the codec settings. Events (ready, summary) go to stdout as JSON lines, logs to stderr."),
            ("receiver", RECEIVER_SETTINGS, "the receiver daemon (records in, reconstructed surfaces out)",
             "Subscribe to encoders, decode every record, densify, and write frames.jsonl, per-frame files "
             "and/or publish the reconstructed grids. Settings layer as for the encoder; SIGHUP reloads "
             "--densify and --method.")):
        sub = commands.add_parser(name, help=help_text, description=description)
        add_arguments(sub, table)
        sub.add_argument("--print-config", action="store_true", help="print the resolved settings as TOML and exit")
        sub.add_argument("--check-config", action="store_true", help="validate the settings and exit")
        sub.set_defaults(func=cmd_daemon, table=table, daemon=name)


def _size(text):
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (0 < width <= 8192 and 0 < height <= 8192):
        raise argparse.ArgumentTypeError(f"frame size must be 1..8192 pixels a side, got {text}")
    return width, height


def _intrinsics(text):
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY in pixels, got {text!r}") from None
    if len(values) != 4 or values[0] <= 0 or values[1] <= 0:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY with FX, FY > 0, got {text!r}")
    return values


def _add_simulate_parser(commands):
    simulate = commands.add_parser(
        "simulate", help="render synthetic depth frames (open3d ray casting) to files or a live stream",
        description="A simulated scanner: render a scene with a camera and a sensor model, and write the "
                    "frames to DIR (PNG uint16 mm or float .npz, each with a JSON sidecar) or publish them "
                    "live on a ZeroMQ endpoint in the daemon's wire format, paced at --fps.")
    simulate.add_argument("--scene", default="tabletop", metavar="{face,tabletop,terrain,FILE}",
                          help="built-in scene or a mesh file (OBJ, PLY, STL, OFF); default tabletop")
    simulate.add_argument("--camera", choices=("ortho", "pinhole"), default="pinhole",
                          help="pinhole (z-depth per pixel) or ortho (a regular x-y grid in mm); default pinhole")
    simulate.add_argument("--size", type=_size, default=(640, 480), metavar="WxH", help="frame size (default 640x480)")
    simulate.add_argument("--intrinsics", type=_intrinsics, default=None, metavar="FX,FY,CX,CY",
                          help="pinhole intrinsics in pixels (default 525,525 and the image centre, Kinect-like)")
    simulate.add_argument("--pitch", type=_positive_float("--pitch"), default=0.5, metavar="MM",
                          help="ortho camera pixel pitch in mm (default 0.5)")
    simulate.add_argument("--pose", choices=("fixed", "orbit", "scan", "rotate"), default="fixed",
                          help="camera/object motion over time (default fixed)")
    simulate.add_argument("--speed", type=float, default=None,
                          help="motion speed: deg/s for orbit (10) and rotate (5), mm/s for scan (50)")
    simulate.add_argument("--sensor", choices=("ideal", "tof", "structured-light"), default="structured-light",
                          help="sensor model (default structured-light, Kinect-like)")
    simulate.add_argument("--frames", type=_int_in(1, 10 ** 7, "--frames"), default=10, metavar="N",
                          help="number of frames (default 10)")
    simulate.add_argument("--fps", type=_positive_float("--fps"), default=30.0, metavar="F",
                          help="frame rate: capture times and live pacing (default 30)")
    simulate.add_argument("--seed", type=_int_in(0, 2 ** 63 - 1, "--seed"), default=0, metavar="S",
                          help="noise seed: the same seed gives the same frames (default 0)")
    target = simulate.add_mutually_exclusive_group()
    target.add_argument("--out", metavar="DIR", help="write frames into DIR (created if missing)")
    target.add_argument("--publish", metavar="ENDPOINT", help="bind ENDPOINT (e.g. tcp://127.0.0.1:5555) and publish")
    simulate.add_argument("--format", choices=("png", "npz"), default="png",
                          help="file format with --out: png (uint16 mm) or npz (float mm, NaN) (default png)")
    simulate.add_argument("--sensor-id", default="sim0", metavar="NAME",
                          help="sensor id on the wire (topic frame.NAME, default sim0)")
    simulate.add_argument("--wait", type=_positive_float("--wait"), default=10.0, metavar="S",
                          help="with --publish: seconds to wait for a subscriber (default 10)")
    simulate.add_argument("--describe", action="store_true",
                          help="print the sensor model and the statistics of frame 0 (fraction invalid, "
                               "distinct values, flat-patch noise, render time) as JSON")
    simulate.add_argument("--compare", metavar="FRAME",
                          help="with --describe: the same statistics of a real frame, side by side")
    simulate.set_defaults(func=cmd_simulate)


def cmd_simulate(args):
    from surfpatch.simulators import build_simulator, frame_stats, publish_frames, write_frame
    if not (args.out or args.publish or args.describe):
        raise UsageError("simulate: give --out DIR, --publish ENDPOINT or --describe")
    if args.compare and not args.describe:
        raise UsageError("simulate: --compare goes with --describe")
    simulator = build_simulator(args.scene, args.camera, args.sensor, size=args.size, intrinsics=args.intrinsics,
                                pitch_mm=args.pitch, pose=args.pose, speed=args.speed, fps=args.fps, seed=args.seed)
    if args.describe:
        frame = simulator.render(0)
        report = {"sensor": simulator.sensor.describe(), "camera": simulator.camera.describe(),
                  "scene": simulator.scene.name,
                  "simulated": {**frame_stats(frame.depth_uint16()), "render_ms": round(frame.render_ms, 1)}}
        if args.compare:
            from surfpatch.codec import load_grid
            report["real"] = {"file": args.compare, **frame_stats(load_grid(args.compare).z_mm)}
        print(json.dumps(report, indent=1))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for index in range(args.frames):
            write_frame(simulator.render(index), simulator.camera, out, args.format)
            if (index + 1) % max(1, args.frames // 10) == 0 or index + 1 == args.frames:
                print(f"rendered {index + 1}/{args.frames} frames into {out}", file=sys.stderr)
    if args.publish:
        _publish_to(args.publish, lambda socket: publish_frames(simulator, args.frames, socket, args.sensor_id,
                                                               args.wait))
    return 0


# ------------------------------------------------------------------- subcommands

def _load_input(args, path=None, m=0):
    from surfpatch.codec import load_dense
    return load_dense(path or args.input, m, args.plane_spacing, args.sample_spacing, pitch_mm=args.pitch,
                      align=args.align, units=args.units)


def _expand(paths, suffixes, what):
    """The files ``paths`` name, a folder standing for its files with ``suffixes``
    (sorted; not recursive); and whether the user named more than one file."""
    files, several = [], len(paths) > 1
    for path in map(Path, paths):
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
            if not found:
                raise UsageError(f"{path}: a folder with no {what} ({', '.join(suffixes)})")
            files.extend(found)
            several = True
        else:
            files.append(path)
    return files, several


def _targets(files, several, output, name_of):
    """(input, output path) pairs: ``output`` itself for one input, else a file in the
    folder ``output`` named by ``name_of(input)``.  Refuses to write over an input."""
    output = Path(output)
    if several or output.is_dir():
        if output.exists() and not output.is_dir():
            raise UsageError(f"-o {output}: several inputs need a folder, and this is a file")
        output.mkdir(parents=True, exist_ok=True)
        pairs = [(path, output / name_of(path)) for path in files]
    else:
        pairs = [(files[0], output)]
    inputs = {p.resolve() for p in files}
    for _, target in pairs:
        if target.resolve() in inputs or Path(f"{target}.json").resolve() in inputs:
            raise UsageError(f"-o {target}: that is one of the inputs; it would be overwritten")
    names = [target.resolve() for _, target in pairs]
    if len(set(names)) != len(names):
        raise UsageError(f"-o {output}: two inputs have the same name, so their outputs would collide")
    return pairs


def _each(pairs, work):
    """Run ``work(input, output)`` on every pair.  One pair: its error stops the
    command (status 2).  Several: a failure is reported on its line and the rest
    go on; the status is 2 when any failed."""
    from surfpatch.errors import SurfpatchError
    if len(pairs) == 1:
        work(*pairs[0])
        return 0
    failed = 0
    for source, target in pairs:
        try:
            work(source, target)
        except (SurfpatchError, UsageError) as exc:
            failed += 1
            print(f"surfpatch: error: {exc}", file=sys.stderr)
    if failed:
        print(f"surfpatch: {failed} of {len(pairs)} inputs failed", file=sys.stderr)
    return 2 if failed else 0


def _encoder_codec(args):
    """(codec, description) of the encode options, refusing options that would be
    silently ignored."""
    from surfpatch.codec import CompactCodec, PaperCodec
    bounded = args.max_error is not None or args.relative_error is not None
    if args.profile == "compact":
        if args.transform is None and (args.q is not None or args.precision is not None):
            raise UsageError("--q and --precision go with --transform: a compact record without one is "
                             "bounded by --max-error instead")
        if args.transform is not None and bounded:
            raise UsageError("--max-error and --relative-error do not apply with --transform: a compact "
                             "transform record keeps the paper's Q rule instead of a bound")
        max_error, relative = args.max_error or 0.0, args.relative_error or 0.0
        q = 100 if args.q is None else args.q
        codec = CompactCodec(max_error, relative, args.transform, q, args.precision)
        settings = (f"compact {args.transform} Q={q}" if args.transform else
                    f"compact max error {max_error:g} mm" + (f", relative {relative:g}" if relative else ""))
        return codec, settings
    if bounded:
        raise UsageError("--max-error and --relative-error need --profile compact")
    transform, q = args.transform or "dct", 100 if args.q is None else args.q
    return PaperCodec(transform, q, args.precision), f"{transform} Q={q}"


def cmd_encode(args):
    from surfpatch.codec import save_record
    codec, settings = _encoder_codec(args)
    suffix = ".spc" if args.profile == "compact" else f".{getattr(codec, 'transform', 'dct')}"
    files, several = _expand(args.inputs, INPUT_SUFFIXES, "inputs")

    def encode_one(source, target):
        grid = _load_input(args, source)
        record = codec.encode(grid)
        save_record(target, record, codec, source=source, origin_mm=grid.origin_mm, pose=grid.pose)
        rows, cols = grid.shape
        print(f"{target}: {len(record)} bytes, {rows} planes x {cols} samples, {settings}", file=sys.stderr)

    return _each(_targets(files, several, args.output, lambda path: path.stem + suffix), encode_one)


def cmd_decode(args):
    from surfpatch.codec import load_record
    files, several = _expand(args.records, RECORD_FILE_SUFFIXES, "records")

    def decode_one(source, target):
        _write_decoded(load_record(source, args.transform), target, args)

    # k.spc and k.dct in one folder: name the outputs k.spc.npz and k.dct.npz instead.
    clash = len({path.stem for path in files}) < len(files)
    return _each(_targets(files, several, args.output,
                          lambda path: f"{path.name if clash else path.stem}.{args.format}"), decode_one)


def _write_decoded(grid, target, args):
    from surfpatch.codec import densify, save_grid
    if args.densify:
        grid = densify(grid, args.densify, args.method)
    save_grid(grid, target, precision=args.precision)
    rows, cols = grid.shape
    print(f"{target}: {rows} x {cols} grid, {int(grid.valid.sum())} valid samples", file=sys.stderr)


def _json_safe(figures):
    """NaN (no valid sample to measure) becomes null: JSON has no NaN."""
    return {k: None if isinstance(v, float) and v != v else v for k, v in figures.items()}


def cmd_eval(args):
    from surfpatch.codec import evaluate
    dense = _load_input(args, m=args.densify)
    result = evaluate(dense, args.transform, args.q, args.densify, args.method, args.precision)
    result = _json_safe({"input": str(args.input), **result})
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        width = max(map(len, result))
        for key, value in result.items():
            shown = f"{value:.6g}" if isinstance(value, float) else "-" if value is None else value
            print(f"{key:<{width}}  {shown}")
    return 0


def _emit(event):
    print(json.dumps(event), flush=True)


def cmd_daemon(args):
    from surfpatch.daemon.config import cli_values, format_config, resolve
    cli = cli_values(args, args.table)
    settings = resolve(args.table, cli)
    if args.print_config:
        print(format_config(args.table, settings), end="")
        return 0
    if args.daemon == "encoder":
        from surfpatch.daemon.encoder import Encoder as Daemon
        from surfpatch.daemon.encoder import check_settings
    else:
        from surfpatch.daemon.receiver import Receiver as Daemon
        from surfpatch.daemon.receiver import check_settings
    if args.check_config:
        check_settings(settings)                 # what the daemon checks before it opens anything
        print(f"{args.daemon} configuration is valid", file=sys.stderr)
        return 0
    return Daemon(settings, reload_settings=lambda: resolve(args.table, cli), emit=_emit).run()


# -------------------------------------------------------------------------- main

def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    from surfpatch.errors import SurfpatchError
    try:
        return args.func(args)
    except (SurfpatchError, UsageError) as exc:
        print(f"surfpatch: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = exc.filename if exc.filename else "I/O"
        print(f"surfpatch: error: {where}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("surfpatch: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line for the user, the traceback on request
        if os.environ.get("SURFPATCH_DEBUG"):
            raise
        print(f"surfpatch: internal error: {type(exc).__name__}: {exc} "
              "(run with SURFPATCH_DEBUG=1 for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
