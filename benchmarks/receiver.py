"""The receiver at the camera's rate: densification beside decoding, the receiver's
sustained rate with densification on, a flood, and the demo.

    python -m benchmarks.receiver [--rounds 30] [--rates 30,60,...,210] [--frames 600]
                                  [--workers 2] [--out results/receiver.json]
    python -m benchmarks.receiver --render results/receiver.json     # only the .md again

Frames: the nine real 640 x 480 Kinect frames of ``../shared/data/kinect_pcl`` (the
simulator's tabletop frames without it), compact at 1 mm, with the Kinect's camera
(fx = fy = 525) as a depth camera sends them.

* **kernels**: in one process, CPU time of one thread, the same frame in the same
  round, rounds in shuffled order: the compact decode of the record, and
  ``densify(grid, 3 | 1, laplace)`` and ``densify(grid, 3, cubic)`` of its grid, with
  the camera (no bridging) and without (the paper's reading).  The targets are
  ratios to that decode: Laplace m = 3 <= 3, m = 1 <= 1.5, cubic m = 3 <= 1.
* **sustained**: a real ``surfpatch receiver --densify 3`` connected to a light sender
  of pre-encoded records (restamped and paced at each rate): records reconstructed,
  dropped as ``behind``, sequence gaps, the receiver's CPU per frame (the process and
  its threads, and its main thread alone, from /proc, start-up excluded), latency
  capture -> reconstructed, peak RSS.  A rate is sustained when every record is
  reconstructed.
* **flood**: 1,000 records at 200 fps, then 10 at 2 fps: every record is reconstructed
  or counted (behind, gap, error), the peak RSS, and how soon after the flood the
  new records come out.
* **demo**: ``surfpatch demo --frames 300 --fps 30 --densify 3``.

``--method directional`` runs the sustained and flood parts with the directional fill
(``results/receiver_directional.md``).
"""

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

