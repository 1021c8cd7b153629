"""`surfpatch demo`: simulator -> encoder -> receiver on loopback, measured.

The demo runs in phases, each a function:

1. :func:`render_frames`: the simulator renders every frame first (its ray casting is
   slower than 30 fps on a small machine, and a live scanner is not, so rendering
   must not throttle the pipeline), keeping the ground truth (the ideal depth);
2. :func:`start_pipeline`: the real daemons start as processes (`surfpatch encoder`,
   `surfpatch receiver`, :class:`~surfpatch.daemon.process.DaemonProcess`) on
   ``tcp://127.0.0.1`` ports they pick themselves, chained with subscription waits so
   no frame is lost to slow joiners;
3. :func:`stream_and_measure`: the frames go out at ``fps`` while every reconstructed
   grid is compared with the ground truth over the pixels the scanner delivered;
4. both daemons are stopped with SIGTERM, which drains them;
5. :func:`summarise` and :func:`demo_verdict`: the figures, and whether it passed.

The last reconstructed mesh stays in the output folder.  It sits beside the command
line because it drives every wing: the simulator, both daemons and the codec.
"""

import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from surfpatch.codec import Grid, reference_sizes
from surfpatch.daemon.process import DaemonProcess
from surfpatch.base import SurfpatchError
from surfpatch.daemon.replay import open_publisher, publish_stream
from surfpatch.daemon.wire import frame_array, unpack

__all__ = ["DemoSettings", "run_demo", "demo_verdict", "render_frames", "start_pipeline", "stream_and_measure",
           "summarise", "DaemonExited"]


class DaemonExited(SurfpatchError):
    """A daemon of the demo stopped while it should have been running."""


def _last_log_line(daemon, limit=300):
    try:
        with open(daemon.log.name, errors="replace") as log:
            lines = [line.strip() for line in log if line.strip()]
    except OSError:
        return "(its log cannot be read)"
    return (lines[-1][:limit] if lines else "(its log is empty)")


def _exited(name, daemon, status):
    return DaemonExited(f"the {name} exited with status {status} while the demo ran; its last log line: "
                        f"{_last_log_line(daemon)!r} (log: {daemon.log.name})")


def check_running(daemons):
    """DaemonExited naming the first of ``daemons`` ((name, DaemonProcess) pairs) that has exited."""
    for name, daemon in daemons:
        status = daemon.process.poll()
        if status is not None:
            raise _exited(name, daemon, status)


def _encoder_defaults():
    """The encoder daemon's default settings (the demo's codec and start-up follow them)."""
    from surfpatch.daemon.config import ENCODER_SETTINGS
    return {s.name: s.default for s in ENCODER_SETTINGS}


@dataclass(frozen=True)
class DemoSettings:
    """What `surfpatch demo` takes (its options, with the same defaults)."""
    frames: int = 150
    fps: float = 30.0
    scene: str = "tabletop"
    units: str = None            # a mesh file scene's unit (None: mm)
    camera: str = "pinhole"
    sensor: str = "structured-light"
    size: tuple = (640, 480)
    pose: str = "fixed"
    profile: str = "compact"
    # The codec options a user gave (None: not given, the encoder daemon's default);
    # one the profile would ignore is refused (choose_codec), as by the daemon itself.
    transform: str = None
    q: int = None
    max_error: float = None
    relative_error: float = None
    key_interval: int = None
    workers: int = 2
    densify: int = 0
    method: str = "laplace"
    seed: int = 0
    out_dir: str = "demo-output"
    fuse: str = None             # "tsdf": the receiver fuses the frames into out_dir/scene.ply
    voxel_mm: float = 8.0
    live_view: int = None        # a port: the receiver serves what it reconstructs to Foxglove

    def _given(self):
        return {"transform": self.transform, "q": self.q, "max-error": self.max_error,
                "relative-error": self.relative_error, "key-interval": self.key_interval}

    def codec(self):
        """(codec config, stream settings, description) the encoder daemon will use."""
        from surfpatch.codec import choose_codec
        codec, stream, described = choose_codec(self.profile, self._given(), _encoder_defaults())
        return codec.get_config(), stream, described

    def codec_args(self):
        given = [(f"--{name}", str(value)) for name, value in self._given().items() if value is not None]
        return ["--profile", self.profile, *(word for pair in given for word in pair)]

    def describe(self):
        return self.codec()[2]

    def fuse_args(self, out):
        """The receiver's --fuse and --live-view options."""
        live = [] if self.live_view is None else ["--live-view", str(self.live_view), "--live-view-fps", "30"]
        if not self.fuse:
            return live
        # Watched live, the scene grows every 10 fused frames; else it is made once, at the stop.
        every = "0" if self.live_view is None else "10"
        return ["--fuse", self.fuse, "--voxel-mm", str(self.voxel_mm), "--fuse-out", str(Path(out) / "scene.ply"),
                "--fuse-every", every, "--fuse-depth-max-m", "10", *live]

    def summary_settings(self):
        config, stream, _ = self.codec()
        codec = {k: v for k, v in config.items() if k != "id"}
        if stream["key_interval"] > 1:
            codec["key_interval"] = stream["key_interval"]
        return {"scene": self.scene, **({"units": self.units} if self.units else {}), "camera": self.camera,
                "sensor": self.sensor, "size": list(self.size), "pose": self.pose, "profile": self.profile, **codec,
                "workers": self.workers, "densify": self.densify, "method": self.method}


