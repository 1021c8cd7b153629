"""`surfpatch demo` (simulator, encoder and receiver on loopback) and `surfpatch replay`."""

import json
import sys

from surfpatch.codec.names import PROFILE_NAMES, TRANSFORMS

from .common import (UsageError, add_camera_options, add_densify_options, add_recording_options, add_scanner_options,
                     bind_endpoint, expand, fraction, int_in, json_safe, non_negative_mm, open_recording,
                     positive_float, publish_to)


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
    group.add_argument("--transform", choices=TRANSFORMS, default=None,
                       help="paper: row transform (default dct); compact: code this transform's coefficients "
                            "instead of bounding the error")
    group.add_argument("--q", type=int_in(1, 100, "Q"), default=None,
                       help="with the paper profile or --transform: quality (default 20)")
    group.add_argument("--max-error", type=non_negative_mm, default=None, metavar="MM",
                       help="compact: bound in mm (default 1)")
    group.add_argument("--relative-error", type=fraction, default=None, metavar="R",
                       help="compact: depth-proportional bound (default 0)")
    group.add_argument("--key-interval", type=int_in(1, 100000, "--key-interval"), default=None, metavar="N",
                       help="compact: key frame every N, delta frames between (default 1)")
    demo.add_argument("--workers", type=int_in(1, 64, "--workers"), default=2, metavar="N",
                      help="worker threads of the encoder and of the receiver, each (default 2)")
    add_densify_options(demo)
    demo.add_argument("--out", default="demo-output", metavar="DIR", help="output folder (default demo-output)")
    demo.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    demo.set_defaults(func=cmd_demo)

    replay = commands.add_parser(
        "replay", help="publish recorded depth frames (a ROS bag or MCAP, or PNG/TIFF/npz files) to encoders",
        description="Bind ENDPOINT (XPUB), wait until a subscriber is present, publish FILES in order as "
                    "frame.<sensor> messages at --fps (or, for a recording, with --realtime at its recorded "
                    "timing), and exit when all are sent. A recording is a ROS 1 bag (RealSense .bag files too), "
                    "a ROS 2 bag folder (sqlite3 or MCAP) or an .mcap file: its depth topic (sensor_msgs/Image "
                    "16UC1, mono16 or 32FC1, or a compressedDepth PNG or RVL CompressedImage) with the CameraInfo beside "
                    "it; each frame keeps its header stamp as its capture time. A message that cannot be read is "
                    "counted, reported and skipped.")
    replay.add_argument("files", nargs="+", metavar="FILES",
                        help="one recording, or depth frames (.png/.tif uint16 mm, .npy, .npz) or folders of them, "
                             "sent in the order given (a folder's frames sorted by name)")
    add_camera_options(replay.add_argument_group("depth frames (as encode takes them)"))
    group = add_recording_options(replay)
    group.add_argument("--realtime", action="store_true",
                       help="keep the recorded spacing of the frames instead of --fps")
    replay.add_argument("--endpoint", required=True, type=bind_endpoint, metavar="E",
                        help="endpoint to bind, e.g. tcp://127.0.0.1:5555 (tcp://127.0.0.1:* picks a free port)")
    replay.add_argument("--fps", type=positive_float("--fps"), default=None, metavar="F",
                        help="frames per second to publish at (default 30; not with --realtime)")
    replay.add_argument("--sensor", default="replay", metavar="NAME", help="sensor id (default replay)")
    replay.add_argument("--wait", type=positive_float("--wait"), default=30.0, metavar="S",
                        help="seconds to wait for a subscriber (default 30)")
    replay.set_defaults(func=cmd_replay)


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
                    key_interval=args.key_interval)


def cmd_replay(args):
    from surfpatch.bags import is_recording
    if args.fps is not None and args.realtime:
        raise UsageError("--fps and --realtime: --realtime keeps the recorded spacing, so --fps would be ignored")
    args.fps = args.fps or 30.0
    if any(is_recording(path) for path in args.files):
        return _replay_recording(args)
    if args.topic or args.camera_info_topic or args.realtime:
        raise UsageError("--topic, --camera-info-topic and --realtime are for a recording (a ROS bag or MCAP)")
    from surfpatch.camera_files import read_intrinsics
    from surfpatch.codec import load_grid
    from surfpatch.codec.names import GRID_SUFFIXES
    from surfpatch.daemon.replay import publish_stream, replay_frames
    files, _ = expand(args.files, GRID_SUFFIXES, "depth frames")
    camera = read_intrinsics(args.intrinsics) if args.intrinsics else None
    for path in files:                           # every file must load before anything is sent
        load_grid(path, allow_empty=True, camera=camera, depth_scale=args.depth_scale)
    publish_to(args.endpoint, lambda socket: publish_stream(
        socket, replay_frames(files, args.depth_scale, camera), args.fps, args.sensor, args.wait, len(files)))
    return 0


def _replay_recording(args):
    from surfpatch.daemon.replay import publish_stream
    if args.intrinsics:
        raise UsageError("a recording's camera is its CameraInfo; --intrinsics is for depth images")
    if len(args.files) != 1:
        raise UsageError("replay takes one recording at a time (a ROS bag, a ROS 2 bag folder or an .mcap file)")
    recording = open_recording(args, args.files[0])
    with recording:                              # opened (topics found) before anything is bound or sent
        print(f"{args.files[0]}: {recording.topic}, camera from {recording.camera_topic or 'nowhere (none)'}",
              file=sys.stderr)
        frames = ((frame.depth_mm, frame.wire_fields()) for frame in recording.frames())
        publish_to(args.endpoint, lambda socket: {
            **publish_stream(socket, frames, args.fps, args.sensor, args.wait, None, realtime=args.realtime),
            "messages_skipped": recording.skipped.reasons})
    if recording.skipped.count:
        reasons = ", ".join(f"{count} {reason}" for reason, count in sorted(recording.skipped.reasons.items()))
        print(f"surfpatch: warning: {args.files[0]}: {recording.skipped.count} messages skipped ({reasons})",
              file=sys.stderr)
    return 0