from surfpatch.codec import Camera, CompactCodec, Grid, densify, warm_up
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.replay import open_publisher
from surfpatch.daemon.wire import pack_frame, pack_record, unpack

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data" / "kinect_pcl"
KINECT = dict(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
CONFIG = CompactCodec(1.0).get_config()
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
CASES = (("laplace_m3", 3, "laplace"), ("laplace_m1", 1, "laplace"), ("cubic_m3", 3, "cubic"))
TARGETS = {"laplace_m3": 3.0, "laplace_m1": 1.5, "cubic_m3": 1.0}


def real_frames():
    """(name, uint16 depth) of the real frames, or the simulator's when they are absent."""
    from PIL import Image
    paths = sorted(DATA.glob("*.png")) + sorted(DATA.glob("*.tiff"))
    if paths:
        return [(p.name, np.asarray(Image.open(p)).astype(np.uint16)) for p in paths]
    from surfpatch.simulators import build_simulator
    simulator = build_simulator("tabletop", "pinhole", "structured-light", seed=0)
    return [(f"tabletop_{i}", simulator.render(i).depth_uint16()) for i in range(9)]


# ------------------------------------------------------------------------- kernels
def kernels(frames, rounds):
    codec = CompactCodec(1.0)
    camera = Camera(**KINECT)
    rows = []
    for name, depth in frames:
        text = codec.encode(Grid.of_depth(depth, 1.0, 1.0, camera=camera))
        with_camera = codec.decode(text)
        bare = with_camera.replace(camera=None)
        steps = {"decode": lambda text=text: codec.decode(text)}
        for label, grid in (("camera", with_camera), ("bare", bare)):
            for case, m, method in CASES:
                steps[f"{case}_{label}"] = (lambda g=grid, m=m, method=method: densify(g, m, method))
        times = {key: [] for key in steps}
        for _ in range(rounds):
            order = list(steps)
            random.shuffle(order)
            for key in order:
                started = time.thread_time()
                steps[key]()
                times[key].append(time.thread_time() - started)
        median = {key: 1e3 * float(np.median(values)) for key, values in times.items()}
        row = {"frame": name, "decode_ms": round(median["decode"], 2)}
        for key in steps:
            if key != "decode":
                row[f"{key}_ms"] = round(median[key], 2)
                row[f"{key}_ratio"] = round(median[key] / median["decode"], 2)
        rows.append(row)
        print(f"  {name}: decode {row['decode_ms']} ms, " + ", ".join(
            f"{case} {row[f'{case}_camera_ratio']}x" for case, _, _ in CASES), file=sys.stderr)
    return rows


# ------------------------------------------------------------------------ a daemon
def records(frames):
    """The frames' record messages as the encoder publishes them (camera included)."""
    out = []
    for seq, (_, depth) in enumerate(frames):
        parts, _ = encode_frame(pack_frame(depth, sensor="cam0", seq=seq, capture_ns=1, camera=KINECT,
                                           pitch_mm=(1.0, 1.0)), CONFIG)
        message = unpack(parts)
        extra = {k: v for k, v in message.header.items()
                 if k not in ("sensor", "seq", "capture_ns", "shape", "codec", "dtype", "units", "payload_crc32c")}
        out.append((bytes(message.payload), message.header["shape"], extra))
    return out


def _stamped(record, seq):
    payload, shape, extra = record
    return pack_record(payload, sensor="cam0", seq=seq, capture_ns=time.time_ns(), shape=shape, codec=CONFIG,
                       **extra)


def cpu_s(pid, thread=None):
    """CPU seconds (user + system) of process ``pid`` (all its threads), or of one of
    its threads, from /proc."""
    path = f"/proc/{pid}/stat" if thread is None else f"/proc/{pid}/task/{thread}/stat"
    with open(path) as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * TICK_S


def peak_rss_mb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    return None


def run_receiver(recs, schedule, workers, densify_m, logs, label, method="laplace"):
    """Start a receiver, send ``schedule`` ((count, rate) phases) of records, and
    measure.  Returns the figures and the receiver's frames.jsonl lines."""
    context = zmq.Context()
    sender = open_publisher(context, "tcp://127.0.0.1:*")
    out = Path(tempfile.mkdtemp(prefix=f"{label}_", dir=logs))
    receiver = DaemonProcess(["receiver", "--connect", sender.getsockopt(zmq.LAST_ENDPOINT).decode(), "--out",
                              str(out), "--densify", str(densify_m), "--method", method, "--workers", str(workers)],
                             logs / f"{label}.log")
    try:
        receiver.wait_for("ready", 120)
        if not sender.poll(30000):
            raise RuntimeError("the receiver never subscribed")
        sender.recv()
        pid = receiver.process.pid
        cpu_ready, main_ready = cpu_s(pid), cpu_s(pid, pid)
        seq, phase_ends = 0, []
        for count, rate in schedule:
            start = time.monotonic()
            for index in range(count):
                due = start + index / rate
                now = time.monotonic()
                if now < due:
                    time.sleep(due - now)
                sender.send_multipart(_stamped(recs[seq % len(recs)], seq), copy=False)
                seq += 1
            phase_ends.append((seq, time.time_ns()))
        deadline = time.monotonic() + 20
        lines = []
        while time.monotonic() < deadline:
            lines = _lines(out)
            if len(lines) >= seq:
                break
            time.sleep(0.2)
        cpu, main_cpu = cpu_s(pid) - cpu_ready, cpu_s(pid, pid) - main_ready
        rss = peak_rss_mb(pid)
    finally:
        summary = receiver.stop()
        sender.close(linger=0)
        context.destroy(linger=0)
    lines = _lines(out)
    ok = [line for line in lines if line["ok"]]
    latency = np.array([line["latency_ms"] for line in ok]) if ok else np.array([np.nan])
    figures = {"sent": seq, "reconstructed": summary["records"], "behind": summary.get("drops", {}).get("behind", 0),
               "sequence_gaps": summary["sequence_gaps"], "errors": sum(summary["errors"].values()),
               "receiver_cpu_ms_per_frame": round(1e3 * cpu / max(1, len(ok)), 2),
               "main_thread_cpu_ms_per_frame": round(1e3 * main_cpu / max(1, len(ok)), 2),
               "latency_p50_ms": round(float(np.percentile(latency, 50)), 1),
               "latency_p99_ms": round(float(np.percentile(latency, 99)), 1), "peak_rss_mb": rss}
    return figures, lines, phase_ends


def _lines(out):
    path = out / "frames.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def sustained(recs, rates, count, workers, logs, method="laplace"):
    rows = []
    for rate in rates:
        figures, _, _ = run_receiver(recs, [(count, rate)], workers, 3, logs, f"sustained_{rate:g}", method)
        figures.update(rate_fps=rate, sustained=figures["reconstructed"] == figures["sent"])
        rows.append(figures)
        print(f"  {rate:g} fps: {figures['reconstructed']}/{figures['sent']} reconstructed, behind "
              f"{figures['behind']}, {figures['receiver_cpu_ms_per_frame']} ms CPU a frame, p99 "
              f"{figures['latency_p99_ms']} ms", file=sys.stderr)
    return rows


def flood(recs, workers, logs, method="laplace"):
    figures, lines, ends = run_receiver(recs, [(1000, 200.0), (10, 2.0)], workers, 3, logs, "flood", method)
    flood_end_seq = ends[0][0]
    after = [line for line in lines if line.get("ok") and line["seq"] >= flood_end_seq]
    accounted = figures["reconstructed"] + figures["behind"] + figures["sequence_gaps"] + figures["errors"]
    figures.update(after_flood_reconstructed=len(after), after_flood_sent=10,
                   after_flood_latency_max_ms=max((line["latency_ms"] for line in after), default=None),
                   accounted=accounted, every_record_accounted=accounted == figures["sent"])
    print(f"  flood: {figures}", file=sys.stderr)
    return figures


def demo(logs, frames=300):
    out = Path(tempfile.mkdtemp(prefix="demo_", dir=logs))
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "surfpatch", "demo", "--frames", str(frames), "--fps", "30",
                             "--densify", "3", "--out", str(out), "--json"], capture_output=True, text=True,
                            timeout=1200)
    summary = json.loads(result.stdout) if result.stdout.strip() else {}
    keep = ("frames_sent", "frames_reconstructed", "frames_dropped", "errors", "latency_p50_ms", "latency_p99_ms",
            "receiver_cpu_ms_per_frame", "encoder_cpu_ms_per_frame", "frames_late")
    figures = {key: summary.get(key) for key in keep}
    figures.update(exit_status=result.returncode, wall_s=round(time.monotonic() - started, 1),
                   stderr_tail=result.stderr.strip().splitlines()[-1:] if result.returncode else [])
    print(f"  demo: {figures}", file=sys.stderr)
    return figures