@dataclass
class Rendered:
    depth: list          # uint16 frames, as the scanner sends them
    fields: list         # their header fields
    truth: dict          # seq -> ideal depth (float32); one entry for a fixed pose
    render_ms: float
    camera: object = None    # the simulator's pinhole camera (codec Camera), or None (ortho)

    def reference(self, seq):
        return self.truth[seq] if seq in self.truth else self.truth[0]


@dataclass
class Measured:
    stream: dict         # publish_stream's summary
    received: int = 0
    squared: float = 0.0
    compared: int = 0
    squared_m: float = 0.0   # metric: the receiver's back-projected points against the truth's
    compared_m: int = 0
    camera_lost: int = 0     # reconstructions whose camera was not the simulator's
    obj_grids: list = None   # (seq, grid) of every 10th reconstruction, its OBJ size measured after the stream


def _progress(text):
    print(text, file=sys.stderr, flush=True)


def render_frames(settings, say):
    """Every frame of the demo's scene, through the simulator's source (``sim:SCENE``, the
    front door every command reads frames through); frame 0 with nothing in view is
    refused before the daemons start."""
    from surfpatch.sources import SourceOptions, open_source
    options = SourceOptions(simulator={"frames": settings.frames, "camera": settings.camera,
                                       "sensor": settings.sensor, "size": settings.size, "pose": settings.pose,
                                       "fps": settings.fps, "seed": settings.seed, "units": settings.units})
    depth, fields, truth, camera = [], [], {}, None
    started = time.perf_counter()
    with open_source([f"sim:{settings.scene}"], options, command="demo") as source:
        say(f"rendering {source.describe()}, {settings.sensor}")
        for frame in source.frames():
            frame_depth, frame_fields = frame.wire()
            depth.append(frame_depth)
            fields.append(frame_fields)
            camera = frame_fields.get("camera")
            # With a fixed pose every frame has the same ground truth: keep one copy.
            if settings.pose != "fixed" or not truth:
                truth[frame.index] = frame.detail.ideal_mm.astype(np.float32)
            if (frame.index + 1) % max(1, settings.frames // 5) == 0:
                say(f"  rendered {frame.index + 1}/{settings.frames}")
    return Rendered(depth, fields, truth, 1e3 * (time.perf_counter() - started) / settings.frames, camera)


def start_pipeline(settings, context, sim_endpoint, out):
    """(encoder, receiver, subscriber to the receiver's grids), all running and
    subscribed; on a failure whatever had started is killed before it raises."""
    import zmq
    encoder = DaemonProcess(["encoder", "--ingest", sim_endpoint, "--publish", "tcp://127.0.0.1:*",
                             *settings.codec_args(), "--workers", str(settings.workers), "--wait-subscribers", "1",
                             "--max-inflight", str(4 * settings.workers), "--log-format", "json"],
                            out / "encoder.log")
    receiver = None
    subscriber = context.socket(zmq.SUB)
    subscriber.setsockopt(zmq.LINGER, 0)
    subscriber.setsockopt(zmq.RCVHWM, 10000)
    subscriber.setsockopt(zmq.SUBSCRIBE, b"frame.")
    try:
        # As long as a first start may take (the kernels compiled on a busy machine: the
        # encoder's start-timeout-s, and a margin); a daemon that exits ends the wait at once.
        start_wait_s = _encoder_defaults()["start-timeout-s"] + 30
        encoder_endpoint = encoder.wait_for("ready", start_wait_s)["publish"]
        receiver = DaemonProcess(["receiver", "--connect", encoder_endpoint, "--publish", "tcp://127.0.0.1:*",
                                  "--wait-subscribers", "1", "--out", str(out), "--save-last",
                                  "--workers", str(settings.workers), "--densify",
                                  str(settings.densify), "--method", settings.method, "--log-format", "json",
                                  *settings.fuse_args(out)],
                                 out / "receiver.log")
        subscriber.connect(receiver.wait_for("ready", start_wait_s)["publish"])
        receiver.wait_for("publishing", 60)
        encoder.wait_for("ingesting", 60)
        for daemon in (encoder, receiver):
            daemon.mark_cpu()                    # the stream starts: start-up CPU is not a frame's
    except BaseException:
        for daemon in (encoder, receiver):
            if daemon is not None:
                daemon.kill()
        subscriber.close()
        raise
    return encoder, receiver, subscriber


def _compare(measured, rendered, settings, message):
    """Add one reconstructed frame to the error sums (and every 10th to the OBJ sizes)."""
    z = frame_array(message)
    reference = rendered.reference(message.seq)
    if settings.densify and z.shape != reference.shape:
        z = z[::settings.densify + 1]            # the decoded planes; the rows between are new
    if z.shape == reference.shape:
        # Over what the scanner delivered: filling its holes is not the codec's job.
        both = ~np.isnan(z) & ~np.isnan(reference) & (rendered.depth[message.seq] > 0)
        diff = z[both].astype(np.float64) - reference[both]
        measured.squared += float(diff @ diff)
        measured.compared += int(both.sum())
        if rendered.camera is not None:
            _compare_metric(measured, rendered, settings, message, reference, both)
    if message.seq % 10 == 0:
        # Sized after the stream: 0.1 s of CPU a frame here would compete with the daemons.
        measured.obj_grids.append((message.seq, Grid(z, *message.header["pitch_mm"])))


def _compare_metric(measured, rendered, settings, message, reference, both):
    """The scene as the receiver has it against the ray-cast truth, in metres: its
    points back-projected through the camera it republished, the truth's through the
    simulator's, so a camera lost or changed on the way shows here."""
    camera = message.camera
    if camera is not None and settings.densify:
        camera = camera.rows_scaled(1 / (settings.densify + 1), reference.shape[0])
    if not _same_camera(camera, rendered.camera):
        measured.camera_lost += 1
        return
    z = frame_array(message)[::settings.densify + 1] if settings.densify else frame_array(message)
    points = camera.points_m(z)[both]
    truth = rendered.camera.points_m(reference)[both]
    difference = (points - truth).ravel()
    measured.squared_m += float(difference @ difference)
    measured.compared_m += int(both.sum())


def _same_camera(seen, sent):
    """Equal, but for the last bits of a focal length scaled for densified rows and back."""
    if seen is None:
        return False
    a, b = seen.get_config(), sent.get_config()
    return a.keys() == b.keys() and all(np.allclose(a[k], b[k], rtol=1e-12, atol=0) if k != "frame_id" else
                                        a[k] == b[k] for k in a)


def stream_and_measure(settings, rendered, sim_socket, subscriber, progress, daemons=()):
    """Publish the frames at the demo's rate on a thread and measure what comes back,
    until every frame is back or nothing more has come for 10 s after the last one
    went out.  If one of ``daemons`` ((name, DaemonProcess) pairs) exits meanwhile,
    the stream stops at once and DaemonExited says which one and why."""
    measured = Measured(stream={}, obj_grids=[])
    stop = threading.Event()
    frames = _until(stop, zip(rendered.depth, rendered.fields))
    streamer = threading.Thread(target=lambda: measured.stream.update(publish_stream(
        sim_socket, frames, settings.fps, "sim0", 30, settings.frames, progress)), daemon=True)
    streamer.start()
    quiet_until = None
    try:
        while measured.received < settings.frames:
            check_running(daemons)
            if subscriber.poll(200):
                measured.received += 1
                quiet_until = None
                _compare(measured, rendered, settings, unpack(subscriber.recv_multipart()))
            elif not streamer.is_alive():
                quiet_until = quiet_until or time.monotonic() + 10
                if time.monotonic() > quiet_until:
                    break                       # nothing more is coming: the rest was lost
    finally:
        stop.set()
        streamer.join(5 + 1 / settings.fps)     # it stops at the next frame it would send
    return measured


def _until(stop, items):
    """``items`` until ``stop`` is set."""
    for item in items:
        if stop.is_set():
            return
        yield item


def _per_frame_cpu_ms(daemon, frames):
    """CPU a frame, from the stream's start (imports and kernel loading are a start-up
    cost: counted in, a 12-frame demo's receiver seemed to need 136 ms a frame)."""
    if daemon is None or daemon.cpu_s is None:
        return None
    return round(1e3 * max(0.0, daemon.cpu_s - (daemon.cpu_mark_s or 0.0)) / max(1, frames), 2)


def summarise(settings, rendered, measured, encoder, receiver, encoder_summary, receiver_summary, out):
    """The demo's summary dict (the keys `surfpatch demo --json` prints)."""
    lines = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    ok = [line for line in lines if line["ok"]]
    sizes = {line["seq"]: line["record_bytes"] for line in ok}
    latencies = np.array([line["latency_ms"] for line in ok]) if ok else np.array([np.nan])
    bytes_per_frame = float(np.mean(list(sizes.values()))) if sizes else float("nan")
    ratios = [reference_sizes(grid, 4)["obj_bytes"] / sizes[seq] for seq, grid in measured.obj_grids if seq in sizes]
    errors = sum(encoder_summary.get("errors", {}).values()) + sum(receiver_summary.get("errors", {}).values())
    sent, encoded = measured.stream.get("frames_sent", 0), encoder_summary.get("records_out", 0)
    reconstructed = receiver_summary.get("records", 0)
    encoder_dropped = sum(encoder_summary.get("drops", {}).values())
    encode_ms = encoder_summary.get("encode_ms_mean")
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
        "receiver_drops": receiver_summary.get("drops", {}),
        "sequence_gaps": receiver_summary.get("sequence_gaps", 0),
        "bytes_per_frame": round(bytes_per_frame, 1),
        "ratio_vs_raw": round(rendered.depth[0].nbytes / bytes_per_frame, 4),
        "ratio_vs_obj": round(float(np.mean(ratios)), 3) if ratios else None,
        "rmse_mm": round(float(np.sqrt(measured.squared / measured.compared)), 4) if measured.compared else None,
        # The same error as 3-D points in metres (pinhole frames; None for ortho ones).
        "rmse_m": round(float(np.sqrt(measured.squared_m / measured.compared_m)), 7) if measured.compared_m else None,
        "frames_without_their_camera": measured.camera_lost,
        "latency_p50_ms": round(float(np.percentile(latencies, 50)), 2),
        "latency_p99_ms": round(float(np.percentile(latencies, 99)), 2),
        "fps": settings.fps, "achieved_fps": measured.stream.get("achieved_fps"),
        "frames_late": measured.stream.get("frames_late"),
        "encode_ms_mean": round(encode_ms, 2) if encode_ms is not None else None,
        "encoder_cpu_ms_per_frame": _per_frame_cpu_ms(encoder, encoded),
        "receiver_cpu_ms_per_frame": _per_frame_cpu_ms(receiver, reconstructed),
        "exit_status": {"encoder": encoder.process.returncode,
                        "receiver": receiver.process.returncode if receiver else None},
        "render_ms_mean": round(rendered.render_ms, 1),
        "settings": settings.summary_settings(),
        "output": str(out),
        **({"fusion": _scene_in_its_units(out, settings, receiver_summary.get("fusion"))} if settings.fuse else {}),
        **({"live_view": receiver_summary.get("live_view")} if settings.live_view is not None else {}),
    }


