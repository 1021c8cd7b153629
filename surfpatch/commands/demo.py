"""`surfpatch demo`: simulator, encoder and receiver on loopback, measured."""

import json
import sys

from surfpatch.codec.names import PROFILE_NAMES

from .common import add_codec_option, add_densify_options, add_scanner_options, int_in, json_safe, positive_float


def register(commands):
    demo = commands.add_parser(
        "demo", help="simulator -> encoder -> receiver on loopback, with a measured summary",
        description="Render frames with the simulator, start the encoder and receiver daemons on "
                    "tcp://127.0.0.1, stream the frames at --fps, compare every reconstruction with the "
                    "simulator's ground truth, shut everything down with SIGTERM and print a summary. The last "
                    "reconstructed mesh, frames.jsonl and the daemons' logs stay in --out.")
    demo.add_argument("--frames", type=int_in(1, 100000, "--frames"), default=150, metavar="N",
                      help="frames to stream (default 150)")
    demo.add_argument("--fps", type=positive_float("--fps"), default=30.0, metavar="F", help="rate (default 30)")
    add_scanner_options(demo)
    group = demo.add_argument_group("codec (as the encoder daemon's settings, with its defaults; an option the "
                                    "profile would ignore is refused)")
    group.add_argument("--profile", choices=PROFILE_NAMES, default="compact",
                       help="codec profile (default compact)")
    # The defaults shown are the encoder daemon's (tests/test_options.py holds them to its table).
    add_codec_option(group, "transform", applies="paper", also="compact: codes this transform's coefficients "
                     "instead of bounding the error")
    add_codec_option(group, "q", shown=20, applies="paper or --transform")
    add_codec_option(group, "max-error", shown=1.0, applies="compact")
    add_codec_option(group, "relative-error", applies="compact")
    add_codec_option(group, "key-interval", applies="compact")
    demo.add_argument("--workers", type=int_in(1, 64, "--workers"), default=2, metavar="N",
                      help="worker threads of the encoder and of the receiver, each (default 2)")
    add_densify_options(demo)
    demo.add_argument("--fuse", choices=("tsdf",), default=None,
                      help="the receiver fuses every frame into one surface, DIR/scene.ply, in the scene's own "
                           "coordinates and units (use a moving --pose, e.g. orbit; needs open3d)")
    demo.add_argument("--voxel-mm", type=positive_float("--voxel-mm"), default=8.0, metavar="MM",
                      help="--fuse: the voxel size (default 8; a face wants 1.5)")
    demo.add_argument("--live-view", type=int_in(0, 65535, "--live-view"), default=None, metavar="PORT",
                      help="the receiver serves each frame's points and depth, the camera's pose and (with --fuse) "
                           "the growing scene to Foxglove on ws://127.0.0.1:PORT (foxglove-sdk, the live extra); "
                           "open Foxglove, Open connection, that address, and a 3D panel")
    demo.add_argument("--out", default="demo-output", metavar="DIR", help="output folder (default demo-output)")
    demo.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    demo.set_defaults(func=cmd_demo)


def cmd_demo(args):
    from surfpatch.demo import DaemonExited, demo_verdict, run_demo
    try:
        summary = _run_demo(args, run_demo)
    except DaemonExited as exc:
        print(f"surfpatch: demo failed: {exc}", file=sys.stderr)
        return 1
    summary = json_safe(summary)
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


def _run_demo(args, run_demo):
    return run_demo(frames=args.frames, fps=args.fps, scene=args.scene, units=args.units, camera=args.camera,
                    sensor=args.sensor, size=args.size, pose=args.pose, transform=args.transform, q=args.q,
                    workers=args.workers,
                    densify=args.densify, method=args.method, seed=args.seed, out_dir=args.out,
                    profile=args.profile, max_error=args.max_error, relative_error=args.relative_error,
                    key_interval=args.key_interval, fuse=args.fuse, voxel_mm=args.voxel_mm,
                    live_view=args.live_view)
