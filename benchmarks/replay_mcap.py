"""A recorded stream through the pipeline: a 300-frame MCAP replayed at 30 fps.

    python -m benchmarks.replay_mcap [--frames 300] [--fps 30] [--out results/replay_mcap.json]

The input MCAP holds real Kinect frames (the 5-frame sweep in ../shared/data when it
is there, else the bundled frame; cycled) as ``sensor_msgs/Image`` 16UC1 with their
``CameraInfo`` (the PCL Kinect intrinsics), written by the receiver's own recorder.
``surfpatch replay`` sends it to a real encoder (compact, 1 mm) and receiver
(``--record``); the figures are the frames lost, what the receiver's MCAP holds when
``rosbags`` reads it back, and the worst point error against the input in metres.
"""

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from surfpatch.codec import Camera, Grid
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.recorder import McapRecorder

ROOT = Path(__file__).resolve().parents[1]
CAMERA = Camera(525.0, 525.0, 319.5, 239.5, 640, 480, frame_id="camera_depth_optical_frame")


def kinect_frames():
    sweep = sorted((ROOT.parent / "shared" / "data" / "kinect_pcl").glob("capture000*_depth_mm.png"))
    paths = sweep or [ROOT / "examples" / "kinect_capture0001_depth_mm.png"]
    return [np.asarray(Image.open(path)) for path in paths], [path.name for path in paths]


def free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def write_input(path, frames, count, fps):
    recorder = McapRecorder(path, encoding="16UC1")
    start_ns = time.time_ns()
    for seq in range(count):
        depth = frames[seq % len(frames)]
        recorder.write("kinect", seq, start_ns + int(seq * 1e9 / fps), Grid.of_depth(depth, 1.0, 1.0, camera=CAMERA))
    recorder.close()


def read_output(path, frames):
    """(frames in the receiver's MCAP, worst point error in metres against the input)."""
    from rosbags.highlevel import AnyReader
    worst_m, count = 0.0, 0
    rays = np.linalg.norm(np.dstack([*CAMERA.rays(), np.ones((480, 640))]), axis=2)
    with AnyReader([path]) as reader:
        images = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/Image"]
        for connection, _, raw in reader.messages(connections=images):
            message = reader.deserialize(raw, connection.msgtype)
            z_mm = np.frombuffer(message.data.tobytes(), "<f4").reshape(480, 640) * 1000.0
            depth = frames[count % len(frames)]
            valid = depth > 0
            if not np.array_equal(~np.isnan(z_mm), valid):
                raise AssertionError(f"frame {count}: the invalid set changed")
            worst_m = max(worst_m, float(np.max(np.abs(z_mm[valid] - depth[valid]) * rays[valid])) / 1000.0)
            count += 1
    return count, worst_m


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "replay_mcap.json")
    args = parser.parse_args()
    frames, names = kinect_frames()
    work = Path(tempfile.mkdtemp(prefix="surfpatch-replay-"))
    write_input(work / "in.mcap", frames, args.frames, args.fps)
    port = free_port()
    encoder = DaemonProcess(["encoder", "--ingest", f"tcp://127.0.0.1:{port}", "--publish", "tcp://127.0.0.1:*",
                             "--max-error", "1", "--wait-subscribers", "1"], work / "encoder.log")
    receiver = None
    try:
        endpoint = encoder.wait_for("ready", 60)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", endpoint, "--out", str(work / "rx"),
                                  "--record", str(work / "out.mcap")], work / "receiver.log")
        receiver.wait_for("ready", 60)
        encoder.wait_for("ingesting", 30)
        started = time.monotonic()
        replay = subprocess.run([sys.executable, "-m", "surfpatch", "replay", str(work / "in.mcap"), "--endpoint",
                                 f"tcp://127.0.0.1:{port}", "--fps", f"{args.fps:g}", "--sensor", "kinect"],
                                capture_output=True, text=True, check=True)
        sent = json.loads(replay.stdout.strip().splitlines()[-1])
        deadline = time.monotonic() + 20
        lines = []
        while time.monotonic() < deadline and len(lines) < args.frames:
            path = work / "rx" / "frames.jsonl"
            lines = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
            time.sleep(0.2)
        elapsed_s = time.monotonic() - started
        receiver_summary = receiver.stop()
        receiver = None
        encoder_summary = encoder.stop()
    finally:
        encoder.kill()
        if receiver is not None:
            receiver.kill()
    recorded, worst_m = read_output(work / "out.mcap", frames)
    ok = [line for line in lines if line["ok"]]
    result = {"frames": args.frames, "fps": args.fps, "source_frames": names, "sent": sent,
              "reconstructed": len(ok), "lost": args.frames - len(ok), "encoder_drops": encoder_summary.get("drops"),
              "errors": {**encoder_summary.get("errors", {}), **receiver_summary.get("errors", {})},
              "recorded_frames": recorded, "worst_point_error_m": round(worst_m, 7),
              "input_mcap_bytes": (work / "in.mcap").stat().st_size, "output_mcap_bytes": (work / "out.mcap").stat().st_size,
              "record_bytes_mean": round(float(np.mean([line["record_bytes"] for line in ok])), 1) if ok else None,
              "elapsed_s": round(elapsed_s, 1)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    md = ["# A recorded stream through the pipeline", "",
          f"`python -m benchmarks.replay_mcap`: {args.frames} real Kinect frames ({', '.join(names)}, cycled) in an "
          f"MCAP (sensor_msgs/Image 16UC1 and CameraInfo), replayed with `surfpatch replay` at {args.fps:g} fps "
          "into a real encoder (compact, 1 mm) and receiver (`--record out.mcap`) on loopback.", "",
          "| frames sent | reconstructed | lost | errors | frames in the receiver's MCAP (rosbags) | "
          "worst point error m | record bytes mean | input / output MCAP MB |", "|---:|---:|---:|---|---:|---:|---:|---|",
          f"| {sent['frames_sent']} | {len(ok)} | {args.frames - len(ok)} | {result['errors'] or 'none'} | {recorded} | "
          f"{result['worst_point_error_m']} | {result['record_bytes_mean']} | "
          f"{result['input_mcap_bytes'] / 1e6:.1f} / {result['output_mcap_bytes'] / 1e6:.1f} |"]
    args.out.with_suffix(".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
