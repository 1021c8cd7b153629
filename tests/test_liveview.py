"""--live-view: a real WebSocket client (``websockets``) subscribes to the receiver's
Foxglove server, as Foxglove's app does, and decodes what it is sent with the
protobuf schemas the server advertises."""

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
            while len(channels) < 2:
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
        "/cam_0/points": "foxglove.PointCloud", "/cam_0/depth": "foxglove.RawImage"}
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
