"""Where simulated frames go: files with a JSON sidecar, or a live ZeroMQ stream.

Files: ``frame_NNNNNN.png`` (uint16 mm, 0 = invalid) or ``frame_NNNNNN.npz`` (float
``z_mm``, NaN = invalid, with the pitch), each with ``<file>.json`` beside it: camera
(intrinsics or grid pitch), pose, timestamp, sensor model and parameters, seed, and
``pitch_mm``, which the codec's loader reads (for a pinhole camera it is the pixel
footprint at the frame's median depth).

Live: a ZeroMQ XPUB socket bound to the endpoint publishes ``frame.<sensor>``
messages in the wire format of :mod:`surfpatch.daemon.wire`.  It waits until a
subscriber has subscribed (XPUB sees the subscription), so no frame is lost to the
slow-joiner effect, then paces frames at ``fps`` against a monotonic schedule
(frame i is due at start + i / fps; a late frame does not push the later ones back)
and counts the frames it could not send on time.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["frame_pitch_mm", "write_frame", "open_publisher", "publish_frames"]


def frame_pitch_mm(frame, camera):
    """(row, column) pitch in mm that the codec should use for a frame."""
    if camera.kind == "ortho":
        return (camera.pitch_mm, camera.pitch_mm)
    valid = frame.depth_mm[~np.isnan(frame.depth_mm)]
    depth = float(np.median(valid)) if valid.size else 1000.0
    return (depth / camera.fy, depth / camera.fx)


def _sidecar(frame, camera, capture_ns):
    meta = dict(frame.meta)
    meta["capture_ns"] = capture_ns
    meta["pitch_mm"] = list(frame_pitch_mm(frame, camera))
    meta["units"] = "mm"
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


def open_publisher(context, endpoint):
    """An XPUB socket bound to ``endpoint`` (``tcp://127.0.0.1:*`` picks a free port;
    the socket's ``last_endpoint`` says which)."""
    import zmq
    socket = context.socket(zmq.XPUB)
    socket.setsockopt(zmq.LINGER, 2000)          # bounded: close never hangs
    socket.setsockopt(zmq.SNDHWM, 1000)
    try:
        socket.bind(endpoint)
    except zmq.ZMQError:
        socket.close(linger=0)
        raise
    return socket


def publish_frames(simulator, frames, socket, sensor_id="sim0", wait_s=10.0, progress=True):
    """Publish ``frames`` frames on a bound XPUB ``socket`` (closed at the end);
    return a summary dict (sent, late, timings)."""
    import zmq

    from surfpatch.daemon.wire import pack_frame

    try:
        if socket.poll(int(wait_s * 1000), zmq.POLLIN) == 0:
            raise TimeoutError(f"{socket.last_endpoint.decode()}: no subscriber within {wait_s:g} s")
        socket.recv()                             # the subscription message
        period_s = 1.0 / simulator.fps
        start = time.monotonic()
        late, worst_late_ms, render_ms = 0, 0.0, []
        for index in range(frames):
            frame = simulator.render(index)
            render_ms.append(frame.render_ms)
            due = start + index * period_s
            now = time.monotonic()
            if now < due:
                time.sleep(due - now)
            elif now - due > period_s / 2:        # more than half a frame behind its slot
                late += 1
                worst_late_ms = max(worst_late_ms, 1e3 * (now - due))
            camera = simulator.camera
            extra = ({"intrinsics": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy}}
                     if camera.kind == "pinhole" else {})
            socket.send_multipart(pack_frame(frame.depth_uint16(), sensor=sensor_id, seq=index,
                                             capture_ns=time.time_ns(), pitch_mm=frame_pitch_mm(frame, camera),
                                             pose=np.asarray(frame.meta["pose"]), **extra), copy=False)
            if progress and (index + 1) % max(1, frames // 10) == 0:
                print(f"sent {index + 1}/{frames} frames", file=sys.stderr)
        elapsed = time.monotonic() - start
    finally:
        socket.close()
    return {"frames_sent": frames, "frames_late": late, "worst_late_ms": round(worst_late_ms, 1),
            "elapsed_s": round(elapsed, 3), "achieved_fps": round(frames / elapsed, 2) if elapsed else None,
            "render_ms_mean": round(float(np.mean(render_ms)), 1)}
