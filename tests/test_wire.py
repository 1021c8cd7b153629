"""The wire format: round trips and every rejection, before any array is built."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from surfpatch.codec import Camera
from surfpatch.daemon.wire import (MAX_HEADER_BYTES, SIGNATURE, WireError, frame_array, header_camera, pack_frame,
                                   pack_record, unpack)


def _frame(**changes):
    z = np.arange(12, dtype=np.uint16).reshape(3, 4)
    return pack_frame(z, sensor="cam-1", seq=7, capture_ns=123, pitch_mm=(1.0, 1.5),
                      camera=Camera(525, 525, 1.5, 1.0, 4, 3, frame_id="cam"), pose=np.eye(4), **changes)


def _with_header(parts, **header_changes):
    header = msgpack.unpackb(parts[2])
    header.update(header_changes)
    return [parts[0], parts[1], msgpack.packb(header), parts[3]]


def test_frame_round_trip():
    message = unpack(_frame())
    assert (message.kind, message.sensor, message.seq, message.capture_ns) == ("frame", "cam-1", 7, 123)
    assert message.header["pitch_mm"] == [1.0, 1.5] and len(message.header["pose"]) == 16
    np.testing.assert_array_equal(frame_array(message), np.arange(12).reshape(3, 4))


@pytest.mark.parametrize("dtype", ["<u2", ">u2", "<f4", "<f8", ">f8"])
def test_dtypes_travel_little_endian(dtype):
    z = np.linspace(0, 5, 6).reshape(2, 3).astype(dtype)
    message = unpack(pack_frame(z, sensor="s", seq=0, capture_ns=0))
    assert message.header["dtype"] == "<" + np.dtype(dtype).str[1:]
    np.testing.assert_array_equal(frame_array(message), z)


def test_record_round_trip_and_unknown_keys_ignored():
    parts = pack_record("1.0 1.0 1 1 100\n1 1 5.0000\n", sensor="s", seq=1, capture_ns=2, shape=(1, 1),
                        codec={"id": "surfpatch.paper.v1", "transform": "dct", "q": 100, "precision": 4},
                        future_field="ignored")
    message = unpack(parts)
    assert message.kind == "record" and message.payload.startswith(b"1.0 1.0")
    assert message.header["codec"]["transform"] == "dct"


def test_topic_is_first_for_prefix_filtering():
    assert _frame()[0] == b"frame.cam-1" and _frame()[1] == SIGNATURE


REJECTIONS = [
    ("bad_parts", lambda p: p[:3]),
    ("bad_parts", lambda p: p + [b"extra"]),
    ("bad_signature", lambda p: [p[0], b"jupyter", p[2], p[3]]),
    ("bad_version", lambda p: [p[0], b"surfpatch/2", p[2], p[3]]),
    ("bad_topic", lambda p: [b"hello.cam-1"] + p[1:]),
    ("bad_topic", lambda p: [b"frame.other"] + p[1:]),
    ("bad_header", lambda p: [p[0], p[1], b"\xc1\xc1", p[3]]),
    ("bad_header", lambda p: [p[0], p[1], msgpack.packb([1, 2, 3]), p[3]]),
    # A msgpack "bomb": a header declaring a 2**31-element array is refused by the
    # schema-sized limits before msgpack allocates it.
    ("bad_header", lambda p: [p[0], p[1], b"\x81\xa1a\xdd\x7f\xff\xff\xff", p[3]]),
    ("bad_header", lambda p: [p[0], p[1], msgpack.packb({"sensor": "cam-1", "x": "y" * 5000}), p[3]]),
    ("header_too_large", lambda p: [p[0], p[1], b"\x00" * (MAX_HEADER_BYTES + 1), p[3]]),
    ("bad_header", lambda p: _with_header(p, seq=-1)),
    ("bad_header", lambda p: _with_header(p, seq=True)),
    ("bad_header", lambda p: _with_header(p, capture_ns="now")),
    ("bad_header", lambda p: _with_header(p, received_ns=-5)),
    ("bad_header", lambda p: _with_header(p, received_ns=1.5)),
    ("bad_shape", lambda p: _with_header(p, shape=[3])),
    ("bad_shape", lambda p: _with_header(p, shape=[3, 0])),
    ("oversize", lambda p: _with_header(p, shape=[100000, 100000])),
    ("bad_dtype", lambda p: _with_header(p, dtype="|O")),
    ("bad_dtype", lambda p: _with_header(p, dtype="<i8")),
    ("size_mismatch", lambda p: p[:3] + [p[3][:-2]]),
    ("size_mismatch", lambda p: _with_header(p, dtype="<f8")),
    ("bad_sensor", lambda p: _with_header(p, sensor="../etc")),
    ("bad_header", lambda p: _with_header(p, pose=[1.0] * 15)),
    ("bad_header", lambda p: _with_header(p, pitch_mm=["a", "b"])),
    ("bad_header", lambda p: _with_header(p, intrinsics={"fx": 1})),
    ("bad_camera", lambda p: _with_header(p, camera={"fx": 525, "fy": 525, "cx": 1.5, "cy": 1.0})),
    ("bad_camera", lambda p: _with_header(p, camera={**Camera(525, 525, 1.5, 1.0, 8, 6).get_config()})),
    ("bad_camera", lambda p: _with_header(p, camera={**Camera(525, 525, 1.5, 1.0, 4, 3).get_config(), "fx": -1})),
    ("bad_camera", lambda p: _with_header(p, camera={**Camera(525, 525, 1.5, 1.0, 4, 3).get_config(),
                                                     "depth_scale": 0})),
    ("bad_camera", lambda p: _with_header(p, camera="kinect")),
    ("bad_camera", lambda p: _with_header(p, camera={**Camera(525, 525, 1.5, 1.0, 4, 3).get_config(),
                                                     "distortion": [0.1] * 4, "distortion_model": "tilted"})),
    ("bad_camera", lambda p: _with_header(p, camera={**Camera(525, 525, 1.5, 1.0, 4, 3).get_config(),
                                                     "distortion": [0.1] * 5, "distortion_model": "equidistant"})),
    ("bad_camera", lambda p: _with_header(p, camera=None, intrinsics={"fx": 0, "fy": 525, "cx": 1, "cy": 1})),
]


def test_every_distortion_model_travels_and_a_record_says_when_the_encoder_took_the_frame_in():
    fisheye = Camera(286.2, 287.2, 1.5, 1.0, 4, 3, (-0.0111, 0.0512, -0.0484, 0.0095), "fish", 1000.0, "equidistant")
    z = np.arange(12, dtype=np.uint16).reshape(3, 4)
    assert unpack(pack_frame(z, sensor="s", seq=0, capture_ns=5, camera=fisheye)).camera == fisheye
    record = dict(sensor="s", seq=0, capture_ns=5, shape=(1, 1), codec={"id": "x"})
    assert unpack(pack_record("r", received_ns=9, **record)).entered_ns == 9
    assert unpack(pack_record("r", **record)).entered_ns == 5                # an older encoder's record


def test_the_camera_travels_and_an_older_senders_intrinsics_are_read_at_the_frames_size():
    message = unpack(_frame())
    assert header_camera(message.header) == Camera(525, 525, 1.5, 1.0, 4, 3, frame_id="cam")
    old = _with_header(_frame(), intrinsics={"fx": 500, "fy": 501, "cx": 1.5, "cy": 1.0})
    header = msgpack.unpackb(old[2])
    del header["camera"]
    message = unpack([old[0], old[1], msgpack.packb(header), old[3]])
    assert header_camera(message.header) == Camera(500, 501, 1.5, 1.0, 4, 3)
    assert header_camera(unpack(pack_frame(np.zeros((3, 4), np.uint16), sensor="s", seq=0, capture_ns=0)).header) \
        is None


@pytest.mark.parametrize("reason, mutate", REJECTIONS)
def test_rejections(reason, mutate):
    with pytest.raises(WireError) as info:
        unpack(mutate(_frame()))
    assert info.value.reason == reason
    assert "\n" not in str(info.value)


def test_record_needs_codec():
    parts = pack_record("x", sensor="s", seq=0, capture_ns=0, shape=(1, 1), codec={})
    unpack(parts)
    header = msgpack.unpackb(parts[2])
    del header["codec"]
    with pytest.raises(WireError, match="codec"):
        unpack([parts[0], parts[1], msgpack.packb(header), parts[3]])


def test_pack_refuses_what_unpack_would_refuse():
    with pytest.raises(WireError):
        pack_frame(np.zeros((2, 2), np.int64), sensor="s", seq=0, capture_ns=0)
    with pytest.raises(WireError):
        pack_frame(np.zeros(4, np.uint16), sensor="s", seq=0, capture_ns=0)
    with pytest.raises(WireError):
        pack_frame(np.zeros((2, 2), np.uint16), sensor="bad sensor", seq=0, capture_ns=0)



@settings(max_examples=300, deadline=None)
@given(st.integers(0, 3), st.binary(max_size=300), st.integers(0, 2 ** 16))
def test_garbled_messages_fail_only_with_wire_error(part, junk, where):
    """Random bytes spliced into any frame of a good message: unpack either returns a
    message whose payload fits its header, or raises WireError; nothing else."""
    parts = _frame()
    where = where % (len(parts[part]) + 1)
    parts[part] = parts[part][:where] + junk + parts[part][where + len(junk) // 2:]
    try:
        message = unpack(parts)
    except WireError:
        return
    if message.kind == "frame":
        assert frame_array(message).size == message.header["shape"][0] * message.header["shape"][1]


def test_a_damaged_payload_is_refused_by_its_checksum_unless_the_caller_checked_it_already():
    import numpy as np
    from surfpatch.daemon.wire import WireError, pack_frame, unpack
    parts = pack_frame(np.arange(12, dtype=np.uint16).reshape(3, 4), sensor="cam0", seq=0, capture_ns=1)
    damaged = parts[:3] + [bytes([parts[3][0] ^ 1]) + parts[3][1:]]
    with pytest.raises(WireError) as refused:
        unpack(damaged)
    assert refused.value.reason == "bad_checksum"
    assert unpack(damaged, checksum=False).seq == 0                 # every other check still runs
    with pytest.raises(WireError):
        unpack(damaged[:3] + [damaged[3][:-2]], checksum=False)
