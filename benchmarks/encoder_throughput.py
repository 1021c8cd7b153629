"""Encoder daemon throughput: the highest sustained rate with zero drops.

    python benchmarks/encoder_throughput.py [--q 20] [--transform dct] [--frames 300]
                                            [--rates 20,30,40,50,60] [--out results/encoder_throughput]
    python benchmarks/encoder_throughput.py --profile compact --max-error 1 ...

Pre-renders structured-light tabletop frames (640 x 480), then for each rate streams
them to a real `surfpatch encoder` process over tcp://127.0.0.1 while a light
subscriber counts the records; reports records, drops, encode time and the encoder's
CPU time per frame (its own and its workers', from wait4).  No receiver runs, so the
machine's two cores are the encoder's, as beside a scanner.
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import zmq

from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.replay import open_publisher, publish_stream
from surfpatch.simulators import build_simulator, frame_pitch_mm


def run_rate(frames, fields, rate, codec_args, workers, log_dir):
    context = zmq.Context()
    source = open_publisher(context, "tcp://127.0.0.1:*")
    encoder = DaemonProcess(["encoder", "--ingest", source.getsockopt(zmq.LAST_ENDPOINT).decode(), "--publish",
                       "tcp://127.0.0.1:*", *codec_args, "--workers", str(workers),
                       "--wait-subscribers", "1", "--max-inflight", str(4 * workers), "--log-format", "json"],
                      log_dir / f"encoder_{rate}.log")
    counter = context.socket(zmq.SUB)
    counter.setsockopt(zmq.LINGER, 0)
    counter.setsockopt(zmq.RCVHWM, 100000)
    counter.setsockopt(zmq.SUBSCRIBE, b"record.")
    try:
        counter.connect(encoder.wait_for("ready", 60)["publish"])
        encoder.wait_for("ingesting", 30)
        summary = publish_stream(source, zip(frames, fields), rate, "bench", 30, len(frames), progress=False)
        received, deadline = 0, time.monotonic() + 10
        while received < len(frames) and time.monotonic() < deadline:
            if counter.poll(200):
                counter.recv_multipart()
                received += 1
                deadline = time.monotonic() + 3
    finally:
        result = encoder.stop()
        counter.close()
        context.term()
    return {"rate_fps": rate, "achieved_fps": summary["achieved_fps"], "frames": len(frames),
            "records": received, "drops": result.get("drops", {}), "errors": result.get("errors", {}),
            "encode_ms_mean": round(result.get("encode_ms_mean") or 0, 2),
            "encoder_cpu_ms_per_frame": round(1e3 * encoder.cpu_s / max(1, result.get("records_out", 1)), 2)}


def sustained_rate(rows):
    """The highest rate at which this run and every slower run lost nothing."""
    best = None
    for row in sorted(rows, key=lambda r: r["rate_fps"]):
        if row["records"] != row["frames"] or row["drops"] or row["errors"]:
            break
        best = row["rate_fps"]
    return best


def main(argv=None):
    root = Path(__file__).resolve().parent.parent
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--profile", choices=("paper", "compact"), default="paper")
    parser.add_argument("--q", type=int, default=20)
    parser.add_argument("--transform", default="dct")
    parser.add_argument("--max-error", type=float, default=1.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--rates", default="20,30,40,50,60")
    parser.add_argument("--out", type=Path, default=root / "results" / "encoder_throughput")
    args = parser.parse_args(argv)
    sim = build_simulator("tabletop", "pinhole", "structured-light", seed=0)
    distinct = [sim.render(i) for i in range(30)]         # 30 distinct noisy frames, cycled
    frames = [distinct[i % 30].depth_uint16() for i in range(args.frames)]
    fields = [{"pitch_mm": frame_pitch_mm(distinct[i % 30], sim.camera)} for i in range(args.frames)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    logs = Path(tempfile.mkdtemp(prefix="surfpatch-bench-"))
    if args.profile == "paper":
        codec_args = ["--profile", "paper", "--transform", args.transform, "--q", str(args.q)]
        settings, suffix = {"transform": args.transform, "q": args.q}, f"{args.transform}_q{args.q}"
    else:
        codec_args = ["--profile", "compact", "--max-error", str(args.max_error)]
        settings, suffix = {"profile": "compact", "max_error_mm": args.max_error}, f"compact_{args.max_error:g}mm"
    rows = []
    for rate in (float(r) for r in args.rates.split(",")):
        rows.append(run_rate(frames, fields, rate, codec_args, args.workers, logs))
        print(json.dumps(rows[-1]), file=sys.stderr)
    result = {**settings, "workers": args.workers, "runs": rows, "highest_rate_without_drops_fps": sustained_rate(rows)}
    Path(f"{args.out}_{suffix}.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}))


if __name__ == "__main__":
    main()