def _scene_in_its_units(out, settings, fusion):
    """The receiver's fusion counts; its scene.ply (mm) rewritten in the scene's own
    units (a mesh file in metres, --units m), so it lies over the mesh it came from."""
    if fusion and settings.units == "m" and (out / "scene.ply").is_file():
        import open3d as o3d
        for path, read, write in ((out / "scene.ply", o3d.io.read_triangle_mesh, o3d.io.write_triangle_mesh),
                                  (out / "scene_points.ply", o3d.io.read_point_cloud, o3d.io.write_point_cloud)):
            geometry = read(str(path))
            geometry.scale(1e-3, center=(0.0, 0.0, 0.0))
            write(str(path), geometry)
    return {**(fusion or {}), "units": settings.units or "mm"}


def run_demo(progress=True, **options):
    """Run the pipeline once (``options``: the fields of :class:`DemoSettings`);
    return the summary dict."""
    import zmq
    settings = DemoSettings(**options)
    settings.codec()                     # a codec option the profile would ignore is refused before anything runs
    say = _progress if progress else (lambda text: None)
    rendered = render_frames(settings, say)   # a scene the camera cannot see is refused before --out is made
    out = Path(settings.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "frames.jsonl").unlink(missing_ok=True)
    context = zmq.Context()
    sim_socket = open_publisher(context, "tcp://127.0.0.1:*")
    try:
        encoder, receiver, subscriber = start_pipeline(settings, context,
                                                       sim_socket.getsockopt(zmq.LAST_ENDPOINT).decode(), out)
        daemons = (("encoder", encoder), ("receiver", receiver))
        try:
            say(f"streaming {settings.frames} frames at {settings.fps:g} fps: {settings.describe()}, "
                f"{settings.workers} workers")
            if settings.live_view:
                say(f"live view: open ws://127.0.0.1:{settings.live_view} in Foxglove (Open connection), "
                    "add a 3D panel")
            measured = stream_and_measure(settings, rendered, sim_socket, subscriber, progress, daemons)
            encoder_summary, receiver_summary = _stop(daemons)
        except BaseException:
            for _, daemon in daemons:
                daemon.kill()
            raise
        finally:
            subscriber.close(linger=0)
    finally:
        sim_socket.close(linger=0)
        context.destroy(linger=0)               # whatever is left open: never a wait
    return summarise(settings, rendered, measured, encoder, receiver, encoder_summary, receiver_summary, out)


