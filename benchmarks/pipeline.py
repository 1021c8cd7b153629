"""The streaming pipeline in steady state: what the daemons cost beside their codec.

    python -m benchmarks.pipeline [--frames 1800] [--rates 30,60,90] [--runs 3] [--workers 2]
                                  [--kinds threads,processes] [--sweep 120,180,240,300]
                                  [--out results/pipeline.json]
    python -m benchmarks.pipeline --render results/pipeline.json     # only the .md again

Frames: 640 x 480 structured-light tabletop frames from the simulator (30 distinct
renders, cycled), compact profile at 1 mm.  In one run it measures:

* **in process**: the CPU time of the workers' step (``encode_frame``: unpack, frame to
  grid, encode, pack) and of the receiver's (``reconstruct``), and of the bare codec
  (``encode`` / ``decode`` of the grid), per frame: back to back (the median), and at
  each rate's pace (the mean, ``--workers`` threads taking turns as the pool does).  A
  frame after an idle gap finds the caches cold and costs more; the daemons see that
  pace, so both figures are kept and the daemons are compared with each;
* **the encoder alone**, for each worker kind, at each rate (a light subscriber counts
  the records): start-up (wall time and CPU to READY), then its steady CPU per frame
  (the encoder process and its workers, read from /proc after READY and before the
  stop, so start-up is out; the main thread's share apart), drops by reason, and latency capture -> record published
  (p50, p99);
* **the highest rate the encoder sustains** (the first kind): ``--sweep`` rates of 600
  frames each, until one drops a frame or the scanner stand-in cannot send that fast;
* **the whole pipeline** (encoder and receiver, ``--workers`` threads each, the receiver
  densifying with ``--densify``) at each ``--pipeline-rates``: each
  daemon's steady CPU per frame, drops, latency capture -> reconstructed (the
  receiver's frames.jsonl).

Each rate is run ``--runs`` times; the JSON keeps every run and the medians.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zmq

from surfpatch.codec import get_codec, profile_codec
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.grids import frame_grid
from surfpatch.daemon.process import DaemonProcess
from surfpatch.daemon.receiver import reconstruct
from surfpatch.daemon.replay import open_publisher, publish_stream
from surfpatch.daemon.wire import pack_frame, unpack



@dataclass(frozen=True)
class Setup:
    """How the daemons run: codec options, workers and their kind, where logs go."""
    codec_args: tuple
    workers: int
    kind: str
    logs: Path
    densify: int = 0            # the receiver's --densify (and the in-process receiver step's)

    def with_kind(self, kind):
        return Setup(self.codec_args, self.workers, kind, self.logs, self.densify)
TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def main_thread_cpu_s(pid):
    """CPU seconds (user + system) of the main thread of ``pid``, from /proc."""
    with open(f"/proc/{pid}/task/{pid}/stat") as f:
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


def frame_messages(frames, fields, count):
    return [pack_frame(depth, sensor="bench", seq=seq, capture_ns=time.time_ns(), **extra)
            for seq, (depth, extra) in enumerate(zip(frames[:count], fields[:count]))]


def in_process(frames, fields, config, densify_m=0):
    """Median CPU ms per frame of the workers' step, the receiver's, and the bare codec,
    each frame straight after the last (caches warm)."""
    codec = get_codec(config)
    times = {"encode_frame": [], "reconstruct": [], "codec_encode": [], "codec_decode": [], "frame_grid": []}
    for parts in frame_messages(frames, fields, 60):
        for name, call in (("frame_grid", lambda: frame_grid(unpack(parts))),
                           ("encode_frame", lambda: encode_frame(parts, config))):
            started = time.process_time()
            result = call()
            times[name].append(time.process_time() - started)
        record_parts = result[0]
        started = time.process_time()
        reconstruct(record_parts, densify_m=densify_m)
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
    return round(1e3 * float(np.mean([cpu for per_thread in cpu_s for cpu in per_thread])), 2)


def in_process_paced(frames, fields, config, rates, workers, count=300, densify_m=0):
    """The same steps at the stream's pace, without a daemon: a frame that arrives
    after an idle gap finds the caches cold, and costs more than one straight after
    another (measured: 1.4 x for the encode step at 30 fps)."""
    messages = frame_messages(frames, fields, count)
    records = [encode_frame(parts, config)[0] for parts in messages]
    out = {}
    for rate in rates:
        out[f"{rate:g}"] = {
            "encode_frame_cpu_ms": _paced(lambda parts: encode_frame(parts, config), messages, rate, workers),
            "reconstruct_cpu_ms": _paced(lambda parts: reconstruct(parts, densify_m=densify_m), records, rate,
                                         workers)}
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


def _encoder_args(source, setup):
    return ["encoder", "--ingest", source.getsockopt(zmq.LAST_ENDPOINT).decode(), "--publish", "tcp://127.0.0.1:*",
            *setup.codec_args, "--workers", str(setup.workers), "--worker-kind", setup.kind, "--wait-subscribers", "1",
            "--max-inflight", str(4 * setup.workers)]


def encoder_alone(frames, fields, rate, setup):
    context = zmq.Context()
    source = open_publisher(context, "tcp://127.0.0.1:*")
    encoder, ready, startup = _start(_encoder_args(source, setup), setup.logs / f"encoder_{setup.kind}_{rate:g}.log")
    counter = context.socket(zmq.SUB)
    counter.setsockopt(zmq.LINGER, 0)
    counter.setsockopt(zmq.RCVHWM, 100000)
    counter.setsockopt(zmq.SUBSCRIBE, b"record.")
    latencies = []
    try:
        counter.connect(ready["publish"])
        encoder.wait_for("ingesting", 30)
        cpu_ready, main_ready = tree_cpu_s(encoder.process.pid), main_thread_cpu_s(encoder.process.pid)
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
        main_steady = main_thread_cpu_s(encoder.process.pid) - main_ready
    finally:
        summary = encoder.stop()
        counter.close()
        context.term()
    return {"rate_fps": rate, "frames": len(frames), "records": len(latencies), "drops": summary.get("drops", {}),
            "errors": summary.get("errors", {}), "achieved_fps": done.get("achieved_fps"),
            "encoder_cpu_ms_per_frame": round(1e3 * cpu_steady / max(1, len(latencies)), 2),
            "main_thread_cpu_ms_per_frame": round(1e3 * main_steady / max(1, len(latencies)), 2),
            **_percentiles(latencies), **startup}


def whole_pipeline(frames, fields, rate, setup):
    context = zmq.Context()
    source = open_publisher(context, "tcp://127.0.0.1:*")
    out = Path(tempfile.mkdtemp(prefix=f"rx_{rate:g}_", dir=setup.logs))       # a fresh frames.jsonl each run
    encoder, ready, encoder_startup = _start(_encoder_args(source, setup),
                                             setup.logs / f"pipeline_encoder_{setup.kind}_{rate:g}.log")
    receiver = None
    try:
        receiver, _, receiver_startup = _start(["receiver", "--connect", ready["publish"], "--out", str(out),
                                                "--densify", str(setup.densify), "--workers", str(setup.workers)],
                                               setup.logs / f"pipeline_receiver_{rate:g}.log")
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


_ENCODER_KEYS = ("records", "encoder_cpu_ms_per_frame", "main_thread_cpu_ms_per_frame", "latency_p50_ms",
                 "latency_p99_ms", "startup_s", "startup_cpu_s")
_PIPELINE_KEYS = ("reconstructed", "lost", "encoder_cpu_ms_per_frame", "receiver_cpu_ms_per_frame", "latency_p50_ms",
                  "latency_p99_ms", "encoder_startup_s", "receiver_startup_s")


def sweep(frames, fields, rates, setup, count=600):
    """The highest rate with 0 drops that the stand-in scanner also reached (within 2 %)."""
    runs, sustained, count = [], None, min(count, len(frames))
    for rate in rates:
        run = encoder_alone(frames[:count], fields[:count], rate, setup)
        runs.append(run)
        print(json.dumps(run), file=sys.stderr)
        reached = run["achieved_fps"] is not None and run["achieved_fps"] >= 0.98 * rate
        if run["drops"] or run["records"] < count or not reached:
            break
        sustained = rate
    return {"runs": runs, "sustained_fps": sustained,
            "limit": "no drops at the highest rate tried" if sustained == rates[-1] else
                     ("drops" if runs[-1]["drops"] or runs[-1]["records"] < count else "the scanner stand-in")}


def _ratios(result):
    """Each daemon's CPU per frame over the in-process step's, back to back and paced."""
    steps, paced = result["in_process"], result["in_process_paced"]
    for entries in result["encoder"].values():
        for rate, entry in entries.items():
            m = entry["median"]
            m["cpu_vs_in_process"] = round(m["encoder_cpu_ms_per_frame"] / steps["encode_frame_cpu_ms"], 2)
            m["cpu_vs_paced"] = round(m["encoder_cpu_ms_per_frame"] / paced[rate]["encode_frame_cpu_ms"], 2)
    for rate, entry in result["pipeline"].items():
        m = entry["median"]
        m["encoder_cpu_vs_in_process"] = round(m["encoder_cpu_ms_per_frame"] / steps["encode_frame_cpu_ms"], 2)
        m["receiver_cpu_vs_in_process"] = round(m["receiver_cpu_ms_per_frame"] / steps["reconstruct_cpu_ms"], 2)
        m["encoder_cpu_vs_paced"] = round(m["encoder_cpu_ms_per_frame"] / paced[rate]["encode_frame_cpu_ms"], 2)
        m["receiver_cpu_vs_paced"] = round(m["receiver_cpu_ms_per_frame"] / paced[rate]["reconstruct_cpu_ms"], 2)


def render_md(result):
    """results/pipeline.md from the JSON (``--render JSON`` rewrites it alone)."""
    p, paced = result["in_process"], result["in_process_paced"]
    kinds = list(result["encoder"])
    every_rate = [entry for entries in (*result["encoder"].values(), result["pipeline"]) for entry in entries.values()]
    runs = f"medians of {len(every_rate[0]['runs'])} runs per rate" if every_rate else "one run per rate"
    lines = ["# The pipeline in steady state", "",
             f"`python -m benchmarks.pipeline {result.get('command', '')}`: 640 x 480 structured-light frames, "
             f"{result.get('codec', 'compact 1 mm')}, {result['workers']} workers, {result['cpus']} cores; {runs}"
             + (f"; the receiver densifies (--densify {result['densify']})" if result.get("densify") else "") + ". "
             "CPU per frame is read from /proc after READY and before the stop (start-up excluded), for the daemon "
             "and its workers.", "",
             "## In process (the same frames, no daemon)", "",
             "Back to back, each frame straight after the last; paced, at the stream's rate with the pool's "
             f"{result['workers']} threads taking turns, so each frame comes after an idle gap and finds the caches "
             "cold.", "",
             "| " + " | ".join(["step", "back to back CPU ms", *(f"paced {rate} fps" for rate in paced)]) + " |",
             "|---|---:|" + "---:|" * len(paced)]
    for key, label in (("frame_grid_cpu_ms", "frame message to grid"), ("codec_encode_cpu_ms", "codec encode"),
                       ("encode_frame_cpu_ms", "the workers' step (unpack, grid, encode, pack)"),
                       ("codec_decode_cpu_ms", "codec decode"), ("reconstruct_cpu_ms", "the receiver's step")):
        cells = [label, f"{p[key]}", *(f"{paced[rate].get(key, '')}" for rate in paced)]
        lines.append("| " + " | ".join(cells) + " |")
    for kind in (kind for kind in kinds if result["encoder"][kind]):
        lines += ["", f"## The encoder alone, worker {kind}", "",
                  "| rate fps | records of frames | drops | CPU ms per frame (main thread) | x back to back | x paced | "
                  "latency p50 / p99 ms | start-up s (CPU s) |", "|---:|---|---|---:|---:|---:|---|---|"]
        for rate, entry in result["encoder"][kind].items():
            m, rate_runs = entry["median"], entry["runs"]
            drops = sum(sum(run["drops"].values()) for run in rate_runs)
            lines.append(f"| {rate} | {int(m['records'])} of {result['frames']} | {drops} in {len(rate_runs)} runs | "
                         f"{m['encoder_cpu_ms_per_frame']:.2f} ({m['main_thread_cpu_ms_per_frame']:.2f}) | "
                         f"{m['cpu_vs_in_process']} | {m['cpu_vs_paced']} | "
                         f"{m['latency_p50_ms']} / {m['latency_p99_ms']} | {m['startup_s']:.2f} ({m['startup_cpu_s']:.2f}) |")
    if result.get("sweep"):
        sw = result["sweep"]
        lines += ["", f"## The highest rate sustained (worker {kinds[0]}, {sw['runs'][0]['frames']} frames a rate)", "",
                  "| rate fps | sent fps | records | drops | CPU ms per frame | latency p99 ms |",
                  "|---:|---:|---:|---|---:|---:|"]
        for run in sw["runs"]:
            lines.append(f"| {run['rate_fps']:g} | {run['achieved_fps']} | {run['records']} | "
                         f"{sum(run['drops'].values())} | {run['encoder_cpu_ms_per_frame']:.2f} | {run['latency_p99_ms']} |")
        lines += ["", f"Sustained: **{sw['sustained_fps']:g} fps** with 0 drops (what stopped the sweep: "
                      f"{sw['limit']})." if sw["sustained_fps"] else "Sustained: none of the sweep's rates."]
    if result["pipeline"]:
        lines += ["", f"## Encoder (worker {kinds[0]}) and receiver", "",
                  "| rate fps | reconstructed | lost | encoder CPU ms (x back to back, x paced) | "
                  "receiver CPU ms (x back to back, x paced) | latency p50 / p99 ms |", "|---:|---|---|---|---|---|"]
    for rate, entry in result["pipeline"].items():
        m = entry["median"]
        lines.append(f"| {rate} | {int(m['reconstructed'])} | {int(m['lost'])} | "
                     f"{m['encoder_cpu_ms_per_frame']:.2f} ({m['encoder_cpu_vs_in_process']}, {m['encoder_cpu_vs_paced']}) | "
                     f"{m['receiver_cpu_ms_per_frame']:.2f} ({m['receiver_cpu_vs_in_process']}, "
                     f"{m['receiver_cpu_vs_paced']}) | {m['latency_p50_ms']} / {m['latency_p99_ms']} |")
    return "\n".join(lines) + "\n"


def _rates(text):
    return [float(rate) for rate in text.split(",") if rate]


def _codec(args):
    """(encoder options, codec config, a label) of the codec options."""
    if args.profile == "paper":
        options = ["--profile", "paper", "--transform", args.transform, "--q", str(args.q)]
        config, label = profile_codec("paper", transform=args.transform, q=args.q), f"paper {args.transform} Q = {args.q}"
    else:
        options = ["--profile", "compact", "--max-error", f"{args.max_error:g}"]
        config, label = profile_codec("compact", max_error_mm=args.max_error), f"compact {args.max_error:g} mm"
    return tuple(options), config.get_config(), label


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1800, help="frames per rate and run (default 1800)")
    parser.add_argument("--rates", type=_rates, default=_rates("30,60,90"), help="encoder-alone rates, fps")
    parser.add_argument("--runs", type=int, default=3, help="runs per rate; the tables show medians")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--kinds", default="threads,processes", help="worker kinds to compare, the first also "
                        "for the sweep and the pipeline")
    parser.add_argument("--sweep", type=_rates, default=_rates("120,180,240,300"),
                        help="rates for the highest sustained rate ('' for none)")
    parser.add_argument("--sweep-frames", type=int, default=600, help="frames per sweep rate")
    parser.add_argument("--pipeline-rates", type=_rates, default=_rates("30"))
    parser.add_argument("--densify", type=int, default=0, help="the receiver's --densify in the pipeline and the "
                        "in-process receiver step (default 0)")
    parser.add_argument("--profile", choices=("compact", "paper"), default="compact")
    parser.add_argument("--max-error", type=float, default=1.0, help="compact: the bound in mm")
    parser.add_argument("--transform", default="dct", help="paper: the transform")
    parser.add_argument("--q", type=int, default=20, help="paper: the quality")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "results" / "pipeline.json")
    parser.add_argument("--render", type=Path, metavar="JSON", help="only rewrite the .md beside JSON")
    args = parser.parse_args()
    if args.render:
        args.render.with_suffix(".md").write_text(render_md(json.loads(args.render.read_text())))
        return
    kinds = args.kinds.split(",")
    codec_args, config, label = _codec(args)
    all_frames, all_fields = render(max(args.frames, args.sweep_frames if args.sweep else 0))
    frames, fields = all_frames[:args.frames], all_fields[:args.frames]
    from surfpatch.codec import warm_up
    warm_up()
    setup = Setup(codec_args, args.workers, kinds[0], Path(tempfile.mkdtemp(prefix="surfpatch-pipeline-")),
                  args.densify)
    result = {"frames": args.frames, "workers": args.workers, "cpus": os.cpu_count(), "codec": label,
              "command": " ".join(sys.argv[1:]) or "(defaults)",
              "densify": args.densify, "in_process": in_process(frames, fields, config, args.densify),
              "in_process_paced": in_process_paced(frames, fields, config, sorted({*args.rates, *args.pipeline_rates}),
                                                   args.workers, densify_m=args.densify),
              "encoder": {kind: {} for kind in kinds}, "pipeline": {}}
    print(json.dumps({k: result[k] for k in ("in_process", "in_process_paced")}), file=sys.stderr)
    for kind in kinds:
        for rate in args.rates:
            runs = [encoder_alone(frames, fields, rate, setup.with_kind(kind)) for _ in range(args.runs)]
            for run in runs:
                print(kind, json.dumps(run), file=sys.stderr)
            result["encoder"][kind][f"{rate:g}"] = {"runs": runs, "median": _median_rows(runs, _ENCODER_KEYS)}
    if args.sweep:
        result["sweep"] = sweep(all_frames, all_fields, args.sweep, setup, args.sweep_frames)
    for rate in args.pipeline_rates:
        runs = [whole_pipeline(frames, fields, rate, setup) for _ in range(args.runs)]
        for run in runs:
            print(json.dumps(run), file=sys.stderr)
        result["pipeline"][f"{rate:g}"] = {"runs": runs, "median": _median_rows(runs, _PIPELINE_KEYS)}
    _ratios(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(render_md(result))
    print(args.out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
