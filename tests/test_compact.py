"""The compact profile: exact error bounds, lossless, mask, temporal streams, damaged
records, golden records, transform mode."""

import base64
import itertools
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from support import EXAMPLES, GOLDEN, golden_grid
from surfpatch.codec import CompactCodec, Grid, InputError, PaperCodec, RecordError, get_codec, load_grid
from surfpatch.codec.compact import (FORMAT, TemporalDecoder, TemporalEncoder, decode_compact, encode_compact,
                                     parse_compact_header, seal_record)
from surfpatch.codec.compact.armour import ALPHABETS, armour, armoured_length, dearmour
from surfpatch.codec.compact.entropy import pack_streams, unpack_streams
from surfpatch.codec.names import EFFORTS


def within_bound(decoded, z, max_error, relative=0.0):
    valid = ~np.isnan(z)
    assert np.array_equal(np.isnan(decoded), ~valid), "the mask must round-trip exactly"
    bound = np.maximum(max_error, relative * np.abs(z[valid]))
    return np.all(np.abs(decoded[valid] - z[valid]) <= bound)


def kinect_frame():
    return load_grid(EXAMPLES / "kinect_capture0001_depth_mm.png")


# ------------------------------------------------------------------ bound mode

integer_grids = hnp.arrays(np.float64, st.tuples(st.integers(1, 24), st.integers(1, 24)),
                           elements=st.one_of(st.integers(-70000, 70000).map(float), st.just(np.nan),
                                              st.sampled_from([0.0, 65535.0, 2.0 ** 40])))
float_grids = hnp.arrays(np.float64, st.tuples(st.integers(1, 20), st.integers(1, 20)),
                         elements=st.one_of(st.floats(-1e5, 1e5, allow_nan=False), st.just(np.nan)))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(integer_grids, st.sampled_from([0.0, 0.5, 1.0, 2.0, 3.7, 50.0]), st.sampled_from([0.0, 0.001, 0.0025, 0.3]),
       st.sampled_from(EFFORTS))
def test_the_bound_holds_exactly_on_integer_grids(z, max_error, relative, effort):
    decoded = decode_compact(encode_compact(Grid(z), max_error, relative, effort=effort)).z_mm
    assert within_bound(decoded, z, max_error, relative)
    if max_error < 1 and relative * np.nanmax(np.abs(z), initial=0) < 1:
        np.testing.assert_array_equal(decoded, z)          # nothing to merge: lossless, bit for bit


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(float_grids, st.sampled_from([1e-3, 0.01, 0.25, 1.0, 7.0]), st.sampled_from([0.0, 0.01]),
       st.sampled_from(EFFORTS))
def test_the_bound_holds_exactly_on_fractional_grids(z, max_error, relative, effort):
    decoded = decode_compact(encode_compact(Grid(z), max_error, relative, effort=effort)).z_mm
    assert within_bound(decoded, z, max_error, relative)


@pytest.mark.parametrize("z", [np.full((5, 7), np.nan), np.full((1, 1), 812.0), np.full((1, 1), np.nan),
                               np.full((3, 9), 1234.0), np.arange(40.0).reshape(1, 40), np.arange(40.0).reshape(40, 1)])
def test_degenerate_grids_round_trip(z):
    for max_error, effort in itertools.product((0.0, 1.0), EFFORTS):
        decoded = decode_compact(encode_compact(Grid(z), max_error, effort=effort)).z_mm
        assert within_bound(decoded, z, max_error)


#: Every real depth frame in ../shared/data (the frames results/compact_bench.md measures).
SHARED_FRAMES = ([f"kinect_pcl/capture000{k}_depth_mm.png" for k in range(1, 6)] + ["kinect_pcl/person_depth_mm.png"]
                 + [f"kinect_pcl/frame_20121214T1422{t}_depth.tiff" for t in ("55.814212", "56.068683", "56.332395")]
                 + [f"azure_kinect_zdepth/TestVector{v}.png" for v in ("0_Room0", "0_Room1", "1_Ceiling0",
                                                                        "1_Ceiling1")])


@pytest.mark.parametrize("name", SHARED_FRAMES, ids=lambda name: name.split("/")[-1])
def test_every_effort_keeps_the_bound_and_the_mask_on_every_real_frame(name):
    """And on every real frame effort max is smaller than fast (its learned contexts
    pay for their tree), and decodes to the very grid fast does: the effort changes
    only the entropy coding, so the error statistics tested below hold at both."""
    from support import shared
    grid = load_grid(shared(name))
    for max_error in (0.0, 1.0, 2.0):
        sizes, grids = {}, {}
        for effort in EFFORTS:
            text = encode_compact(grid, max_error, effort=effort)
            grids[effort] = decode_compact(text).z_mm
            assert within_bound(grids[effort], grid.z_mm, max_error)
            sizes[effort] = len(text)
        assert sizes["max"] < sizes["fast"]
        assert grids["max"].tobytes() == grids["fast"].tobytes()


