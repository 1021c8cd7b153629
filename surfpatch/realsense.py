"""A live RealSense camera (or a RealSense recording, through the SDK's own playback)
as a source of depth frames: ``realsense:``, ``realsense:SERIAL`` or ``realsense:FILE``.

::

    with open_source(["realsense:"], SourceOptions()) as camera:     # the first camera found
        for frame in camera.frames():                                  # until stopped
            depth, fields = frame.wire()                               # uint16 mm, camera, stamp

``surfpatch camera realsense [--serial S] [--file F]`` publishes these frames as a
scanner does.  The RealSense SDK (``pyrealsense2``, the ``realsense`` extra) runs the
camera: its depth stream (``z16``) at the size and rate ``options.simulator`` asks for
(``width``, ``height``, ``fps``; default the camera's), or a recording (``.bag``, or the
``.db3`` that SDK 2.56 and later records) through the SDK's playback device, not in
real time, so no frame is dropped.  Each frame carries what the SDK says of it:

==================  ==============================================================
field               from
==================  ==============================================================
depth               the frame's z16 pixels; in mm when its units are 1 mm (D4xx),
                    else float32 mm (a D405 counts 0.1 mm)
camera              the stream's intrinsics (fx, fy, ppx, ppy), its distortion:
                    ``none`` (every D4xx depth stream), ``brown_conrady`` as
                    plumb_bob, ``kannala_brandt4`` as equidistant; and the depth
                    scale, 1 / the frame's units
capture_ns          the frame's timestamp when the camera keeps the host's time
                    (``global_time``, ``system_time``), else when it arrived
==================  ==============================================================

A distortion model surfpatch does not carry (``inverse_brown_conrady``,
``modified_brown_conrady``, ``ftheta``) with non-zero coefficients is one line, before
any frame is sent.  Other SDKs (Azure Kinect, Orbbec) can follow the same shape: a
registered source whose frames carry the SDK's own camera.
"""

import time
from pathlib import Path

from surfpatch.base import SurfpatchError
from surfpatch.sources import register_source

__all__ = ["RealSenseSource", "realsense_camera"]

#: How long to wait for a frame before a live camera is called stalled (playback: ended).
FRAME_TIMEOUT_MS = 5000
_CARRIED = {"none": None, "brown_conrady": "plumb_bob", "kannala_brandt4": "equidistant"}
_HOST_CLOCKS = ("global_time", "system_time")


def _sdk():
    try:
        import pyrealsense2
    except ImportError as exc:
        raise SurfpatchError(f"a RealSense camera needs the RealSense SDK, which cannot be imported here ({exc}): "
                             "pip install 'surfpatch[realsense]'") from None
    return pyrealsense2


def realsense_camera(intrinsics, units_m, frame_id="realsense_depth_optical_frame"):
    """The :class:`~surfpatch.codec.Camera` of an SDK stream's ``intrinsics`` and a
    frame's depth ``units_m`` (metres a unit)."""
    from surfpatch.codec import Camera
    model = str(intrinsics.model).rsplit(".", 1)[-1]
    coefficients = [float(v) for v in intrinsics.coeffs]
    carried = _CARRIED.get(model, "unknown")
    if carried == "unknown" and any(coefficients):
        raise SurfpatchError(f"the RealSense stream's distortion is {model} {coefficients}: surfpatch carries "
                             "none, brown_conrady (plumb_bob) and kannala_brandt4 (equidistant)")
    count = 4 if carried == "equidistant" else 5
    return Camera(float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.ppx), float(intrinsics.ppy),
                  int(intrinsics.width), int(intrinsics.height), tuple(coefficients[:count]) if carried else (),
                  frame_id, float(f"{1.0 / units_m:.6g}"), carried or "plumb_bob")


