"""The streaming pipeline in steady state: what the daemons cost beside their codec.

    python benchmarks/pipeline.py [--frames 1800] [--rates 30,60,90] [--runs 3] [--workers 2]
                                  [--out results/pipeline.json]

Frames: 640 x 480 structured-light tabletop frames from the simulator (30 distinct
renders, cycled), compact profile at 1 mm.  In one run it measures:

* **in process**: the CPU time of the workers' step (``encode_frame``: unpack, frame to
  grid, encode, pack) and of the receiver's (``reconstruct``), and of the bare codec
  (``encode`` / ``decode`` of the grid), per frame, median over the frames;
* **the encoder alone** at each rate (a light subscriber counts the records): start-up
  (wall time and CPU to READY), then its steady CPU per frame (the encoder process and
  its workers, read from /proc after READY and before the stop, so start-up is out),
  drops by reason, and latency capture -> record published (p50, p99);
* **the whole pipeline** (encoder and receiver) at each rate: each daemon's steady CPU
  per frame, drops, latency capture -> reconstructed (the receiver's frames.jsonl).

Each rate is run ``--runs`` times; the JSON keeps every run and the medians.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

from surfpatch.codec import get_codec, profile_codec
from surfpatch.daemon.encoder import encode_frame
from surfpatch.daemon.frames import frame_grid
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.receiver import reconstruct
from surfpatch.daemon.replay import open_publisher, publish_stream
from surfpatch.daemon.wire import pack_frame, unpack

CODEC_ARGS = ["--profile", "compact", "--max-error", "1"]
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def own_cpu_s(pid):
    """CPU seconds (user + system) of ``pid`` alone, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * TICK_S


def tree_cpu_s(pid):
    """CPU seconds (user + system) of ``pid`` and every live descendant, from /proc."""
    parents, cpu = {}, {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(entry)] = int(fields[1])
        cpu[int(entry)] = (int(fields[11]) + int(fields[12])) * TICK_S
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, pp in parents.items() if pp == parent and p not in tree]
        tree.update(children)
        frontier += children
    return sum(cpu.get(p, 0.0) for p in tree)


def render(count):
    from surfpatch.simulators import build_simulator, frame_pitch_mm
    simulator = build_simulator("tabletop", "pinhole", "structured-light", seed=0)
    distinct = [simulator.render(i) for i in range(30)]
    frames = [distinct[i % 30].depth_uint16() for i in range(count)]
    fields = [{"pitch_mm": frame_pitch_mm(distinct[i % 30], simulator.camera)} for i in range(count)]
    return frames, fields


def _frame_messages(frames, fields, count):
    return [pack_frame(depth, sensor="bench", seq=seq, capture_ns=time.time_ns(), **extra)
            for seq, (depth, extra) in enumerate(zip(frames[:count], fields[:count]))]


def in_process(frames, fields, config):
    """Median CPU ms per frame of the workers' step, the receiver's, and the bare codec,
    each frame straight after the last (caches warm)."""
    codec = get_codec(config)
    times = {"encode_frame": [], "reconstruct": [], "codec_encode": [], "codec_decode": [], "frame_grid": []}
    for parts in _frame_messages(frames, fields, 60):
        for name, call in (("frame_grid", lambda: frame_grid(unpack(parts))),
                           ("encode_frame", lambda: encode_frame(parts, config))):
            started = time.process_time()
            result = call()
            times[name].append(time.process_time() - started)
        record_parts = result[0]
        started = time.process_time()
        reconstruct(record_parts)
        times["reconstruct"].append(time.process_time() - started)
        grid = frame_grid(unpack(parts))
        started = time.process_time()
        text = codec.encode(grid)
        times["codec_encode"].append(time.process_time() - started)
        started = time.process_time()
        codec.decode(text)
        times["codec_decode"].append(time.process_time() - started)
    return {f"{name}_cpu_ms": round(1e3 * float(np.median(values[5:])), 2) for name, values in times.items()}


