"""`surfpatch replay`: recorded depth frames (a ROS bag or MCAP, or image files) published
to encoders, as a scanner would."""

import sys

from .common import (UsageError, add_camera_options, add_recording_options, bind_endpoint, expand, open_recording,
                     positive_float, publish_to)


def register(commands):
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