def _stop(daemons):
    """Each daemon stopped (SIGTERM, drained) and its summary; DaemonExited if one had
    died or stops without its summary."""
    check_running(daemons)
    summaries = []
    for name, daemon in daemons:
        try:
            summaries.append(daemon.stop())
        except RuntimeError:
            raise _exited(name, daemon, daemon.process.returncode) from None
    return summaries


def demo_verdict(summary):
    """(exit status, one line saying why it failed or None, warnings) of a summary."""
    return (*_failure(summary), _warnings(summary))


def _warnings(summary):
    warnings = []
    period_ms = 1e3 / summary["fps"]
    receiver_ms = summary.get("receiver_cpu_ms_per_frame")
    if receiver_ms and receiver_ms > period_ms:
        p99 = summary["latency_p99_ms"]
        warnings.append(f"the receiver needs {receiver_ms:g} ms of CPU a frame, more than the {period_ms:.3g} ms "
                        f"between frames at {summary['fps']:g} fps: it cannot keep up, and latency grows"
                        + (f" (p99 {p99:g} ms)" if p99 is not None else "") + (" (--densify costs most of it)"
                                                                     if summary["settings"]["densify"] else ""))
    encoder_ms = summary.get("encoder_cpu_ms_per_frame")
    workers = summary["settings"]["workers"]
    if encoder_ms and encoder_ms > period_ms * (workers + 1):
        warnings.append(f"the encoder needs {encoder_ms:g} ms of CPU a frame, more than {workers} workers have "
                        f"at {summary['fps']:g} fps: it cannot keep up")
    if summary.get("frames_without_their_camera"):
        warnings.append(f"{summary['frames_without_their_camera']} reconstructions came back without the "
                        "simulator's camera: their points are not the scene")
    if summary["rmse_mm"] is None and summary["frames_reconstructed"]:
        warnings.append("no reconstructed frame could be compared with the ground truth, so rmse_mm is null")
    return warnings


def _failure(summary):
    problems = []
    if summary["frames_dropped"]:
        parts = [f"{summary[key]} {label}" for key, label in (
            ("dropped_before_encoder", "before the encoder"), ("dropped_by_encoder", "by the encoder"),
            ("dropped_after_encoder", "after it")) if summary[key]]
        problems.append(f"{summary['frames_dropped']} of {summary['frames_sent']} frames lost "
                        f"({', '.join(parts)}" + "".join(f"; {who} drops {summary[key]}" for who, key in (
                            ("encoder", "encoder_drops"), ("receiver", "receiver_drops")) if summary.get(key)) + ")")
    if summary["errors"]:
        problems.append(f"{summary['errors']} errors (see the daemons' logs in {summary['output']})")
    bad_exits = {name: code for name, code in summary["exit_status"].items() if code not in (0, None)}
    if bad_exits:
        problems.append(f"exit status {bad_exits}")
    if problems:
        return 1, "demo failed: " + "; ".join(problems)
    return 0, None

