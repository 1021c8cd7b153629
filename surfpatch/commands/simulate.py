"""`surfpatch simulate`: synthetic depth frames to files or a live stream."""

import json
import sys
from pathlib import Path

from surfpatch.simulators.names import FRAME_FORMATS

from .common import (UsageError, add_publish_mode, add_scanner_options, bind_endpoint, int_in, intrinsics,
                     positive_float, publish_to)


def register(commands):
    simulate = commands.add_parser(
        "simulate", help="render synthetic depth frames (open3d ray casting) to files or a live stream",
        description="A simulated scanner: render a scene with a camera and a sensor model, and write the "
                    "frames to DIR (PNG uint16 mm or float .npz, each with a JSON sidecar) or publish them "
                    "live on a ZeroMQ endpoint in the daemon's wire format, paced at --fps.")
    scanner = add_scanner_options(simulate)
    scanner.add_argument("--intrinsics", type=intrinsics, default=None, metavar="FX,FY,CX,CY",
                         help="pinhole intrinsics in pixels (default 525,525 and the image centre, Kinect-like)")
    scanner.add_argument("--pitch", type=positive_float("--pitch"), default=0.5, metavar="MM",
                         help="ortho camera pixel pitch in mm (default 0.5)")
    scanner.add_argument("--speed", type=float, default=None, metavar="V",
                         help="motion speed: deg/s for orbit (10) and rotate (5), mm/s for scan (50)")
    simulate.add_argument("--frames", type=int_in(1, 10 ** 7, "--frames"), default=10, metavar="N",
                          help="number of frames (default 10)")
    simulate.add_argument("--fps", type=positive_float("--fps"), default=30.0, metavar="F",
                          help="frame rate: capture times and live pacing (default 30)")
    target = simulate.add_mutually_exclusive_group()
    target.add_argument("--out", metavar="DIR", help="write frames into DIR (created if missing)")
    target.add_argument("--publish", type=bind_endpoint, metavar="ENDPOINT",
                        help="bind ENDPOINT (e.g. tcp://127.0.0.1:5555) and publish")
    simulate.add_argument("--format", choices=FRAME_FORMATS, default="png",
                          help="file format with --out: png (uint16 mm) or npz (float mm, NaN) (default png)")
    simulate.add_argument("--sensor-id", default="sim0", metavar="NAME",
                          help="sensor id on the wire (topic frame.NAME, default sim0)")
    simulate.add_argument("--wait", type=positive_float("--wait"), default=10.0, metavar="S",
                          help="with --publish: seconds to wait for a subscriber (default 10)")
    add_publish_mode(simulate)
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
                                pitch_mm=args.pitch, pose=args.pose, speed=args.speed, fps=args.fps, seed=args.seed,
                                units=args.units)
    if args.describe:
        frame = simulator.render(0)
        _warn_if_empty(simulator, frame)
        report = {"sensor": simulator.sensor.describe(), "camera": simulator.camera.describe(),
                  "scene": simulator.scene.name,
                  "simulated": {**frame_stats(frame.depth_uint16()), "render_ms": round(frame.render_ms, 1)}}
        if args.compare:
            from surfpatch.codec import load_grid
            report["real"] = {"file": args.compare, **frame_stats(load_grid(args.compare).z_mm)}
        print(json.dumps(report, indent=1, allow_nan=False))          # strict JSON: no NaN
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for index in range(args.frames):
            frame = simulator.render(index)
            if index == 0:
                _warn_if_empty(simulator, frame)
            write_frame(frame, simulator.camera, out, args.format)
            if (index + 1) % max(1, args.frames // 10) == 0 or index + 1 == args.frames:
                print(f"rendered {index + 1}/{args.frames} frames into {out}", file=sys.stderr)
    if args.publish:
        publish_to(args.publish, lambda socket: publish_frames(simulator, args.frames, socket, args.sensor_id,
                                                               args.wait), args.mode, args.wait)
    return 0


def _warn_if_empty(simulator, frame):
    """One line on stderr when a frame has no valid depth at all, saying why (0.6 wrote
    such frames without a word)."""
    why = simulator.why_empty(frame)
    if why:
        print(f"simulate: warning: {why}", file=sys.stderr)