@register_source
class RealSenseSource:
    """Depth frames from the RealSense SDK (see the module doc)."""

    kind = "RealSense camera"
    PREFIX = "realsense:"
    has_stamps = True                            # each frame's own time
    takes_camera = False                         # the SDK says what its camera is
    damage = None

    @classmethod
    def claims(cls, path):
        return str(path).startswith(cls.PREFIX)

    def __init__(self, path, options):
        self.target = str(path)[len(self.PREFIX):]
        self.file = Path(self.target) if self.target and Path(self.target).suffix.lower() in (".bag", ".db3") else None
        settings = dict(options.simulator or {})
        self.count = settings.pop("frames", None)      # None: until the camera or the file stops
        self.size = (settings.get("width"), settings.get("height"))
        self.fps = settings.get("fps")
        self.stem, self.what, self.skipped = "realsense", "RealSense depth frames", {}
        self.pipeline = self.profile = None
        self.depth_scale = None

    def __enter__(self):
        rs = _sdk()
        config = rs.config()
        if self.file is not None:
            if not self.file.is_file():
                raise SurfpatchError(f"{self.file}: no such RealSense recording")
            config.enable_device_from_file(str(self.file), repeat_playback=False)
        elif self.target:
            config.enable_device(self.target)
        width, height = self.size
        if self.file is None:
            config.enable_stream(rs.stream.depth, width or 0, height or 0, rs.format.z16, int(self.fps or 0))
        else:
            config.enable_stream(rs.stream.depth)
        self.pipeline = rs.pipeline()
        try:
            self.profile = self.pipeline.start(config)
        except RuntimeError as exc:
            where = self.file or (f"serial {self.target}" if self.target else "any connected camera")
            raise SurfpatchError(f"RealSense ({where}): {exc}") from None
        device = self.profile.get_device()
        if self.file is not None:
            device.as_playback().set_real_time(False)     # as fast as it is read: every frame, none dropped
        self.depth_scale = device.first_depth_sensor().get_depth_scale()
        self.stream = self.profile.get_stream(rs.stream.depth).as_video_stream_profile()
        realsense_camera(self.stream.get_intrinsics(), self.depth_scale)   # refused now, not at frame 1
        return self

    def __exit__(self, *exc):
        if self.pipeline is not None:
            self.pipeline.stop()
        return False

    def describe(self):
        where = f"playing {self.file}" if self.file else f"camera {self.target or '(first found)'}"
        return (f"RealSense {where}: depth {self.stream.width()}x{self.stream.height()} at {self.stream.fps()} fps, "
                f"{self.depth_scale * 1000:g} mm a unit")

    def frames(self):
        import numpy as np

        from surfpatch.bags import units_to_mm
        from surfpatch.codec import Grid
        from surfpatch.sources import SourceFrame
        index = 0
        while self.count is None or index < self.count:
            ok, frames = self.pipeline.try_wait_for_frames(FRAME_TIMEOUT_MS)
            if not ok:
                if self.file is not None:
                    return                         # the recording has ended
                raise SurfpatchError(f"RealSense: no frame for {FRAME_TIMEOUT_MS / 1000:g} s (unplugged?)")
            depth_frame = frames.get_depth_frame()
            if not depth_frame:
                continue
            arrived_ns = time.time_ns()
            units_m = depth_frame.get_units()
            camera = realsense_camera(depth_frame.profile.as_video_stream_profile().get_intrinsics(), units_m)
            depth = units_to_mm(np.asanyarray(depth_frame.get_data()).copy(), camera.depth_scale)
            domain = str(depth_frame.get_frame_timestamp_domain()).rsplit(".", 1)[-1]
            capture_ns = int(depth_frame.get_timestamp() * 1e6) if domain in _HOST_CLOCKS else arrived_ns
            fields = {"camera": camera, "pitch_mm": camera.footprint_mm(depth), "capture_ns": capture_ns}
            yield SourceFrame(f"realsense#{index:06d}", index,
                              lambda depth=depth, fields=fields: Grid.of_frame(depth, *fields["pitch_mm"],
                                                                                camera=fields["camera"]),
                              lambda depth=depth, fields=fields: (depth, fields), capture_ns)
            index += 1