def _paced(step, items, rate, threads):
    """Mean thread CPU ms of ``step(item)`` when ``threads`` threads take every
    ``threads``-th item of a stream at ``rate`` (each idle in between), as a pool does."""
    period_s = 1.0 / rate
    cpu_s = [[] for _ in range(threads)]

    def run(index):
        start = time.monotonic()
        for n in range(index, len(items), threads):
            time.sleep(max(0.0, start + n * period_s - time.monotonic()))
            started = time.thread_time()
            step(items[n])
            cpu_s[index].append(time.thread_time() - started)

    import threading
    pool = [threading.Thread(target=run, args=(index,)) for index in range(threads)]
    for thread in pool:
        thread.start()
    for thread in pool:
        thread.join()
    return round(1e3 * float(np.mean(sum(cpu_s, []))), 2)


def in_process_paced(frames, fields, config, rates, workers, count=300):
    """The same steps at the stream's pace, without a daemon: a frame that arrives
    after an idle gap finds the caches cold, and costs more than one straight after
    another (measured: 1.4 x for the encode step at 30 fps)."""
    messages = _frame_messages(frames, fields, count)
    records = [encode_frame(parts, config)[0] for parts in messages]
    out = {}
    for rate in rates:
        out[f"{rate:g}"] = {
            "encode_frame_cpu_ms": _paced(lambda parts: encode_frame(parts, config), messages, rate, workers),
            "reconstruct_cpu_ms": _paced(reconstruct, records, rate, 1)}
    return out


def _start(args, log):
    started = time.monotonic()
    daemon = DaemonProcess(args, log)
    ready = daemon.wait_for("ready", 120)
    return daemon, ready, {"startup_s": round(time.monotonic() - started, 2),
                           "startup_cpu_s": round(tree_cpu_s(daemon.process.pid), 2)}


def _percentiles(latencies_ms):
    if not latencies_ms:
        return {"latency_p50_ms": None, "latency_p99_ms": None}
    values = np.array(latencies_ms)
    return {"latency_p50_ms": round(float(np.percentile(values, 50)), 1),
            "latency_p99_ms": round(float(np.percentile(values, 99)), 1)}


def _encoder_args(source, workers, kind):
    return ["encoder", "--ingest", source.getsockopt(zmq.LAST_ENDPOINT).decode(), "--publish", "tcp://127.0.0.1:*",
            *CODEC_ARGS, "--workers", str(workers), "--worker-kind", kind, "--wait-subscribers", "1",
            "--max-inflight", str(4 * workers)]


def encoder_alone(frames, fields, rate, workers, kind, logs):
    context = zmq.Context()
    source = open_publisher(context, "tcp://127.0.0.1:*")
    encoder, ready, startup = _start(_encoder_args(source, workers, kind), logs / f"encoder_{kind}_{rate:g}.log")
    counter = context.socket(zmq.SUB)
    counter.setsockopt(zmq.LINGER, 0)
    counter.setsockopt(zmq.RCVHWM, 100000)
    counter.setsockopt(zmq.SUBSCRIBE, b"record.")
    latencies = []
    try:
        counter.connect(ready["publish"])
        encoder.wait_for("ingesting", 30)
        cpu_ready, main_ready = tree_cpu_s(encoder.process.pid), own_cpu_s(encoder.process.pid)
        done = {}
        import threading
        streamer = threading.Thread(target=lambda: done.update(publish_stream(
            source, zip(frames, fields), rate, "bench", 30, len(frames), progress=False)))
        streamer.start()
        deadline = None
        while len(latencies) < len(frames):
            if counter.poll(200):
                message = unpack(counter.recv_multipart())
                latencies.append((time.time_ns() - message.capture_ns) / 1e6)
                deadline = None
            elif not streamer.is_alive():
                deadline = deadline or time.monotonic() + 5
                if time.monotonic() > deadline:
                    break
        streamer.join()
        cpu_steady = tree_cpu_s(encoder.process.pid) - cpu_ready
        main_steady = own_cpu_s(encoder.process.pid) - main_ready
    finally:
        summary = encoder.stop()
        counter.close()
        context.term()
    return {"rate_fps": rate, "frames": len(frames), "records": len(latencies), "drops": summary.get("drops", {}),
            "errors": summary.get("errors", {}), "achieved_fps": done.get("achieved_fps"),
            "encoder_cpu_ms_per_frame": round(1e3 * cpu_steady / max(1, len(latencies)), 2),
            "main_process_cpu_ms_per_frame": round(1e3 * main_steady / max(1, len(latencies)), 2),
            **_percentiles(latencies), **startup}


