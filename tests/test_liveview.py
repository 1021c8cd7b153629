"""--live-view: a real WebSocket client (``websockets``) subscribes to the receiver's
Foxglove server, as Foxglove's app does, and decodes what it is sent with the
protobuf schemas the server advertises; --live-view-mcap's file, read with the mcap
library and decoded with the schemas it holds, has the poses and the fused scene."""

import asyncio
import base64
import json
import struct

import numpy as np
import pytest

from support import free_port, in_process_receiver

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
pytest.importorskip("google.protobuf")

from surfpatch.codec import CompactCodec  # noqa: E402
from surfpatch.daemon.encoding import encode_frame  # noqa: E402
from surfpatch.daemon.reconstruct import reconstruct  # noqa: E402
from surfpatch.daemon.wire import pack_frame  # noqa: E402
from surfpatch.simulators import build_simulator, simulated_wire  # noqa: E402


def message_class(channel):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def records(count):
    simulator = build_simulator("face", camera="pinhole", sensor="ideal")
    config = CompactCodec(max_error_mm=1.0).get_config()
    for seq in range(count):
        depth, fields = simulated_wire(simulator.render(seq), simulator.camera)
        yield encode_frame(pack_frame(depth, sensor="cam-0", seq=seq, capture_ns=10 ** 9 + seq, **fields), config)[0]


def test_a_foxglove_client_gets_each_frame_s_points_and_depth(tmp_path):
    port = free_port()
    receiver = in_process_receiver(tmp_path, **{"live-view": port, "live-view-fps": 1000.0, "live-view-stride": 4})
    parts = list(records(3))

    async def client():
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                      max_size=16 << 20) as socket:
            info = json.loads(await asyncio.wait_for(socket.recv(), 10))
            receiver.handle(parts[0])                  # the sensor's channels appear with its first frame
            channels = {}
            while not {"/cam_0/points", "/cam_0/depth"} <= set(channels):
                said = json.loads(await asyncio.wait_for(socket.recv(), 10))
                channels.update({c["topic"]: c for c in said.get("channels", [])})
            await socket.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": number, "channelId": channels[topic]["id"]}
                for number, topic in enumerate(("/cam_0/points", "/cam_0/depth"))]}))
            await asyncio.sleep(0.5)
            for later in parts[1:]:
                receiver.handle(later)
            got = [await asyncio.wait_for(socket.recv(), 10) for _ in range(4)]
            return info, channels, got

    info, channels, got = asyncio.run(client())
    summary = receiver.summary()["live_view"]
    for sink in receiver.sinks:
        sink.close()
    receiver.jsonl.close()
    assert info["op"] == "serverInfo" and summary["sent"] == 3 and summary["port"] == port
    assert {topic: c["schemaName"] for topic, c in channels.items()} == {
        "/cam_0/points": "foxglove.PointCloud", "/cam_0/depth": "foxglove.RawImage",
        "/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate"}
    classes = [message_class(channels["/cam_0/points"]), message_class(channels["/cam_0/depth"])]
    _, grid = reconstruct(parts[2])
    expected = grid.camera.points_m(grid.z_mm)[::4, ::4].reshape(-1, 3)
    expected = expected[np.isfinite(expected[:, 2])].astype(np.float32)
    decoded = {}
    for data in got:
        opcode, subscription, log_time = struct.unpack_from("<BIQ", data)
        assert opcode == 1
        decoded[(subscription, log_time)] = classes[subscription].FromString(data[13:])
    points = decoded[(0, 10 ** 9 + 2)]
    assert points.frame_id == "sim_optical_frame" and points.point_stride == 12
    assert np.array_equal(np.frombuffer(points.data, "<f4").reshape(-1, 3), expected)
    depth = decoded[(1, 10 ** 9 + 2)]
    assert (depth.width, depth.height, depth.encoding) == (640, 480, "32FC1")
    image = np.frombuffer(depth.data, "<f4").reshape(480, 640)
    assert np.array_equal(np.isnan(image), np.isnan(grid.z_mm))
    assert np.nanmax(np.abs(image - grid.z_mm / 1000)) < 1e-6


