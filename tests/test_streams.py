"""One conformance suite for every codec in the registry, as numcodecs has: the config
round-trips through JSON, the frame coder and the stream coders agree, a stream
survives a reset and a lost record, and stream settings never enter the config."""

import json

import numpy as np
import pytest

from support import EXAMPLES
from surfpatch.codec import Grid, RecordError, get_codec, load_grid, registered_codecs

#: Configs to run each registered codec with (the defaults first).  A codec added to
#: the registry without an entry here fails test_every_registered_codec_is_covered.
CONFIGS = {
    "surfpatch.paper.v1": [{}, {"transform": "dwt", "q": 40}, {"transform": "dft", "q": 100, "precision": 6}],
    "surfpatch.compact.v3": [{}, {"max_error_mm": 1.0}, {"max_error_mm": 1.0, "relative_error": 0.0025},
                             {"max_error_mm": 1.0, "effort": "max"}, {"transform": "dct", "q": 50}],
    "surfpatch.compact.v2": [{}, {"max_error_mm": 1.0}, {"transform": "dct", "q": 50}],
}
CASES = [(codec_id, config) for codec_id, configs in CONFIGS.items() for config in configs]


def frames(n=5):
    """A short still sequence from a real frame: sensor noise, holes, the same scene."""
    base = load_grid(EXAMPLES / "azure_kinect_room0_depth_mm.png").z_mm[:96, :128]
    rng = np.random.default_rng(7)
    out = []
    for _ in range(n):
        z = base + rng.integers(-1, 2, base.shape)
        out.append(Grid(np.where(np.isnan(base), np.nan, z), 1.5, 1.5))
    return out


def make(codec_id, config):
    return get_codec({"id": codec_id, **config})


def test_every_registered_codec_is_covered():
    assert set(registered_codecs()) == set(CONFIGS)


@pytest.mark.parametrize("codec_id, config", CASES)
def test_config_round_trips_through_json(codec_id, config):
    codec = make(codec_id, config)
    again = get_codec(json.loads(json.dumps(codec.get_config())))
    assert again.get_config() == codec.get_config() and type(again) is type(codec)
    assert "key_interval" not in codec.get_config()


@pytest.mark.parametrize("codec_id, config", CASES)
def test_a_stateless_stream_decodes_each_frame_as_the_codec_does(codec_id, config):
    codec = make(codec_id, config)
    encoder, decoder = codec.stream_encoder(), codec.stream_decoder()
    assert encoder.stateful is False
    for seq, grid in enumerate(frames()):
        record = encoder.encode(grid, seq)
        assert record == codec.encode(grid)
        streamed, alone = decoder.decode(record, source="test"), codec.decode(record)
        assert np.array_equal(streamed.z_mm, alone.z_mm, equal_nan=True)
        assert streamed.shape == grid.shape and (streamed.k1_mm, streamed.k2_mm) == (1.5, 1.5)
    encoder.reset()
    decoder.reset()


@pytest.mark.parametrize("codec_id, config", CASES)
def test_stream_decoders_refuse_garbage_with_a_record_error(codec_id, config):
    decoder = make(codec_id, config).stream_decoder()
    with pytest.raises(RecordError):
        decoder.decode("not a record\n", source="garbage")


@pytest.mark.parametrize("codec_id, config", [c for c in CASES if c[0] == "surfpatch.compact.v2"
                                              and "transform" not in c[1]])
def test_a_stateful_stream_is_within_the_bound_and_recovers_from_a_lost_record(codec_id, config):
    codec = make(codec_id, config)
    bound = config.get("max_error_mm", 0.0)
    encoder = codec.stream_encoder(key_interval=3)
    assert encoder.stateful is True
    sequence = frames(7)
    records = [encoder.encode(grid, seq) for seq, grid in enumerate(sequence)]
    kinds = [" frame=delta " in r.split("\n", 1)[0] for r in records]
    assert kinds[0] is False and any(kinds), kinds
    decoder = codec.stream_decoder()
    for grid, record in zip(sequence, records):
        z = decoder.decode(record).z_mm
        error = np.abs(z - grid.z_mm)[grid.valid]
        assert np.array_equal(np.isnan(z), ~grid.valid)
        assert error.max() <= np.maximum(bound, config.get("relative_error", 0.0) * grid.z_mm[grid.valid]).max()
    # A lost record: the next delta frame is refused, the next key frame decodes.
    decoder = codec.stream_decoder()
    decoder.decode(records[0])
    first_delta_after_gap = next(k for k in range(2, 7) if kinds[k])
    with pytest.raises(RecordError, match="next key frame"):
        decoder.decode(records[first_delta_after_gap])
    first_key = next(k for k in range(first_delta_after_gap, 7) if not kinds[k])
    decoder.decode(records[first_key])


def test_a_gap_in_the_sequence_numbers_starts_a_key_frame():
    encoder = get_codec({"id": "surfpatch.compact.v2", "max_error_mm": 1.0}).stream_encoder(key_interval=10)
    sequence = frames(4)
    kinds = [" frame=delta " in encoder.encode(grid, seq).split("\n", 1)[0]
             for grid, seq in zip(sequence, (0, 1, 5, 6))]
    assert kinds == [False, True, False, True]


@pytest.mark.parametrize("codec_id, config", [c for c in CASES if c[0] == "surfpatch.paper.v1"] +
                         [("surfpatch.compact.v2", {"transform": "dct", "q": 50})])
def test_frame_codecs_refuse_a_key_interval(codec_id, config):
    with pytest.raises(ValueError, match="key interval"):
        make(codec_id, config).stream_encoder(key_interval=5)


def test_a_020_config_with_its_key_interval_still_builds_the_codec():
    """surfpatch 0.2.0 sent the key interval inside the compact codec config."""
    codec = get_codec({"id": "surfpatch.compact.v2", "max_error_mm": 1.0, "relative_error": 0.0, "key_interval": 5})
    assert codec.get_config() == {"id": "surfpatch.compact.v2", "max_error_mm": 1.0, "relative_error": 0.0}