def whole_pipeline(frames, fields, rate, workers, kind, logs):
    context = zmq.Context()
    source = open_publisher(context, "tcp://127.0.0.1:*")
    out = Path(tempfile.mkdtemp(prefix=f"rx_{rate:g}_", dir=logs))       # a fresh frames.jsonl each run
    encoder, ready, encoder_startup = _start(_encoder_args(source, workers, kind),
                                             logs / f"pipeline_encoder_{kind}_{rate:g}.log")
    receiver = None
    try:
        receiver, _, receiver_startup = _start(["receiver", "--connect", ready["publish"], "--out", str(out)],
                                               logs / f"pipeline_receiver_{rate:g}.log")
        encoder.wait_for("ingesting", 30)
        cpu_ready = (tree_cpu_s(encoder.process.pid), tree_cpu_s(receiver.process.pid))
        done = publish_stream(source, zip(frames, fields), rate, "bench", 30, len(frames), progress=False)
        lines, deadline = [], time.monotonic() + 10
        while time.monotonic() < deadline:
            lines = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
            if len(lines) >= len(frames):
                break
            time.sleep(0.2)
        cpu = (tree_cpu_s(encoder.process.pid) - cpu_ready[0], tree_cpu_s(receiver.process.pid) - cpu_ready[1])
    finally:
        encoder_summary = encoder.stop()
        receiver_summary = receiver.stop() if receiver else {}
        context.term()
    ok = [line for line in lines if line["ok"]]
    return {"rate_fps": rate, "frames": len(frames), "reconstructed": len(ok),
            "lost": len(frames) - len(ok), "encoder_drops": encoder_summary.get("drops", {}),
            "errors": {**encoder_summary.get("errors", {}), **receiver_summary.get("errors", {})},
            "achieved_fps": done.get("achieved_fps"),
            "encoder_cpu_ms_per_frame": round(1e3 * cpu[0] / max(1, len(ok)), 2),
            "receiver_cpu_ms_per_frame": round(1e3 * cpu[1] / max(1, len(ok)), 2),
            **_percentiles([line["latency_ms"] for line in ok]),
            "encoder_startup_s": encoder_startup["startup_s"], "receiver_startup_s": receiver_startup["startup_s"]}


def _median_rows(runs, keys):
    return {key: float(np.median([run[key] for run in runs])) for key in keys
            if all(run.get(key) is not None for run in runs)}


