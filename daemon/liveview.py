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
``/tf``                 ``foxglove.FrameTransforms``  each posed frame's camera in ``world``
                                                 (its record's pose), so the points and the
                                                 scene share a frame
``/scene``              ``foxglove.SceneUpdate``  the fused mesh (``--fuse``), in ``world``,
                                                 every ``--fuse-every`` fused frames (entity
                                                 ``fused``, one triangle list, at most
                                                 :data:`.fusion.SCENE_TRIANGLES`)
======================  =======================  ==========================================

``--live-view-mcap FILE`` writes the same messages, as they are sent, into an MCAP file
by foxglove-sdk's own writer (Foxglove's schemas, protobuf), with or without a server;
``--record`` stays a ROS 2 bag (``sensor_msgs``), which ``ros2 bag``, rosbags and
surfpatch's own readers take, and which Foxglove opens too.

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

from .poses import MM_PER_M, quaternion_xyzw, rigid
from .sinks import Frame, Outcomes, Scene, Sink, SinkContext, frame_pose, register_sink

__all__ = ["LiveViewSink", "MAX_SENSORS", "BACKLOG"]

MAX_SENSORS = 32
BACKLOG = 64
OUTCOMES = ("sent", "rate", "no_camera", "too_many_sensors")
#: Bright enough on Foxglove's dark and light backgrounds.
SCENE_COLOUR = (0.85, 0.75, 0.55, 1.0)


class LiveViewSink(Sink):
    """``--live-view`` (see the module doc)."""

    name = "live_view"
    needs_rays = True
    shows_scenes = True

    def __init__(self, host: str, port: "int | None", fps: float = 10.0, stride: int = 2, registry: Any = None,
                 mcap: "str | None" = None) -> None:
        from surfpatch.base import import_extra
        self.foxglove = import_extra("foxglove", "live", "--live-view", SurfpatchError)
        self.messages = import_extra("foxglove.messages", "live", "--live-view", SurfpatchError)
        self.context = self.foxglove.Context()          # this receiver's channels only, not the process's
        self.server = self.writer = None
        if mcap is not None:
            try:
                self.writer = self.foxglove.open_mcap(mcap, context=self.context)
            except Exception as exc:                     # there already, or no such folder: one line
                raise SurfpatchError(f"receiver: --live-view-mcap {mcap}: {exc}") from None
        if port is not None:
            try:
                self.server = self.foxglove.start_server(name="surfpatch receiver", host=host, port=port,
                                                         context=self.context, message_backlog_size=BACKLOG)
            except Exception as exc:                     # the port taken, say: the start fails in one line
                self.close()
                raise SurfpatchError(f"receiver: --live-view {host}:{port}: {exc}") from None
        self.port = None if self.server is None else self.server.port
        self.period_s, self.stride = 1.0 / fps, stride
        self.channels: "dict[str, tuple[Any, Any]]" = {}
        from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
        self.poses_channel = FrameTransformsChannel("/tf", context=self.context)
        self.scene_channel = SceneUpdateChannel("/scene", context=self.context)
        self.scenes = 0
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
        points = grid.camera.points_m(grid.z_mm, self.stride).reshape(-1, 3)
        points = np.ascontiguousarray(points[np.isfinite(points[:, 2])], dtype="<f4")
        points_channel.log(m.PointCloud(timestamp=stamp, frame_id=frame_id, point_stride=12, fields=self.fields,
                                        data=points.tobytes()), log_time=message.capture_ns)
        pose = rigid(frame_pose(frame))
        if pose is not None:
            x, y, z, w = quaternion_xyzw(pose[:3, :3])
            t = pose[:3, 3] / MM_PER_M
            self.poses_channel.log(m.FrameTransforms(transforms=[m.FrameTransform(
                timestamp=stamp, parent_frame_id="world", child_frame_id=frame_id,
                translation=m.Vector3(x=t[0], y=t[1], z=t[2]), rotation=m.Quaternion(x=x, y=y, z=z, w=w))]),
                log_time=message.capture_ns)
        rows, cols = grid.shape
        depth = np.ascontiguousarray(grid.z_mm / 1000.0, dtype="<f4")
        depth_channel.log(m.RawImage(timestamp=stamp, frame_id=frame_id, width=cols, height=rows, encoding="32FC1",
                                     step=4 * cols, data=depth.tobytes()), log_time=message.capture_ns)
        self.outcomes.add("sent")
        return []

    def scene(self, scene: Scene) -> None:
        """The fused mesh, as one triangle list in ``world``, replacing the last one."""
        m = self.messages
        stamp = m.Timestamp(sec=scene.stamp_ns // 10 ** 9, nsec=scene.stamp_ns % 10 ** 9)
        points = [m.Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in scene.vertices_m.tolist()]
        triangles = m.TriangleListPrimitive(points=points, indices=scene.triangles.ravel().tolist(),
                                            color=m.Color(r=SCENE_COLOUR[0], g=SCENE_COLOUR[1], b=SCENE_COLOUR[2],
                                                          a=SCENE_COLOUR[3]))
        entity = m.SceneEntity(timestamp=stamp, frame_id=scene.frame_id, id="fused", triangles=[triangles])
        self.scene_channel.log(m.SceneUpdate(entities=[entity]), log_time=scene.stamp_ns)
        self.scenes += 1

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def summary(self) -> "dict[str, Any]":
        return {**self.counts, "scenes": self.scenes, "port": self.port}


@register_sink
def _live_view(s: "Mapping[str, Any]", context: SinkContext) -> "Sink | None":
    if s.get("live-view") is None and s.get("live-view-mcap") is None:
        return None
    return LiveViewSink(s["live-view-host"], s.get("live-view"), s["live-view-fps"], s["live-view-stride"],
                        context.registry, s.get("live-view-mcap"))