# -------------------------------------------------------------------------- report
def render_md(result):
    lines = ["# The receiver at the camera's rate", "",
             f"`python -m benchmarks.receiver` on this machine ({result['machine']}); frames: {result['frames']}.",
             "Kernels: CPU time of one thread, median over "
             f"{result['rounds']} shuffled rounds; ratios are to the compact decode of the same record in the same "
             "round (targets: Laplace m = 3 <= 3, m = 1 <= 1.5, cubic m = 3 <= 1).", "",
             "| frame | decode ms | Laplace m=3 | Laplace m=1 | cubic m=3 | the same without a camera |",
             "|---|---|---|---|---|---|"]
    for row in result["kernels"]:
        cells = [f"{row[f'{case}_camera_ms']} ms ({row[f'{case}_camera_ratio']}x)" for case, _, _ in CASES]
        bare = ", ".join(f"{row[f'{case}_bare_ratio']}x" for case, _, _ in CASES)
        lines.append(f"| {row['frame']} | {row['decode_ms']} | " + " | ".join(cells) + f" | {bare} |")
    lines += ["", "Ranges over the frames (with a camera, and without):", ""]
    for case, _, _ in CASES:
        for label in ("camera", "bare"):
            values = [row[f"{case}_{label}_ratio"] for row in result["kernels"]]
            met = sum(v <= TARGETS[case] for v in values)
            lines.append(f"- {case} ({label}): {min(values)}-{max(values)} x decode; target <= {TARGETS[case]}: "
                         f"{met} of {len(values)}")
    method = result.get("method", "laplace")
    command = f"surfpatch receiver --densify 3 --method {method} --workers {result['workers']}"
    lines += ["", f"## Sustained rate (`{command}`)", "",
              "| rate fps | sent | reconstructed | behind | gaps | CPU ms a frame | of it, main thread | p50 ms | "
              "p99 ms | peak RSS MB |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in result["sustained"]:
        lines.append(f"| {row['rate_fps']:g} | {row['sent']} | {row['reconstructed']} | {row['behind']} | "
                     f"{row['sequence_gaps']} | {row['receiver_cpu_ms_per_frame']} | "
                     f"{row['main_thread_cpu_ms_per_frame']} | {row['latency_p50_ms']} | {row['latency_p99_ms']} | "
                     f"{row['peak_rss_mb']} |")
    f = result["flood"]
    lines += ["", "## Flood: 1,000 records at 200 fps, then 10 at 2 fps", "",
              f"- sent {f['sent']}: reconstructed {f['reconstructed']}, behind {f['behind']}, gaps "
              f"{f['sequence_gaps']}, errors {f['errors']}: every record accounted for: {f['every_record_accounted']}",
              f"- after the flood: {f['after_flood_reconstructed']} of {f['after_flood_sent']} reconstructed, "
              f"the slowest {f['after_flood_latency_max_ms']} ms after capture",
              f"- peak RSS {f['peak_rss_mb']} MB; CPU {f['receiver_cpu_ms_per_frame']} ms a reconstructed frame"]
    if result.get("demo"):
        d = result["demo"]
        lines += ["", "## `surfpatch demo --frames 300 --fps 30 --densify 3`", "",
                  f"- exit status {d['exit_status']}: {d['frames_reconstructed']} of {d['frames_sent']} "
                  f"reconstructed, {d['frames_dropped']} dropped, {d['errors']} errors",
                  f"- latency p50 {d['latency_p50_ms']} ms, p99 {d['latency_p99_ms']} ms; receiver "
                  f"{d['receiver_cpu_ms_per_frame']} ms CPU a frame, encoder {d['encoder_cpu_ms_per_frame']}"]
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=30)
    parser.add_argument("--rates", default="30,60,90,120,150,180,210")
    parser.add_argument("--frames", type=int, default=600, help="records per sustained rate")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-demo", action="store_true")
    parser.add_argument("--method", default="laplace", help="the receiver's --method in the sustained and flood runs")
    parser.add_argument("--out", default=str(ROOT / "results" / "receiver.json"))
    parser.add_argument("--render", metavar="JSON", help="only write the .md of a result file")
    args = parser.parse_args()
    if args.render:
        result = json.loads(Path(args.render).read_text())
    else:
        warm_up()
        frames = real_frames()
        logs = Path(tempfile.mkdtemp(prefix="receiver_bench_"))
        print("kernels", file=sys.stderr)
        result = {"machine": f"{os.cpu_count()} cores", "rounds": args.rounds, "workers": args.workers,
                  "method": args.method,
                  "frames": f"{len(frames)} x 640 x 480, " + ("real Kinect frames" if DATA.exists() else "simulated")}
        result["kernels"] = kernels(frames, args.rounds)
        recs = records(frames)
        print("sustained", file=sys.stderr)
        result["sustained"] = sustained(recs, [float(r) for r in args.rates.split(",")], args.frames, args.workers,
                                        logs, args.method)
        print("flood", file=sys.stderr)
        result["flood"] = flood(recs, args.workers, logs, args.method)
        if not args.no_demo:
            result["demo"] = demo(logs)
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    Path(args.out if not args.render else args.render).with_suffix(".md").write_text(render_md(result))


if __name__ == "__main__":
    main()
