"""`surfpatch replay`: recorded depth frames (a ROS bag or MCAP, or image files) published
to encoders, as a scanner would."""

import sys

from .common import (UsageError, add_camera_options, add_publish_mode, add_recording_options, bind_endpoint,
                     positive_float, publish_to)


def register(commands):
    replay = commands.add_parser(
        "replay", help="publish recorded depth frames (a ROS bag or MCAP, or PNG/TIFF/npz files) to encoders",
        description="Bind ENDPOINT (XPUB; PUSH with --mode push), wait until a subscriber is present, "
                    "publish FILES in order as "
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
    add_publish_mode(replay)
    replay.add_argument("--wait", type=positive_float("--wait"), default=30.0, metavar="S",
                        help="seconds to wait for a subscriber (default 30)")
    replay.set_defaults(func=cmd_replay)


def cmd_replay(args):
    from surfpatch.codec.names import GRID_SUFFIXES
    from surfpatch.daemon.replay import publish_stream
    from surfpatch.sources import SourceOptions, open_source
    if args.fps is not None and args.realtime:
        raise UsageError("--fps and --realtime: --realtime keeps the recorded spacing, so --fps would be ignored")
    source = open_source(args.files, SourceOptions.of(args, allow_empty=True), command="replay",
                         suffixes=GRID_SUFFIXES, what="depth frames")
    if args.realtime and not source.has_stamps:
        raise UsageError("--realtime keeps a recording's timing, and files have none: give --fps")
    with source:                                 # opened (topics found) before anything is bound or sent
        for frame in source.frames() if source.count else ():
            frame.load()                         # every file must load before anything is sent
        print(source.describe(), file=sys.stderr)
        publish_to(args.endpoint, lambda socket: {
            **publish_stream(socket, (frame.wire() for frame in source.frames()), args.fps or 30.0, args.sensor,
                             args.wait, source.count, realtime=args.realtime),
            "messages_skipped": source.skipped}, args.mode, args.wait)
    if source.damage:
        print(f"surfpatch: warning: {source.damage}", file=sys.stderr)
    if source.skipped:
        reasons = ", ".join(f"{count} {reason}" for reason, count in sorted(source.skipped.items()))
        print(f"surfpatch: warning: {args.files[0]}: {sum(source.skipped.values())} messages skipped ({reasons})",
              file=sys.stderr)
    return 0
