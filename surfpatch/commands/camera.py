"""`surfpatch camera`: a depth camera's SDK as a scanner, publishing to encoders."""

import sys

from .common import UsageError, add_publish_mode, bind_endpoint, frame_size, int_in, positive_float, publish_to

CAMERAS = ("realsense",)


def register(commands):
    camera = commands.add_parser(
        "camera", help="publish a depth camera's frames (RealSense SDK) to encoders, as a scanner does",
        description="Run a depth camera through its SDK and publish its depth frames on ENDPOINT in the wire "
                    "format, each with the camera's intrinsics, distortion and depth scale as the SDK gives them. "
                    "realsense: the RealSense SDK (pip install 'surfpatch[realsense]'), the first camera found, "
                    "the one with --serial, or a recording (--file, .bag or .db3) played through the SDK's own "
                    "playback device, every frame and none dropped. Runs until --frames are sent, the recording "
                    "ends, or Ctrl-C.")
    camera.add_argument("sdk", choices=CAMERAS, help="which SDK runs the camera")
    which = camera.add_mutually_exclusive_group()
    which.add_argument("--serial", metavar="S", help="the camera's serial number (default: the first found)")
    which.add_argument("--file", metavar="RECORDING", help="play a RealSense recording (.bag, .db3) instead")
    camera.add_argument("--endpoint", required=True, type=bind_endpoint, metavar="E",
                        help="endpoint to bind, e.g. tcp://127.0.0.1:5555")
    camera.add_argument("--size", type=frame_size, default=None, metavar="WxH",
                        help="live camera: the depth stream's size (default the camera's, e.g. 848x480)")
    camera.add_argument("--fps", type=positive_float("--fps"), default=None, metavar="F",
                        help="live camera: the depth stream's rate (default the camera's); a recording is sent "
                             "at its own")
    camera.add_argument("--frames", type=int_in(1, 10 ** 9, "--frames"), default=None, metavar="N",
                        help="stop after N frames (default: until stopped, or the recording's end)")
    camera.add_argument("--sensor", default="realsense", metavar="NAME", help="sensor id (default realsense)")
    camera.add_argument("--wait", type=positive_float("--wait"), default=30.0, metavar="S",
                        help="seconds to wait for a subscriber (or, with --mode push, an encoder) (default 30)")
    add_publish_mode(camera)
    camera.set_defaults(func=cmd_camera)


def cmd_camera(args):
    from surfpatch.daemon.replay import publish_stream
    from surfpatch.sources import SourceOptions, open_source
    if args.file and (args.size or args.fps):
        raise UsageError("--size and --fps set a live camera's stream; a recording plays as it was recorded")
    target = args.file or args.serial or ""
    width, height = args.size or (None, None)
    settings = {"frames": args.frames, "width": width, "height": height, "fps": args.fps}
    source = open_source([f"realsense:{target}"], SourceOptions(simulator=settings), command="camera")
    with source:
        print(source.describe(), file=sys.stderr)
        fps = float(source.stream.fps())
        publish_to(args.endpoint, lambda socket: publish_stream(socket, (frame.wire() for frame in source.frames()),
                                                                 fps, args.sensor, args.wait, args.frames),
                   args.mode, args.wait)
    return 0