def test_frames_past_the_rate_are_counted_not_sent(tmp_path):
    receiver = in_process_receiver(tmp_path, **{"live-view": free_port(), "live-view-fps": 0.1})
    for parts in records(3):
        receiver.handle(parts)
    summary = receiver.summary()["live_view"]
    for sink in receiver.sinks:
        sink.close()
    receiver.jsonl.close()
    assert (summary["sent"], summary["rate"]) == (1, 2)


def _protobuf_messages(path):
    """{topic: [(log_time, message)]} of an MCAP in protobuf, decoded with its own schemas."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader
    classes, out = {}, {}
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(file)
                found = pool.FindMessageTypeByName(schema.name)
                classes[schema.id] = (schema.name, message_factory.GetMessageClass(found))
            name, cls = classes[schema.id]
            out.setdefault(channel.topic, []).append((name, message.log_time, cls.FromString(message.data)))
    return out


def test_the_live_view_mcap_has_the_poses_and_the_fused_scene_in_foxglove_schemas(tmp_path):
    o3d = pytest.importorskip("open3d")
    from surfpatch.daemon.poses import pose_mm
    simulator = build_simulator("face", camera="pinhole", sensor="ideal", pose="orbit", speed=40.0)
    path = tmp_path / "live.mcap"
    receiver = in_process_receiver(tmp_path, fuse="tsdf", **{"voxel-mm": 2.0, "fuse-every": 3,
                                                              "live-view-mcap": str(path), "live-view-fps": 1000.0})
    config = CompactCodec(max_error_mm=1.0).get_config()
    poses = {}
    for seq in range(6):
        frame = simulator.render(seq)
        depth, fields = simulated_wire(frame, simulator.camera)
        parts, _ = encode_frame(pack_frame(depth, sensor="sim0", seq=seq, capture_ns=10 ** 9 + seq, **fields), config)
        poses[10 ** 9 + seq] = np.reshape(fields["pose"], (4, 4))
        receiver.handle(parts)
    for sink, failures in receiver.sinks.finish():
        assert failures == []
    summary = receiver.summary()
    for sink in receiver.sinks:
        sink.close()
    receiver.jsonl.close()
    got = _protobuf_messages(path)
    assert {topic: {name for name, _, _ in items} for topic, items in got.items()} == {
        "/sim0/points": {"foxglove.PointCloud"}, "/sim0/depth": {"foxglove.RawImage"},
        "/tf": {"foxglove.FrameTransforms"}, "/scene": {"foxglove.SceneUpdate"}}
    assert len(got["/sim0/points"]) == len(got["/tf"]) == 6 == summary["live_view"]["sent"]
    for _, log_time, message in got["/tf"]:            # each frame's camera in world, its record's pose
        (transform,) = message.transforms
        assert (transform.parent_frame_id, transform.child_frame_id) == ("world", "sim_optical_frame")
        t, q = transform.translation, transform.rotation
        np.testing.assert_allclose(pose_mm((t.x, t.y, t.z), (q.x, q.y, q.z, q.w)), poses[log_time], atol=1e-9)
    # A scene every time fusion wrote its mesh; the last is the written mesh, in metres.
    scenes = got["/scene"]
    assert len(scenes) == summary["live_view"]["scenes"] >= 1
    (entity,) = scenes[-1][2].entities
    assert (entity.id, entity.frame_id) == ("fused", "world")
    (triangles,) = entity.triangles
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "scene.ply"))
    assert len(mesh.triangles) <= 100_000
    vertices = np.array([(p.x, p.y, p.z) for p in triangles.points])
    np.testing.assert_allclose(vertices, np.asarray(mesh.vertices) / 1000.0, atol=1e-6)
    assert np.array_equal(np.reshape(triangles.indices, (-1, 3)), np.asarray(mesh.triangles))


def test_a_live_view_mcap_that_is_there_is_refused_in_one_line(tmp_path):
    (tmp_path / "live.mcap").write_bytes(b"mine")
    with pytest.raises(Exception, match=r"--live-view-mcap .*live.mcap"):
        in_process_receiver(tmp_path, **{"live-view-mcap": str(tmp_path / "live.mcap")})
    assert (tmp_path / "live.mcap").read_bytes() == b"mine"