depth_frames = hnp.arrays(np.uint16, st.tuples(st.integers(1, 24), st.integers(1, 24)),
                         elements=st.one_of(st.just(0), st.integers(1, 65535), st.integers(700, 720)))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(depth_frames, st.sampled_from([(0.0, 0.0), (1.0, 0.0), (3.0, 0.0), (1.0, 0.0025)]))
def test_a_depth_frame_as_integers_codes_exactly_as_its_float_grid(depth, bound):
    """Grid.of_depth (the daemon's uint16 frames, no float64 copy) gives the same
    record, byte for byte, as the float grid with NaN for 0, in every profile."""
    integers = Grid.of_depth(depth, 1.5, 2.0)
    floats = Grid(np.where(depth == 0, np.nan, depth.astype(float)), 1.5, 2.0)
    assert integers.shape == depth.shape and np.array_equal(integers.valid, depth != 0)
    assert np.array_equal(integers.z_mm, floats.z_mm, equal_nan=True)
    if depth.any():
        assert encode_compact(Grid.of_depth(depth, 1.5, 2.0), *bound) == encode_compact(floats, *bound)
        assert PaperCodec(q=50).encode(Grid.of_depth(depth, 1.5, 2.0)) == PaperCodec(q=50).encode(floats)
        encoders = [TemporalEncoder(bound[0], bound[1], key_interval=3) for _ in range(2)]
        for seq in range(3):            # the second and third are delta frames against the first
            assert (encoders[0].encode(Grid.of_depth(depth, 1.5, 2.0), seq)
                    == encoders[1].encode(Grid(floats.z_mm, 1.5, 2.0), seq))


def test_a_real_depth_frame_as_integers_codes_exactly_as_its_float_grid():
    frame = kinect_frame()
    depth = np.where(frame.valid, frame.z_mm, 0).astype(np.uint16)
    for max_error in (0.0, 1.0, 2.0):
        record = encode_compact(Grid.of_depth(depth, frame.k1_mm, frame.k2_mm), max_error)
        assert record == encode_compact(frame, max_error)


@pytest.mark.parametrize("array, message", [(np.zeros((4, 4), np.float32), "float32"),
                                            (np.zeros(4, np.uint16), "shape"), (np.zeros((2, 2), np.int32), "int32")])
def test_a_depth_frame_must_be_two_dimensional_uint16(array, message):
    with pytest.raises(InputError, match=message):
        Grid.of_depth(array, 1.0, 1.0)


def test_lossless_is_bit_exact_on_a_real_frame_and_much_smaller_than_raw():
    grid = kinect_frame()
    text = encode_compact(grid, 0.0)
    back = decode_compact(text)
    np.testing.assert_array_equal(back.z_mm, grid.z_mm)
    assert (back.k1_mm, back.k2_mm) == (grid.k1_mm, grid.k2_mm)
    assert grid.z_mm.size * 2 / len(text) > 12          # measured 13.9:1, armour included


def test_larger_bounds_give_smaller_records_within_the_bound():
    grid = kinect_frame()
    sizes = []
    for max_error, relative in ((0, 0), (1, 0), (5, 0), (1, 0.01)):
        text = encode_compact(grid, max_error, relative)
        assert within_bound(decode_compact(text).z_mm, grid.z_mm, max_error, relative)
        sizes.append(len(text))
    assert sizes[0] >= sizes[1] > sizes[2] and sizes[3] < sizes[1]


def test_fractional_samples_cannot_be_lossless():
    with pytest.raises(InputError, match="integer-mm"):
        encode_compact(Grid(np.array([[1.5, 2.0]])), 0.0)


def test_a_record_is_two_printable_lines_with_its_settings_first():
    text = encode_compact(kinect_frame(), 1.0, 0.0025)
    header, payload = text.rstrip("\n").split("\n")
    assert header.startswith(FORMAT + " mode=bound shape=480x640 ")
    assert "max_error=1.0" in header and "relative_error=0.0025" in header and "frame=key" in header
    assert "effort=fast" in header
    fields = parse_compact_header(header)
    raw = base91_reference(payload, fields.payload_bytes)     # the armour, read by a plain big integer
    covered = header.rsplit(" crc32=", 1)[0].encode()
    assert fields.payload_bytes == len(raw) and fields.crc32 == zlib.crc32(covered + raw)
    assert all(33 <= ord(c) < 127 and c not in "\"\\," for c in payload)     # JSON- and CSV-safe


