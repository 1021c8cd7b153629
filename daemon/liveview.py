"""``--live-view PORT``: what the receiver reconstructs, live in Foxglove.

The receiver serves a Foxglove WebSocket server (``foxglove-sdk``, the ``live`` extra)
on ``--live-view-host`` (127.0.0.1) and ``PORT``; open Foxglove, *Open connection*,
``ws://HOST:PORT``, and add a 3D panel.  Per sensor ``S`` (at most :data:`MAX_SENSORS`;
``-`` becomes ``_``), two channels, in Foxglove's own schemas (protobuf):

======================  =======================  ==========================================
topic                   schema                   what
======================  =======================  ==========================================
``/S/points``           ``foxglove.PointCloud``  the frame's points, x y z float32 metres in
                                                 the camera's optical frame (``frame_id``),
                                                 every ``--live-view-stride``-th pixel each
                                                 way, invalid ones left out
``/S/depth``            ``foxglove.RawImage``    the reconstructed depth, ``32FC1`` metres,
                                                 NaN invalid
======================  =======================  ==========================================

At most ``--live-view-fps`` frames a sensor a second are sent; the others are counted
(``rate``), so a viewer never slows the stream.  The server keeps at most
:data:`BACKLOG` messages for a slow client.  Counts: the receiver's summary
(``live_view``) and ``surfpatch_receiver_live_view_frames_total{outcome}``.
"""

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from surfpatch.codec import SurfpatchError

from .sinks import Frame, Outcomes, Sink, SinkContext, register_sink

__all__ = ["LiveViewSink", "MAX_SENSORS", "BACKLOG"]

MAX_SENSORS = 32
BACKLOG = 64
OUTCOMES = ("sent", "rate", "no_camera", "too_many_sensors")


class LiveViewSink(Sink):
    """``--live-view`` (see the module doc)."""

    name = "live_view"
    needs_rays = True

    def __init__(self, host: str, port: int, fps: float = 10.0, stride: int = 2, registry: Any = None) -> None:
        from surfpatch.base import import_extra
        self.foxglove = import_extra("foxglove", "live", "--live-view", SurfpatchError)
        self.messages = import_extra("foxglove.messages", "live", "--live-view", SurfpatchError)
        self.context = self.foxglove.Context()          # this receiver's channels only, not the process's
        try:
            self.server = self.foxglove.start_server(name="surfpatch receiver", host=host, port=port,
                                                     context=self.context, message_backlog_size=BACKLOG)
        except Exception as exc:                         # the port taken, say: the start fails in one line
            raise SurfpatchError(f"receiver: --live-view {host}:{port}: {exc}") from None
        self.port = self.server.port
        self.period_s, self.stride = 1.0 / fps, stride
        self.channels: "dict[str, tuple[Any, Any]]" = {}
        self.last_sent: "dict[str, float]" = {}
        self.outcomes = Outcomes("surfpatch_receiver_live_view_frames", "frames offered to --live-view, by outcome",
                                 OUTCOMES, registry)
        self.counts = self.outcomes.counts
        float32 = self.messages.PackedElementFieldNumericType.Float32
        self.fields = [self.messages.PackedElementField(name=axis, offset=4 * index, type=float32)
                       for index, axis in enumerate("xyz")]

    def _channels(self, sensor: str) -> "tuple[Any, Any] | None":
        if sensor not in self.channels:
            if len(self.channels) >= MAX_SENSORS:
                return None
            from foxglove.channels import PointCloudChannel, RawImageChannel
            topic = "/" + sensor.replace("-", "_")
            self.channels[sensor] = (PointCloudChannel(f"{topic}/points", context=self.context),
                                     RawImageChannel(f"{topic}/depth", context=self.context))
        return self.channels[sensor]

    def write(self, frame: Frame) -> "list[tuple[str, str]]":
        message, grid = frame.message, frame.grid
        if grid.camera is None:
            self.outcomes.add("no_camera")
            return []
        now = time.monotonic()
        if now - self.last_sent.get(message.sensor, -self.period_s) < self.period_s:
            self.outcomes.add("rate")
            return []
        channels = self._channels(message.sensor)
        if channels is None:
            self.outcomes.add("too_many_sensors")
            return []
        self.last_sent[message.sensor] = now
        points_channel, depth_channel = channels
        m = self.messages
        stamp = m.Timestamp(sec=message.capture_ns // 10 ** 9, nsec=message.capture_ns % 10 ** 9)
        frame_id = grid.camera.frame_id or message.sensor
        points = grid.camera.points_m(grid.z_mm)[::self.stride, ::self.stride].reshape(-1, 3)
        points = np.ascontiguousarray(points[np.isfinite(points[:, 2])], dtype="<f4")
        points_channel.log(m.PointCloud(timestamp=stamp, frame_id=frame_id, point_stride=12, fields=self.fields,
                                        data=points.tobytes()), log_time=message.capture_ns)
        rows, cols = grid.shape
        depth = np.ascontiguousarray(grid.z_mm / 1000.0, dtype="<f4")
        depth_channel.log(m.RawImage(timestamp=stamp, frame_id=frame_id, width=cols, height=rows, encoding="32FC1",
                                     step=4 * cols, data=depth.tobytes()), log_time=message.capture_ns)
        self.outcomes.add("sent")
        return []

    def close(self) -> None:
        self.server.stop()

    def summary(self) -> "dict[str, Any]":
        return {**self.counts, "port": self.port}


@register_sink
def _live_view(s: "Mapping[str, Any]", context: SinkContext) -> "Sink | None":
    if s.get("live-view") is None:
        return None
    return LiveViewSink(s["live-view-host"], s["live-view"], s["live-view-fps"], s["live-view-stride"],
                        context.registry)
