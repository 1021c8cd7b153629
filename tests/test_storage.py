"""The compact profile for arrays, numcodecs and zarr, with the real libraries."""

import importlib
import importlib.util
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from support import EXAMPLES, SHARED_DATA
from surfpatch.arrays import compact_check, compact_decode, compact_encode

numcodecs = pytest.importorskip("numcodecs")
#: zarr 3 needs Python 3.11 (3.2 needs 3.12): on 3.10 the numcodecs codec is tested alone.
zarr = importlib.import_module("zarr") if importlib.util.find_spec("zarr") else None
needs_zarr = pytest.mark.skipif(zarr is None, reason="zarr 3 is not installed (it needs Python 3.11 or later)")


def depth_stack():
    """Real Kinect frames: the sweep in ../shared/data, else the bundled frame and
    shifted copies of it."""
    sweep = sorted((SHARED_DATA / "kinect_pcl").glob("capture000*_depth_mm.png"))
    if sweep:
        return np.stack([np.asarray(Image.open(path)) for path in sweep])
    frame = np.asarray(Image.open(EXAMPLES / "kinect_capture0001_depth_mm.png"))
    return np.stack([frame, np.roll(frame, 5, axis=1), np.roll(frame, -3, axis=0)])


def within(decoded, original, bound):
    valid = original > 0
    assert np.array_equal(decoded > 0, valid)                          # the mask, exactly
    return np.abs(decoded[valid].astype(float) - original[valid]).max() <= bound


def test_the_array_api_round_trips_integers_and_floats():
    frame = depth_stack()[0]
    data = compact_encode(frame, max_error=1.0)
    assert isinstance(data, bytes) and compact_check(data) and not compact_check(b"\x89PNG\r\n")
    z = compact_decode(data)
    assert z.dtype == np.float64 and np.array_equal(np.isnan(z), frame == 0)
    out = np.empty_like(frame)
    assert compact_decode(data, out=out) is out and within(out, frame, 1.0)
    floats = np.where(frame == 0, np.nan, frame / 3.0)                  # fractional mm
    back = compact_decode(compact_encode(floats, max_error=0.5), dtype=np.float32)
    assert back.dtype == np.float32 and np.array_equal(np.isnan(back), np.isnan(floats))
    assert np.nanmax(np.abs(back - floats)) <= 0.5 + 1e-4
    assert compact_encode(frame[None], max_error=1.0) == data                 # (1, H, W) is the same frame


@pytest.mark.parametrize("array, message", [
    (np.zeros((2, 4, 4), np.uint16), r"\(H, W\) or \(1, H, W\); got shape \(2, 4, 4\)"),
    (np.zeros(16, np.uint16), "got shape"), (np.zeros((4, 4), np.int32), "got int32")])
def test_the_array_api_refuses_what_is_not_one_depth_frame(array, message):
    with pytest.raises(ValueError, match=message):
        compact_encode(array)


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_a_pitch_that_is_not_positive_is_refused_not_written_into_a_record_no_decoder_reads(dtype):
    from surfpatch.codec import InputError
    with pytest.raises(InputError, match="k1_mm must be a positive number of millimetres, got 0.0"):
        compact_encode(np.full((4, 4), 700, dtype), pitch_mm=(0.0, 1.0))


def test_numcodecs_finds_the_codec_by_its_entry_point_in_a_fresh_interpreter():
    code = ("import numcodecs\n"
            "codec = numcodecs.get_codec({'id': 'surfpatch_compact', 'max_error': 1.0})\n"
            "print(type(codec).__module__, codec.get_config()['max_error'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["surfpatch.storage", "1.0"]


@needs_zarr
def test_zarr_finds_the_codec_by_its_entry_point_in_a_fresh_interpreter():
    code = "import zarr.registry\nprint(zarr.registry.get_codec_class('surfpatch.compact').__module__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["surfpatch.zarr3"]


def test_the_numcodecs_codec_keeps_the_bound_and_the_mask_frame_by_frame():
    codec = numcodecs.get_codec({"id": "surfpatch_compact", "max_error": 1.0})
    for frame in depth_stack():
        data = codec.encode(frame)
        assert len(data) < frame.nbytes / 5
        back = codec.decode(data)
        assert back.dtype == np.uint16 and within(back, frame, 1.0)
        out = np.zeros(frame.size, np.uint16)                          # numcodecs may hand a flat buffer
        codec.decode(data, out=out)
        assert np.array_equal(out.reshape(frame.shape), back)


def test_the_effort_travels_in_the_config_and_old_configs_mean_fast():
    frame = depth_stack()[0]
    codec = numcodecs.get_codec({"id": "surfpatch_compact", "max_error": 1.0, "effort": "max"})
    assert numcodecs.get_codec(codec.get_config()).effort == "max"
    data = codec.encode(frame)
    assert b" effort=max " in data.split(b"\n")[0] and within(codec.decode(data), frame, 1.0)
    fast = numcodecs.get_codec({"id": "surfpatch_compact", "max_error": 1.0})       # a 0.4 array's config
    assert fast.effort == "fast" and len(fast.encode(frame)) > len(data)
    with pytest.raises(ValueError, match="effort must be one of fast, max"):
        numcodecs.get_codec({"id": "surfpatch_compact", "effort": "warp"})


@needs_zarr
def test_a_zarr_config_without_an_effort_means_fast():
    from surfpatch.zarr3 import CompactArrayCodec
    assert CompactArrayCodec.from_dict({"name": "surfpatch.compact", "configuration": {"max_error": 1.0}}).effort \
        == "fast"


@needs_zarr
@pytest.mark.parametrize("max_error", [0.0, 1.0])
def test_a_zarr_store_of_real_frames_reads_back_within_the_bound(tmp_path, max_error):
    from surfpatch.zarr3 import CompactArrayCodec
    stack = depth_stack()
    array = zarr.create_array(tmp_path / "depth.zarr", shape=stack.shape, chunks=(1, *stack.shape[1:]),
                              dtype="uint16", fill_value=0, serializer=CompactArrayCodec(max_error=max_error),
                              compressors=None)
    array[:] = stack
    reopened = zarr.open_array(tmp_path / "depth.zarr", mode="r")           # by name, from the entry point
    assert reopened.metadata.to_dict()["codecs"][0] == {"name": "surfpatch.compact", "configuration": {
        "max_error": max_error, "relative_error": 0.0, "effort": "fast"}}
    back = reopened[:]
    for frame, original in zip(back, stack):
        assert within(frame, original, max_error)
    stored = sum(path.stat().st_size for path in (tmp_path / "depth.zarr").rglob("c/*/*/*"))
    assert stored < stack.nbytes / 5                                       # and it is compressed


@needs_zarr
def test_zarr_refuses_chunks_of_several_frames_with_the_shape_to_use(tmp_path):
    from surfpatch.zarr3 import CompactArrayCodec
    array = zarr.create_array(tmp_path / "bad.zarr", shape=(4, 48, 64), chunks=(2, 48, 64), dtype="uint16",
                              fill_value=0, serializer=CompactArrayCodec(max_error=1.0), compressors=None)
    with pytest.raises(ValueError, match=r"one depth frame, \(H, W\) or \(1, H, W\); got shape \(2, 48, 64\)"):
        array[:] = np.full((4, 48, 64), 700, np.uint16)
