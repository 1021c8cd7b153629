"""`surfpatch demo`: simulator -> encoder -> receiver on loopback, measured.

The demo renders the frames first (the simulator's ray casting is slower than 30 fps on
a small machine, and a live scanner is not, so rendering must not throttle the
pipeline), then starts the real daemons as processes (`surfpatch encoder`,
`surfpatch receiver`) on ``tcp://127.0.0.1`` ports they pick themselves, chains them
with subscription waits so no frame is lost to slow joiners, streams the frames at
``fps``, and compares every reconstructed grid with the simulator's ground truth (the
ideal depth) over the pixels the scanner delivered.  Both daemons are stopped with SIGTERM, which drains them.  The last
reconstructed mesh stays in the output folder.
"""

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from surfpatch.codec import Grid, reference_sizes

from .replay import open_publisher, publish_stream
from .wire import frame_array, unpack

__all__ = ["run_demo"]


class _Daemon:
    """A daemon process whose stdout JSON events are read by a thread."""

    def __init__(self, args, log_path, prefix=(), env=None):
        self.log = open(log_path, "w")
        self.process = subprocess.Popen([*prefix, sys.executable, "-m", "surfpatch", *args], stdout=subprocess.PIPE,
                                        stderr=self.log, text=True, env=env)
        self.events = queue.Queue()
        self.seen = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.process.stdout:
            try:
                self.events.put(json.loads(line))
            except ValueError:
                pass

    def wait_for(self, name, timeout_s):
        deadline = time.monotonic() + timeout_s
        for event in self.seen:
            if event.get("event") == name:
                return event
        while time.monotonic() < deadline:
            try:
                event = self.events.get(timeout=0.1)
            except queue.Empty:
                if self.process.poll() is not None:
                    break
                continue
            self.seen.append(event)
            if event.get("event") == name:
                return event
        command = self.process.args[self.process.args.index("surfpatch") + 1]
        raise RuntimeError(f"{command} did not report {name!r} (exit status {self.process.poll()}; "
                           f"see {self.log.name})")

    def kill(self):
        """SIGKILL the daemon if it still runs and reap it, then close its log: the
        teardown of a test or a benchmark that failed, or that crashed it on purpose."""
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self.log.close()

    def stop(self, timeout_s=15):
        """SIGTERM, wait (reaping with wait4 for the CPU time of the process and its
        workers), and return its summary event."""
        self.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        while True:
            pid, status, usage = os.wait4(self.process.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                self.process.kill()
                pid, status, usage = os.wait4(self.process.pid, 0)
                break
            time.sleep(0.05)
        self.process.returncode = os.waitstatus_to_exitcode(status)
        self.cpu_s = usage.ru_utime + usage.ru_stime   # includes its reaped worker processes
        try:
            return self.wait_for("summary", 5)
        finally:
            self.log.close()


def _progress(text):
    print(text, file=sys.stderr, flush=True)


def demo_verdict(summary):
    """(exit status, one line saying why it failed or None, warnings) of a summary."""
    warnings = []
    period_ms = 1e3 / summary["fps"]
    receiver_ms = summary.get("receiver_cpu_ms_per_frame")
    if receiver_ms and receiver_ms > period_ms:
        warnings.append(f"the receiver needs {receiver_ms:g} ms of CPU a frame, more than the {period_ms:.3g} ms "
                        f"between frames at {summary['fps']:g} fps: it cannot keep up, and latency grows "
                        f"(p99 {summary['latency_p99_ms']:g} ms)" + (" (--densify costs most of it)"
                                                                     if summary["settings"]["densify"] else ""))
    encoder_ms = summary.get("encoder_cpu_ms_per_frame")
    workers = summary["settings"]["workers"]
    if encoder_ms and encoder_ms > period_ms * (workers + 1):
        warnings.append(f"the encoder needs {encoder_ms:g} ms of CPU a frame, more than {workers} workers have "
                        f"at {summary['fps']:g} fps: it cannot keep up")
    if summary["rmse_mm"] is None and summary["frames_reconstructed"]:
        warnings.append("no reconstructed frame could be compared with the ground truth, so rmse_mm is null")
    problems = []
    if summary["frames_dropped"]:
        parts = [f"{summary[key]} {label}" for key, label in (
            ("dropped_before_encoder", "before the encoder"), ("dropped_by_encoder", "by the encoder"),
            ("dropped_after_encoder", "after it")) if summary[key]]
        problems.append(f"{summary['frames_dropped']} of {summary['frames_sent']} frames lost "
                        f"({', '.join(parts)}" + (f"; encoder drops {summary['encoder_drops']}"
                                                 if summary["encoder_drops"] else "") + ")")
    if summary["errors"]:
        problems.append(f"{summary['errors']} errors (see the daemons' logs in {summary['output']})")
    bad_exits = {name: code for name, code in summary["exit_status"].items() if code not in (0, None)}
    if bad_exits:
        problems.append(f"exit status {bad_exits}")
    if problems:
        return 1, "demo failed: " + "; ".join(problems), warnings
    return 0, None, warnings


def run_demo(frames=150, fps=30.0, scene="tabletop", camera="pinhole", sensor="structured-light", size=(640, 480),
             pose="fixed", transform="dct", q=20, workers=2, densify=0, method="laplace", seed=0,
             out_dir="demo-output", progress=True, profile="compact", max_error=1.0, relative_error=0.0,
             key_interval=1):
    """Run the pipeline once; return the summary dict."""
    import zmq

    from surfpatch.simulators import build_simulator, frame_pitch_mm
    say = _progress if progress else (lambda text: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "frames.jsonl").unlink(missing_ok=True)

    simulator = build_simulator(scene, camera, sensor, size=size, pose=pose, fps=fps, seed=seed)
    say(f"rendering {frames} frames ({scene}, {camera} {size[0]}x{size[1]}, {sensor})")
    depth, fields, truth = [], [], {}
    render_started = time.perf_counter()
    for index in range(frames):
        frame = simulator.render(index)
        depth.append(frame.depth_uint16())
        fields.append({"pitch_mm": frame_pitch_mm(frame, simulator.camera), "pose": np.asarray(frame.meta["pose"])})
        # With a fixed pose every frame has the same ground truth: keep one copy.
        if pose != "fixed" or not truth:
            truth[index] = frame.ideal_mm.astype(np.float32)
        if progress and (index + 1) % max(1, frames // 5) == 0:
            say(f"  rendered {index + 1}/{frames}")
    render_ms = 1e3 * (time.perf_counter() - render_started) / frames

    context = zmq.Context()
    sim_socket = open_publisher(context, "tcp://127.0.0.1:*")
    sim_endpoint = sim_socket.getsockopt(zmq.LAST_ENDPOINT).decode()
    codec_args = ["--profile", profile, "--transform", transform, "--q", str(q), "--max-error", str(max_error),
                  "--relative-error", str(relative_error), "--key-interval", str(key_interval)]
    settings = (f"{transform} Q={q}" if profile == "paper" else
                f"compact max error {max_error:g} mm" + (f" + {relative_error:g} z" if relative_error else "") +
                (f", key frame every {key_interval}" if key_interval > 1 else ""))
    encoder = _Daemon(["encoder", "--ingest", sim_endpoint, "--publish", "tcp://127.0.0.1:*", *codec_args,
                       "--workers", str(workers), "--wait-subscribers", "1",
                       "--max-inflight", str(4 * workers), "--log-format", "json"], out / "encoder.log")
    receiver = None
    subscriber = context.socket(zmq.SUB)
    subscriber.setsockopt(zmq.LINGER, 0)
    subscriber.setsockopt(zmq.RCVHWM, 10000)
    subscriber.setsockopt(zmq.SUBSCRIBE, b"frame.")
    try:
        encoder_endpoint = encoder.wait_for("ready", 60)["publish"]
        receiver = _Daemon(["receiver", "--connect", encoder_endpoint, "--publish", "tcp://127.0.0.1:*",
                            "--wait-subscribers", "1", "--out", str(out), "--save-last",
                            "--densify", str(densify), "--method", method, "--log-format", "json"],
                           out / "receiver.log")
        subscriber.connect(receiver.wait_for("ready", 60)["publish"])
        receiver.wait_for("publishing", 30)
        encoder.wait_for("ingesting", 30)
        say(f"streaming {frames} frames at {fps:g} fps: {settings}, {workers} workers")

        result = {}
        streamer = threading.Thread(target=lambda: result.update(publish_stream(
            sim_socket, zip(depth, fields), fps, "sim0", 30, frames, progress)))
        streamer.start()
        squared, compared, obj_ratios, received = 0.0, 0, [], 0
        raw_bytes = depth[0].nbytes
        quiet_until = None
        while received < frames:
            if subscriber.poll(200):
                message = unpack(subscriber.recv_multipart())
                received += 1
                quiet_until = None
                z = frame_array(message)
                reference = truth[message.seq] if pose != "fixed" else truth[0]
                if densify and z.shape != reference.shape:
                    z = z[::densify + 1]            # the decoded planes; the rows between are new
                if z.shape == reference.shape:
                    # Over what the scanner delivered: filling its holes is not the codec's job.
                    both = ~np.isnan(z) & ~np.isnan(reference) & (depth[message.seq] > 0)
                    diff = z[both].astype(np.float64) - reference[both]
                    squared += float(diff @ diff)
                    compared += int(both.sum())
                if message.seq % 10 == 0:
                    grid = Grid(z, *message.header["pitch_mm"])
                    obj_ratios.append((message.seq, reference_sizes(grid, 4)["obj_bytes"]))
            elif not streamer.is_alive():
                quiet_until = quiet_until or time.monotonic() + 10
                if time.monotonic() > quiet_until:
                    break                       # nothing more is coming: the rest was lost
        streamer.join()
    finally:
        encoder_summary = encoder.stop()
        receiver_summary = receiver.stop() if receiver else {}
        subscriber.close()
        context.term()

    lines = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    ok = [line for line in lines if line["ok"]]
    sizes = {line["seq"]: line["record_bytes"] for line in ok}
    latencies = np.array([line["latency_ms"] for line in ok]) if ok else np.array([np.nan])
    bytes_per_frame = float(np.mean(list(sizes.values()))) if sizes else float("nan")
    ratios = [obj / sizes[seq] for seq, obj in obj_ratios if seq in sizes]
    errors = (sum(encoder_summary.get("errors", {}).values()) + sum(receiver_summary.get("errors", {}).values()))
    sent, encoded = result.get("frames_sent", 0), encoder_summary.get("records_out", 0)
    reconstructed = receiver_summary.get("records", 0)
    encoder_dropped = sum(encoder_summary.get("drops", {}).values())
    return {
        "frames_sent": sent,
        "frames_encoded": encoded,
        "frames_reconstructed": reconstructed,
        # Where the frames_dropped went: never reached the encoder, dropped by it (by
        # reason in encoder_drops), or lost after it.  sequence_gaps counts only the
        # records missing *between* two the receiver got, so a loss at the end of the
        # stream is a drop but not a gap.
        "frames_dropped": sent - reconstructed,
        "dropped_before_encoder": sent - encoded - encoder_dropped,
        "dropped_by_encoder": encoder_dropped,
        "dropped_after_encoder": encoded - reconstructed,
        "errors": errors,
        "encoder_drops": encoder_summary.get("drops", {}),
        "sequence_gaps": receiver_summary.get("sequence_gaps", 0),
        "bytes_per_frame": round(bytes_per_frame, 1),
        "ratio_vs_raw": round(raw_bytes / bytes_per_frame, 4),
        "ratio_vs_obj": round(float(np.mean(ratios)), 3) if ratios else None,
        "rmse_mm": round(float(np.sqrt(squared / compared)), 4) if compared else None,
        "latency_p50_ms": round(float(np.percentile(latencies, 50)), 2),
        "latency_p99_ms": round(float(np.percentile(latencies, 99)), 2),
        "fps": fps, "achieved_fps": result.get("achieved_fps"), "frames_late": result.get("frames_late"),
        "encode_ms_mean": (round(encoder_summary["encode_ms_mean"], 2)
                           if encoder_summary.get("encode_ms_mean") is not None else None),
        "encoder_cpu_ms_per_frame": round(1e3 * encoder.cpu_s / max(1, encoder_summary.get("records_out", 0)), 2),
        "receiver_cpu_ms_per_frame": round(1e3 * receiver.cpu_s / max(1, receiver_summary.get("records", 0)), 2)
        if receiver else None,
        "exit_status": {"encoder": encoder.process.returncode,
                        "receiver": receiver.process.returncode if receiver else None},
        "render_ms_mean": round(render_ms, 1),
        "settings": {"scene": scene, "camera": camera, "sensor": sensor, "size": list(size), "pose": pose,
                     "profile": profile,
                     **({"transform": transform, "q": q} if profile == "paper" else
                        {"max_error_mm": max_error, "relative_error": relative_error, "key_interval": key_interval}),
                     "workers": workers, "densify": densify, "method": method},
        "output": str(out),
    }
