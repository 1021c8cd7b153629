"""Where simulated frames go: files with a JSON sidecar, or a live ZeroMQ stream.

Files: ``frame_NNNNNN.png`` (uint16 mm, 0 = invalid) or ``frame_NNNNNN.npz`` (float
``z_mm``, NaN = invalid, with the pitch), each with ``<file>.json`` beside it: camera
(intrinsics or grid pitch), pose, timestamp, sensor model and parameters, seed, and
``pitch_mm`` and, for a pinhole camera, ``intrinsics`` (the codec's ``Camera``
config), which the codec's loader reads (the pitch of a pinhole frame is the pixel
footprint at its median depth).

Live: rendered frames go to :func:`surfpatch.daemon.replay.publish_stream`, which
publishes ``frame.<sensor>`` messages in the wire format on an XPUB socket, waits for a
subscriber first (no slow-joiner loss), paces them at ``fps`` against a monotonic
schedule and counts the frames it could not send on time.
"""

import json
from pathlib import Path

import numpy as np

__all__ = ["frame_pitch_mm", "simulated_wire", "write_frame", "publish_frames"]


def frame_pitch_mm(frame, camera):
    """(row, column) pitch in mm that the codec should use for a frame."""
    if camera.kind == "ortho":
        return (camera.pitch_mm, camera.pitch_mm)
    valid = frame.depth_mm[~np.isnan(frame.depth_mm)]
    depth = float(np.median(valid)) if valid.size else 1000.0
    return (depth / camera.fy, depth / camera.fx)


def simulated_wire(frame, camera):
    """(uint16 depth, wire header fields) of a rendered frame, as a scanner sends it:
    its pitch, pose and, for a pinhole camera, the codec's ``Camera``."""
    fields = {"pitch_mm": frame_pitch_mm(frame, camera), "pose": np.asarray(frame.meta["pose"])}
    if camera.kind == "pinhole":
        fields["camera"] = camera.codec_camera()
    return frame.depth_uint16(), fields


def _sidecar(frame, camera, capture_ns):
    meta = dict(frame.meta)
    meta["capture_ns"] = capture_ns
    meta["pitch_mm"] = list(frame_pitch_mm(frame, camera))
    meta["units"] = "mm"
    if camera.kind == "pinhole":
        meta["intrinsics"] = camera.codec_camera().get_config()      # the codec's Camera, for load_grid
    return meta


def write_frame(frame, camera, out_dir, fmt="png", start_ns=0):
    """Write one frame and its sidecar; return the frame's path."""
    out_dir = Path(out_dir)
    capture_ns = start_ns + int(round(frame.meta["time_s"] * 1e9))
    if fmt == "png":
        from PIL import Image
        path = out_dir / f"frame_{frame.index:06d}.png"
        Image.fromarray(frame.depth_uint16()).save(path)
    else:
        path = out_dir / f"frame_{frame.index:06d}.npz"
        k1, k2 = frame_pitch_mm(frame, camera)
        np.savez_compressed(path, z_mm=frame.depth_mm, k1_mm=k1, k2_mm=k2)
    Path(f"{path}.json").write_text(json.dumps(_sidecar(frame, camera, capture_ns), indent=1) + "\n")
    return path


def publish_frames(simulator, frames, socket, sensor_id="sim0", wait_s=10.0, progress=True):
    """Render and publish ``frames`` frames on a bound XPUB or PUSH ``socket``
    (``daemon.replay.open_publisher``; closed at the end), paced at the simulator's
    fps; return a summary dict (sent, late, timings)."""
    from surfpatch.daemon.replay import publish_stream

    render_ms = []

    def rendered():
        for index in range(frames):
            frame = simulator.render(index)
            render_ms.append(frame.render_ms)
            yield simulated_wire(frame, simulator.camera)

    summary = publish_stream(socket, rendered(), simulator.fps, sensor_id, wait_s, frames, progress)
    summary["render_ms_mean"] = round(float(np.mean(render_ms)), 1) if render_ms else None
    return summary