def render_md(result):
    """results/pipeline.md from the JSON (``--render JSON`` rewrites it alone)."""
    p = result["in_process"]
    lines = ["# The pipeline in steady state", "",
             f"`python benchmarks/pipeline.py --frames {result['frames']}`: 640 x 480 structured-light frames, "
             f"compact 1 mm, {result['workers']} workers, {result['cpus']} cores; medians of "
             f"{len(next(iter(result['encoder'].values()))['runs'])} runs per rate. CPU per frame is read from "
             "/proc after READY and before the stop (start-up excluded), for the daemon and its workers.", "",
             "## In process (the same frames)", "",
             "| step | CPU ms per frame |", "|---|---:|"]
    for key, label in (("frame_grid_cpu_ms", "frame message to grid"), ("codec_encode_cpu_ms", "codec encode"),
                       ("encode_frame_cpu_ms", "the workers' step (unpack, grid, encode, pack)"),
                       ("codec_decode_cpu_ms", "codec decode"), ("reconstruct_cpu_ms", "the receiver's step")):
        lines.append(f"| {label} | {p[key]} |")
    lines += ["", "## The encoder alone", "",
              "| rate fps | records of frames | drops | CPU ms per frame (main) | x in-process step | "
              "latency p50 / p99 ms | start-up s (CPU s) |", "|---:|---|---|---:|---:|---|---|"]
    for rate, entry in result["encoder"].items():
        m, runs = entry["median"], entry["runs"]
        drops = sum(sum(run["drops"].values()) for run in runs)
        lines.append(f"| {rate} | {int(m['records'])} of {result['frames']} | {drops} in {len(runs)} runs | "
                     f"{m['encoder_cpu_ms_per_frame']:.2f} ({m['main_process_cpu_ms_per_frame']:.2f}) | "
                     f"{m['cpu_vs_in_process']} | {m['latency_p50_ms']} / {m['latency_p99_ms']} | "
                     f"{m['startup_s']:.2f} ({m['startup_cpu_s']:.2f}) |")
    lines += ["", "## Encoder and receiver", "",
              "| rate fps | reconstructed | lost | encoder CPU ms (x step) | receiver CPU ms (x step) | "
              "latency p50 / p99 ms |", "|---:|---|---|---|---|---|"]
    for rate, entry in result["pipeline"].items():
        m = entry["median"]
        lines.append(f"| {rate} | {int(m['reconstructed'])} | {int(m['lost'])} | "
                     f"{m['encoder_cpu_ms_per_frame']:.2f} ({m['encoder_cpu_vs_in_process']}) | "
                     f"{m['receiver_cpu_ms_per_frame']:.2f} ({m['receiver_cpu_vs_in_process']}) | "
                     f"{m['latency_p50_ms']} / {m['latency_p99_ms']} |")
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1800)
    parser.add_argument("--rates", default="30,60,90")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--pipeline-rates", default="30")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "pipeline.json")
    parser.add_argument("--render", type=Path, metavar="JSON", help="only rewrite the .md beside JSON")
    args = parser.parse_args()
    if args.render:
        args.render.with_suffix(".md").write_text(render_md(json.loads(args.render.read_text())))
        return
    frames, fields = render(args.frames)
    config = profile_codec("compact", max_error_mm=1.0).get_config()
    from surfpatch.codec import warm_up
    warm_up()
    result = {"frames": args.frames, "workers": args.workers, "cpus": os.cpu_count(),
              "in_process": in_process(frames, fields, config), "encoder": {}, "pipeline": {}}
    print(json.dumps(result["in_process"]), file=sys.stderr)
    logs = Path(tempfile.mkdtemp(prefix="surfpatch-pipeline-"))
    for rate in (float(r) for r in args.rates.split(",")):
        runs = [encoder_alone(frames, fields, rate, args.workers, logs) for _ in range(args.runs)]
        for run in runs:
            print(json.dumps(run), file=sys.stderr)
        result["encoder"][f"{rate:g}"] = {"runs": runs, "median": _median_rows(runs, (
            "records", "encoder_cpu_ms_per_frame", "main_process_cpu_ms_per_frame", "latency_p50_ms", "latency_p99_ms", "startup_s",
            "startup_cpu_s"))}
    for rate in (float(r) for r in args.pipeline_rates.split(",")):
        runs = [whole_pipeline(frames, fields, rate, args.workers, logs) for _ in range(args.runs)]
        for run in runs:
            print(json.dumps(run), file=sys.stderr)
        result["pipeline"][f"{rate:g}"] = {"runs": runs, "median": _median_rows(runs, (
            "reconstructed", "lost", "encoder_cpu_ms_per_frame", "receiver_cpu_ms_per_frame", "latency_p50_ms",
            "latency_p99_ms"))}
    encode_ms = result["in_process"]["encode_frame_cpu_ms"]
    decode_ms = result["in_process"]["reconstruct_cpu_ms"]
    for rate, entry in result["encoder"].items():
        entry["median"]["cpu_vs_in_process"] = round(entry["median"]["encoder_cpu_ms_per_frame"] / encode_ms, 2)
    for rate, entry in result["pipeline"].items():
        entry["median"]["encoder_cpu_vs_in_process"] = round(entry["median"]["encoder_cpu_ms_per_frame"] / encode_ms, 2)
        entry["median"]["receiver_cpu_vs_in_process"] = round(entry["median"]["receiver_cpu_ms_per_frame"] / decode_ms, 2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(render_md(result))
    print(json.dumps({"in_process": result["in_process"],
                      "encoder": {r: e["median"] for r, e in result["encoder"].items()},
                      "pipeline": {r: e["median"] for r, e in result["pipeline"].items()}}, indent=1))


if __name__ == "__main__":
    main()