def base91_reference(text, n_bytes):
    """Format 3's armour decoded the slow, obvious way: each 8 characters a base-91
    number of 52 bits, the bits concatenated, the first n_bytes bytes taken."""
    digit = {c: i for i, c in enumerate(ALPHABETS[91].decode())}
    bits = 0
    for g in range(0, len(text), 8):
        value = 0
        for ch in text[g:g + 8]:
            value = value * 91 + digit[ch]
        assert value < 2 ** 52
        bits = (bits << 52) | value
    total = 52 * (len(text) // 8)
    return (bits >> (total - 8 * n_bytes)).to_bytes(n_bytes, "big")


def test_placement_travels_in_the_header():
    pose = np.eye(4)
    pose[:3, 3] = (1.5, -2.0, 3.25)
    grid = Grid(golden_grid(), 3.0, 0.25, (10.0, -4.5), pose)
    back = decode_compact(encode_compact(grid, 0.01))
    assert (back.k1_mm, back.k2_mm, back.origin_mm) == (3.0, 0.25, (10.0, -4.5))
    np.testing.assert_array_equal(back.pose, pose)


# ------------------------------------------------------------------ damaged records

def test_every_truncation_and_flipped_character_is_rejected():
    text = encode_compact(Grid(golden_grid()), 0.05)
    header, payload = text.rstrip("\n").split("\n")
    for cut in (1, 7, len(payload) // 2, len(payload) - 1):
        with pytest.raises(RecordError):
            decode_compact(header + "\n" + payload[:cut] + "\n")
    for position in list(range(0, len(payload), 3)) + [len(payload) - 1]:
        changed = "0" if payload[position] != "0" else "1"
        with pytest.raises(RecordError, match="CRC|base-91|truncated|padding"):
            decode_compact(header + "\n" + payload[:position] + changed + payload[position + 1:] + "\n")


@pytest.mark.parametrize("change, message", [
    (lambda h: h.replace("surfpatch-compact/3", "surfpatch-compact/4"), "not a compact format this version reads"),
    (lambda h: h.replace("surfpatch-compact/3", "surfpatch-kompakt/3"), "not a compact record"),
    (lambda h: h.replace("surfpatch-compact/3", "surfpatch-compact/2"), "unknown words: effort"),
    (lambda h: h.replace("effort=fast", "effort=warp"), "effort='warp' is not one of fast, max"),
    (lambda h: h.replace(" effort=fast", ""), "no effort="),
    (lambda h: h.replace("shape=6x13", "shape=13x6"), "CRC"),
    (lambda h: h.replace("max_error=0.05", "max_error=0.5"), "CRC"),
    (lambda h: h.replace("shape=6x13", "shape=99999x99999"), "limit"),
    (lambda h: h.replace("max_error=0.05", "max_error=-1"), "out of range"),
    (lambda h: h.replace("frame=key", "frame=maybe"), "key or delta"),
    (lambda h: h.replace(" bytes=", " colour=blue bytes="), "unknown words"),
    (lambda h: h + " colour=blue", "words after crc32="),
    (lambda h: h.replace("k1=1.0", "k1=0"), "positive"),
])
def test_a_tampered_header_is_rejected_by_name(change, message):
    header, payload = encode_compact(Grid(golden_grid()), 0.05).rstrip("\n").split("\n")
    with pytest.raises(RecordError, match=message):
        decode_compact(change(header) + "\n" + payload + "\n")


@pytest.mark.parametrize("word", ["origin=5.0,7.0", "pose=" + ",".join(["1.0", "0.0", "0.0", "0.0"] * 4),
                                  "camera=525.0,525.0,319.5,239.5"])
def test_a_word_after_the_crc_is_refused_not_believed(word):
    """The checksum covers the header up to crc32=: a placement appended after it would
    move or rotate the patch unchecked (the red team's 5,028 silent mutants)."""
    record = encode_compact(Grid(golden_grid()), 1.0)
    header, payload = record.split("\n", 1)
    with pytest.raises(RecordError, match="words after crc32="):
        decode_compact(header + " " + word + "\n" + payload)


def test_a_version_1_record_is_refused_with_the_reason():
    header, payload = encode_compact(Grid(golden_grid()), 0.05).rstrip("\n").split("\n")
    with pytest.raises(RecordError, match="surfpatch-compact/1 is the format of surfpatch 0.1.*re-encode"):
        decode_compact(header.replace("surfpatch-compact/3", "surfpatch-compact/1") + "\n" + payload + "\n")


@pytest.mark.parametrize("base, payload, n_bytes, message", [
    (85, "00,00", 4, "not base-85"), (85, "~~~~~", 4, "above 2"), (85, "000000", 4, "truncated or padded"),
    (85, "0000001", 5, "canonical"),
    (91, "0000,000", 6, "not base-91"), (91, "~~~~~~~~", 6, "above 2"), (91, "0" * 9, 6, "truncated or padded"),
    (91, "00000001", 6, "padding"), (91, "0" * 16, 6, "needs 8")])
def test_bad_armour_is_named(base, payload, n_bytes, message):
    with pytest.raises(RecordError, match=message):
        dearmour(payload, base, n_bytes)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_mutated_payloads_raise_only_record_errors(data):
    """With the CRC recomputed, damage reaches the payload decoder itself (and at
    effort max its context tree)."""
    effort = data.draw(st.sampled_from(EFFORTS))
    header, payload = encode_compact(golden_frame(), 1.0, effort=effort).rstrip("\n").split("\n")
    raw = bytearray(dearmour(payload, 91, parse_compact_header(header).payload_bytes))
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    raw = bytes(raw[:data.draw(st.integers(1, len(raw)))])
    try:
        grid = decode_compact(seal_record(parse_compact_header(header), raw))
    except RecordError:
        return
    assert grid.shape == (48, 64)     # decoding garbage that happens to parse still gives the header's grid


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_mutated_delta_frames_raise_only_record_errors(data):
    """The same for a delta frame of a real crop: the walk-order residual section, its
    two rANS states and the reference's contexts all meet damage."""
    z = golden_frame().z_mm
    encoder = TemporalEncoder(1.0, key_interval=4)
    key = encoder.encode(Grid(z))
    moved = z.copy()
    moved[10:20, 10:30] += 3.0
    delta = encoder.encode(Grid(moved))
    header, payload = delta.rstrip("\n").split("\n")
    assert "frame=delta" in header
    raw = bytearray(dearmour(payload, 91, parse_compact_header(header).payload_bytes))
    for _ in range(data.draw(st.integers(1, 3))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    raw = bytes(raw[:data.draw(st.integers(1, len(raw)))])
    decoder = TemporalDecoder()
    decoder.decode(key)
    try:
        grid = decoder.decode(seal_record(parse_compact_header(header), raw))
    except RecordError:
        return
    assert grid.shape == z.shape


@pytest.mark.parametrize("tree, message", [
    (b"", "ends early"), (b"\x01", "malformed"), (b"\x08\x00\x00\x00", "malformed"),
    (b"\x01\x02\x00\x00", "outside 0..1"), (b"\x02\x17\x00\x00", "outside 0..22"), (b"\x00\x00", "left over"),
    (None, "more than 255 leaves")])
def test_a_malformed_context_tree_is_refused_by_name(tree, message):
    if tree is None:
        tree = comb_tree([(1, 24), (2, 7), (3, 2)])         # a valid tree of 24 x 7 x 2 = 336 leaves
    from surfpatch.codec.compact.contexts import read_contexts
    with pytest.raises(RecordError, match=message):
        read_contexts(tree)


def comb_tree(properties):
    """Tree bytes (preorder) that split each (property, values) in turn into single
    values, each leaf of one split by the next property."""
    if not properties:
        return b"\0"
    (p, values), rest = properties[0], properties[1:]
    out = b""
    for threshold in range(values - 1):         # a comb: value <= t left (a leaf of it), the rest right
        out += bytes([p + 1, threshold]) + comb_tree(rest)
    return out + comb_tree(rest)


def test_a_context_tree_gives_every_cell_one_context():
    from surfpatch.codec.compact.kernels import walk
    from surfpatch.codec.compact.contexts import read_contexts
    # Split on stride (0 | 1, 2), then the right side on west (<= 3 | > 3): three leaves.
    table, n_contexts = read_contexts(b"\x01\x00\x00\x03\x03\x00\x00")
    table = table.reshape(walk.CELL_SHAPE)
    assert n_contexts == 3 and np.all(table[0] == 0)
    assert np.all(table[1:, :, :4] == 1) and np.all(table[1:, :, 4:] == 2)
    assert read_contexts(comb_tree([(1, 24), (2, 7)]))[1] == 168           # the largest trees are fine


def test_the_entropy_layer_and_its_kernels_agree_on_the_alphabet():
    from surfpatch.codec.compact import entropy
    from surfpatch.codec.compact.kernels import rans
    assert entropy.MAX_TOKENS == rans.MAX_TOKENS


def test_the_coder_divides_by_multiplying_exactly():
    """rANS encoding divides the state (below 2**32) by a 12-bit frequency with a
    multiply and shifts; check it against integer division at every frequency, on
    the states where an error would show: multiples of f, one below and one above,
    and the ends of the range."""
    from numba import njit

    from surfpatch.codec.compact.kernels import rans

    @njit
    def worst(frequencies, states):
        multiplier, shift = rans.reciprocals(frequencies)
        mismatches = 0
        for e in range(frequencies.size):
            f = np.uint64(frequencies[e])
            for x in states:
                for y in (x // f * f - np.uint64(1), x // f * f, x // f * f + np.uint64(1), x):
                    if y < np.uint64(1 << 32) and rans.quotient(y, f, multiplier[e], shift[e]) != y // f:
                        mismatches += 1
        return mismatches

    frequencies = np.arange(1, rans.PROB_SCALE + 1, dtype=np.int64)
    states = np.concatenate([np.arange(2 ** 16, 2 ** 16 + 64), np.arange(2 ** 32 - 64, 2 ** 32),
                             np.random.default_rng(2).integers(2 ** 16, 2 ** 32, 256)]).astype(np.uint64)
    assert worst(frequencies, states) == 0


def test_entropy_streams_and_armour_round_trip():
    rng = np.random.default_rng(1)
    streams = [rng.integers(-3, 4, 1000), np.zeros(0, np.int64), rng.integers(-2 ** 40, 2 ** 40, 50),
               np.array([5]), rng.geometric(0.01, 3000), np.zeros(70, np.int64)]
    back = unpack_streams(pack_streams(streams), len(streams), 10 ** 6)
    assert all(np.array_equal(a, b) for a, b in zip(streams, back))
    for n in list(range(30)) + [1000, 1001]:
        data = rng.bytes(n)
        assert armour(data, 85) == base64.b85encode(data).decode() and dearmour(armour(data, 85), 85, n) == data
        text = armour(data, 91)
        assert len(text) == armoured_length(n, 91) == 8 * -(-8 * n // 52)
        assert base91_reference(text, n) == data and dearmour(text, 91, n) == data


# ------------------------------------------------------------------ temporal

def moving_frames(count=7, shape=(40, 56)):
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    frames = []
    for t in range(count):
        z = np.rint(900 + 40 * np.sin(cols / 7.0) + 2 * rows + (t % 3)).astype(float)
        z[5:12, 10 + t:20 + t] = 640.0               # an object sliding across
        z[30:33, :8] = np.nan
        frames.append(Grid(z, 1.5, 1.5))
    return frames


def test_temporal_frames_decode_within_the_bound_and_resume_after_a_loss():
    frames = moving_frames()
    encoder = TemporalEncoder(1.0, key_interval=3)
    records = [encoder.encode(grid) for grid in frames]
    kinds = [r.split("\n", 1)[0].split(" frame=")[1].split(" ")[0] for r in records]
    assert kinds[0] == "key" and kinds[3] == "key" and kinds[6] == "key" and "delta" in kinds
    decoder = TemporalDecoder()
    for grid, record in zip(frames, records):
        assert within_bound(decoder.decode(record).z_mm, grid.z_mm, 1.0)
    # Lose record 1: the delta frames after it are refused until the next key frame.
    decoder = TemporalDecoder()
    decoder.decode(records[0])
    for index in (2,):
        if kinds[index] == "delta":
            with pytest.raises(RecordError, match="waiting for the next key frame"):
                decoder.decode(records[index])
    assert within_bound(decoder.decode(records[3]).z_mm, frames[3].z_mm, 1.0)
    for grid, record in zip(frames[4:], records[4:]):
        assert within_bound(decoder.decode(record).z_mm, grid.z_mm, 1.0)


@pytest.mark.parametrize("levels", [[700], [500, 503, 509, 530, 531, 900], list(range(100, 5000, 7))])
def test_reference_indices_by_table_equal_the_nearest_level(levels):
    """A delta frame in 1 mm units maps an integer reference to the current levels
    through a table; it must pick exactly the level :func:`nearest_level` picks (ties to
    the lower one), inside the level range, below and above it."""
    from surfpatch.codec.compact.bound import reference_index
    from surfpatch.codec.compact.levels import nearest_level
    levels = np.array(levels, np.int64)
    rng = np.random.default_rng(3)
    reference = rng.integers(levels[0] - 50, levels[-1] + 50, (40, 30)).astype(float)
    reference[rng.random(reference.shape) < 0.1] = np.nan
    index, valid = reference_index(reference, levels, 1.0, reference.shape, "test", integral=True)
    assert np.array_equal(valid, ~np.isnan(reference))
    assert np.array_equal(index[valid], nearest_level(levels, reference[valid]))


def test_temporal_coders_know_when_their_reference_is_integral():
    """Only a frame decoded in 1 mm units is an integer reference."""
    frames = moving_frames(3)
    for bound, integral in ((1.0, True), (0.5, False)):
        encoder, decoder = TemporalEncoder(bound, key_interval=5), TemporalDecoder()
        for grid in frames:
            decoder.decode(encoder.encode(Grid(grid.z_mm + (0.3 if not integral else 0.0), 1.5, 1.5)))
        assert encoder._reference[3] is integral and decoder._reference[2] is integral


def test_a_static_scene_costs_much_less_as_delta_frames():
    frames = [kinect_frame()] * 3
    encoder = TemporalEncoder(0.0, key_interval=10)
    sizes = [parse_compact_header(encoder.encode(grid).split("\n")[0]).payload_bytes for grid in frames]
    assert sizes[1] < sizes[0] / 50 and sizes[2] == sizes[1]


def test_a_moving_scene_is_coded_once_per_frame_and_delta_frames_return_when_it_stops(monkeypatch):
    """Noise frames (every delta try loses) are coded once each but for tries at
    growing intervals; once the scene holds still, delta frames come back within a
    key interval, and the whole stream decodes within its bound."""
    from surfpatch.codec.compact import streams
    rng = np.random.default_rng(4)
    moving = [Grid(rng.integers(500, 4000, (24, 32)).astype(float)) for _ in range(40)]
    still = [moving[-1]] * 12
    calls = []
    real = streams.encode_bound
    monkeypatch.setattr(streams, "encode_bound", lambda *args, **kw: calls.append(1) or real(*args, **kw))
    # Lossless: at 1 mm the noise frames' sizes wander by 2 %, so a delta try wins now
    # and then (against a smaller key frame) and resets the wait, as it should.
    encoder, decoder = TemporalEncoder(0.0, key_interval=8), TemporalDecoder()
    kinds = []
    for k, grid in enumerate(moving + still):
        record = encoder.encode(grid)
        kinds.append(parse_compact_header(record.split("\n")[0]).frame)
        assert np.array_equal(decoder.decode(record).z_mm, grid.z_mm)
        if k == len(moving) - 1:
            codings_while_moving = len(calls)
    # one coding per frame, plus a key frame beside each lost delta try: after 1, 2,
    # 4 and then every 8 key frames, about 7 tries in 40 frames (without the wait: 39)
    assert len(moving) <= codings_while_moving <= len(moving) + 8
    assert "delta" in kinds[len(moving):len(moving) + 9] and kinds[-1] == "delta"


def test_a_delta_frame_alone_is_refused():
    encoder = TemporalEncoder(0.0, key_interval=10)
    frames = moving_frames(2)
    encoder.encode(frames[0])
    with pytest.raises(RecordError, match="needs its reference"):
        decode_compact(encoder.encode(frames[1]))


# ------------------------------------------------------------------ transform mode

@pytest.mark.parametrize("transform", ["dft", "dct", "dwt"])
@pytest.mark.parametrize("q", [100, 50, 10])
def test_transform_mode_decodes_to_exactly_the_paper_profile_grid(transform, q):
    grid = Grid(golden_grid())
    paper = PaperCodec(transform, q)
    expected = paper.decode(paper.encode(grid)).z_mm
    text = encode_compact(grid, transform=transform, q=q)
    assert text.startswith(f"{FORMAT} mode={transform} ")
    np.testing.assert_array_equal(decode_compact(text).z_mm, expected)


def test_transform_mode_is_a_fraction_of_the_paper_record():
    grid = kinect_frame()
    paper = PaperCodec("dct", 50).encode(grid)
    compact = encode_compact(grid, transform="dct", q=50)
    assert len(compact) < len(paper) / 2


def test_the_codec_object_travels_as_config():
    codec = CompactCodec(1.0, 0.0025, effort="max")
    assert codec.get_config() == {"id": "surfpatch.compact.v3", "max_error_mm": 1.0, "relative_error": 0.0025,
                                  "effort": "max"}
    again = get_codec(codec.get_config())
    grid = Grid(golden_grid())
    assert again.encode(grid) == codec.encode(grid) and "effort=max" in codec.encode(grid)
    with pytest.raises(ValueError, match="relative error"):
        CompactCodec(1.0, 1.5)
    with pytest.raises(ValueError, match="effort must be one of fast, max, got 'warp'"):
        CompactCodec(1.0, effort="warp")
    with pytest.raises(ValueError, match="effort is a bound-mode setting"):
        CompactCodec(transform="dct", effort="max")


def test_the_version_2_codec_still_writes_what_0_4_wrote_and_reads_everything():
    """Sidecars and zarr arrays written by 0.2 - 0.4 name surfpatch.compact.v2: that id
    keeps writing format 2 (its golden records below) and reads format 3 too."""
    v2 = get_codec({"id": "surfpatch.compact.v2", "max_error_mm": 2.0, "relative_error": 0.0})
    assert v2.get_config() == {"id": "surfpatch.compact.v2", "max_error_mm": 2.0, "relative_error": 0.0}
    assert v2.encode(golden_frame()) == (GOLDEN / "compact_kinect_e2_centred.txt").read_text()
    v3_record = CompactCodec(2.0, effort="max").encode(golden_frame())
    assert np.array_equal(v2.decode(v3_record).z_mm, decode_compact(v2.encode(golden_frame())).z_mm, equal_nan=True)
    with pytest.raises(ValueError, match="format 2 has only effort fast"):
        get_codec({"id": "surfpatch.compact.v2", "effort": "max"})


# ------------------------------------------------------------------ error statistics
# The bound alone let every sample of a sparse frame come back +1 mm (levels at the
# edge of their range).  These check the mean and the RMSE against what an ideal
# quantiser reaches: a centred uniform quantiser of 2e + 1 integer steps has mean 0
# and RMSE sqrt(((2e + 1)**2 - 1) / 12) on densely spread integers.

def ideal_rmse(bound_mm):
    return np.sqrt(((2 * np.floor(bound_mm) + 1) ** 2 - 1) / 12)


def error_statistics(grid, max_error, relative=0.0):
    decoded = decode_compact(encode_compact(grid, max_error, relative)).z_mm
    assert within_bound(decoded, grid.z_mm, max_error, relative)
    error = decoded[grid.valid] - grid.z_mm[grid.valid]
    return error.mean(), np.sqrt(np.mean(error ** 2))


REAL_FRAMES = [EXAMPLES / "kinect_capture0001_depth_mm.png", EXAMPLES / "azure_kinect_room0_depth_mm.png",
               "kinect_pcl/frame_20121214T142255.814212_depth.tiff", "kinect_pcl/person_depth_mm.png",
               "kinect_pcl/capture0003_depth_mm.png", "azure_kinect_zdepth/TestVector1_Ceiling0.png"]


def real_frame(name):
    from support import shared
    return load_grid(name if isinstance(name, type(EXAMPLES)) else shared(name))


@pytest.mark.parametrize("max_error", [1.0, 2.0, 3.0])
@pytest.mark.parametrize("name", REAL_FRAMES, ids=lambda name: str(name).split("/")[-1])
def test_lossy_errors_are_centred_and_no_worse_than_a_uniform_quantiser(name, max_error):
    mean, rmse = error_statistics(real_frame(name), max_error)
    assert abs(mean) <= 0.05 * max_error
    assert rmse <= ideal_rmse(max_error)


def test_a_sparse_frame_at_1_mm_comes_back_exact_not_shifted(kinect_frame):
    """The bundled Kinect frame's values lie 3 mm or more apart: no level can cover
    two of them at 1 mm, so every sample comes back as it was (it came back +1 mm)."""
    decoded = decode_compact(encode_compact(kinect_frame, 1.0)).z_mm
    assert np.array_equal(decoded, kinect_frame.z_mm, equal_nan=True)


@pytest.mark.parametrize("name", REAL_FRAMES[1:3], ids=lambda name: str(name).split("/")[-1])
def test_relative_bound_errors_are_centred(name):
    grid = real_frame(name)
    mean, rmse = error_statistics(grid, 1.0, 0.0025)
    bound = np.maximum(1.0, 0.0025 * grid.z_mm[grid.valid])
    assert abs(mean) <= 0.05 * bound.mean()
    assert rmse <= np.sqrt(np.mean(ideal_rmse(bound) ** 2))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 24), st.integers(1, 24)),
                  elements=st.one_of(st.integers(400, 1200).map(float), st.just(np.nan))),
       st.integers(1, 6))
def test_any_integer_grid_is_no_worse_than_a_uniform_quantiser(z, max_error):
    grid = Grid(z)
    if not grid.valid.any():
        return
    _, rmse = error_statistics(grid, float(max_error))
    assert rmse <= ideal_rmse(max_error) + 1e-9


def test_float_frames_errors_are_centred(azure_frame):
    """A float grid (fractional mm) is counted in max_error / 8 units: its errors too
    centre on zero, within the continuous uniform quantiser's RMSE, E / sqrt(3)."""
    rng = np.random.default_rng(1)
    grid = Grid(azure_frame.z_mm + rng.uniform(-0.5, 0.5, azure_frame.shape))
    for max_error in (0.5, 2.0):
        mean, rmse = error_statistics(grid, max_error)
        assert abs(mean) <= 0.05 * max_error
        assert rmse <= max_error / np.sqrt(3)


# ------------------------------------------------------------------ golden records

def golden_frame():
    """A 48 x 64 crop of the bundled Kinect frame (BSD-3, examples/LICENSE.pcl_data)."""
    return Grid(kinect_frame().z_mm[200:248, 300:364])


# Records both directions byte for byte: format 3 as today's encoder writes it, at
# both efforts, and format 2 as 0.2.1 - 0.4 wrote it (which version=2 still writes).
# The lossy format 2 ones are "centred" since 0.2.1 placed each level at the weighted
# mean of the values it covers; the format (and so the decoder) did not change.
GOLDEN_CASES = {
    "compact3_relief_e0.05.txt": lambda: encode_compact(Grid(golden_grid()), 0.05),
    "compact3_kinect_e0.txt": lambda: encode_compact(golden_frame(), 0.0),
    "compact3_kinect_e0_max.txt": lambda: encode_compact(golden_frame(), 0.0, effort="max"),
    "compact3_kinect_e2_max.txt": lambda: encode_compact(golden_frame(), 2.0, effort="max"),
    "compact3_kinect_e1_r0.0025.txt": lambda: encode_compact(golden_frame(), 1.0, 0.0025),
    "compact3_relief_dct_q50.txt": lambda: encode_compact(Grid(golden_grid()), transform="dct", q=50),
    "compact_relief_e0.05_centred.txt": lambda: encode_compact(Grid(golden_grid()), 0.05, version=2),
    "compact_kinect_e0.txt": lambda: encode_compact(golden_frame(), 0.0, version=2),
    "compact_kinect_e2_centred.txt": lambda: encode_compact(golden_frame(), 2.0, version=2),
    "compact_kinect_e1_r0.0025_centred.txt": lambda: encode_compact(golden_frame(), 1.0, 0.0025, version=2),
    "compact_relief_dct_q50.txt": lambda: encode_compact(Grid(golden_grid()), transform="dct", q=50, version=2),
}
# Lossy records written by surfpatch 0.2.0 (levels at the edge of their range): an
# archive of them must still decode to exactly the grids it decoded to then.
ARCHIVED = ["compact_relief_e0.05.txt", "compact_kinect_e2.txt", "compact_kinect_e1_r0.0025.txt"]


def moved_golden_frames():
    """A key frame and the next one, moved: the crop with a patch 3 mm nearer."""
    z = golden_frame().z_mm
    moved = z.copy()
    moved[10:20, 10:30] -= 3.0
    return Grid(z), Grid(moved)


def golden_stream(effort, version=3):
    encoder = TemporalEncoder(1.0, key_interval=4, effort=effort, version=version)
    return "".join(encoder.encode(grid) for grid in moved_golden_frames())


#: Two-record streams (a key frame, then a delta frame against it), and the delta
#: frame's grid: the temporal contexts, and at effort max the learned ones on top.
GOLDEN_STREAMS = {"compact3_kinect_delta_max.txt": lambda: golden_stream("max"),
                  "compact3_kinect_delta.txt": lambda: golden_stream("fast"),
                  "compact_kinect_delta.txt": lambda: golden_stream("fast", 2)}


@pytest.mark.parametrize("name", sorted(GOLDEN_STREAMS))
def test_golden_delta_streams_are_byte_exact_both_ways(name):
    expected_text = (GOLDEN / name).read_text()
    assert GOLDEN_STREAMS[name]() == expected_text
    lines = expected_text.splitlines(keepends=True)
    assert "frame=delta" in lines[2]
    decoder = TemporalDecoder()
    decoder.decode("".join(lines[:2]))
    decoded = decoder.decode("".join(lines[2:])).z_mm
    assert decoded.tobytes() == np.load(GOLDEN / name.replace(".txt", ".npy")).tobytes()


@pytest.mark.parametrize("name", sorted(GOLDEN_CASES))
def test_golden_compact_records_are_byte_exact_both_ways(name):
    expected_text = (GOLDEN / name).read_text()
    assert GOLDEN_CASES[name]() == expected_text
    expected_grid = np.load(GOLDEN / name.replace(".txt", ".npy"))
    decoded = decode_compact(expected_text).z_mm
    assert decoded.tobytes() == expected_grid.tobytes()


@pytest.mark.parametrize("name", ARCHIVED)
def test_archived_compact_records_decode_byte_exact(name):
    decoded = decode_compact((GOLDEN / name).read_text()).z_mm
    assert decoded.tobytes() == np.load(GOLDEN / name.replace(".txt", ".npy")).tobytes()


def test_warm_up_compiles_every_kernel_a_depth_cameras_stream_uses():
    """READY comes after warm_up: a kernel it leaves out is compiled on the first real
    frame instead (several seconds on a cold cache: the red team's 418 drops)."""
    import subprocess
    import sys
    # A fresh interpreter: nothing else ran.
    code = ("from surfpatch.codec import warm_up\nfrom surfpatch.codec.compact.kernels import quantiser, tree, walk\n"
            "warm_up()\nprint(sorted(n for n in ('scan', 'scan_depth', 'count_values', 'mark_present', 'cover_levels', "
            "'reference_index', 'reconstruct') if not getattr(quantiser, n).signatures)"
            " + [n for n in ('encode_walk', 'decode_walk') if not getattr(walk, n).signatures]"
            " + [n for n in ('occupied_cells', 'grow_tree') if not getattr(tree, n).signatures])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", f"compiled only on the first real frame: {out.strip()}"
