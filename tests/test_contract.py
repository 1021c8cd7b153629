"""The seams (issue 29): a new codec is one `Codec` subclass and one `register_codec`,
and then every reader reaches it through the registry (record files, `surfpatch
decode`, the receiver, `get_codec`); a new source of frames is one class and one
`register_source`, and then `encode` and `bench` read it.  Toy ones prove it, each in a
process of its own so the registries of the rest of the suite are untouched."""

import subprocess
import sys

import pytest

from support import REPO
from surfpatch.codec import CompactCodec, PaperCodec, RecordError, declared_shape, record_codec, register_codec

TOY = r'''
import json, sys
import numpy as np
from pathlib import Path
from surfpatch.codec import Codec, Grid, RecordError, get_codec, load_record, register_codec, save_record


@register_codec
class ToyCodec(Codec):
    """Integer mm, a line per row: "TOY rows cols" then the values, 0 for invalid."""
    codec_id = "test.toy.v1"
    kind = "toy"
    header_help = "a toy header (TOY rows cols)"

    def __init__(self, offset_mm=0):
        self.offset_mm = int(offset_mm)

    def encode(self, grid):
        z = np.where(grid.valid, np.rint(grid.z_mm) + self.offset_mm, 0).astype(int)
        return f"TOY {z.shape[0]} {z.shape[1]} {self.offset_mm}\n" + "".join(
            " ".join(map(str, row)) + "\n" for row in z)

    def decode(self, text, source="record", *, max_samples=None):
        lines = text.splitlines()
        rows, cols = self.declared_shape(lines[0], source)
        z = np.array([[float(v) for v in line.split()] for line in lines[1:]]).reshape(rows, cols)
        return Grid(np.where(z > 0, z - int(lines[0].split()[3]), np.nan))

    def get_config(self):
        return {"id": self.codec_id, "offset_mm": self.offset_mm}

    @classmethod
    def claims(cls, first_line):
        return first_line.startswith("TOY ")

    @classmethod
    def declared_shape(cls, first_line, source="record"):
        words = first_line.split()
        return int(words[1]), int(words[2])


work = Path(sys.argv[1])
frame = np.array([[500.0, 501.0, np.nan], [502.0, 503.0, 504.0]])
codec = get_codec({"id": "test.toy.v1", "offset_mm": 7})              # a config rebuilds it
record = codec.encode(Grid(frame))
save_record(work / "frame.toy", record, codec, source="frame.npy")
grid = load_record(work / "frame.toy")                               # a record file, by its first line
assert np.array_equal(np.isnan(grid.z_mm), np.isnan(frame)) and np.nanmax(np.abs(grid.z_mm - frame)) == 0

from surfpatch.cli import main
assert main(["decode", str(work / "frame.toy"), "-o", str(work / "frame.npy")]) == 0      # the command line
assert np.array_equal(np.load(work / "frame.npy"), frame, equal_nan=True)

from surfpatch.daemon.reconstruct import reconstruct
from surfpatch.daemon.wire import pack_record
parts = pack_record(record, sensor="cam0", seq=0, capture_ns=1, shape=[2, 3], codec=codec.get_config())
_, received = reconstruct(parts)                                     # the receiver, through the header's codec
assert np.array_equal(received.z_mm, frame, equal_nan=True)
_, dense = reconstruct(parts, densify_m=1)                           # and densified, like any grid
assert dense.shape == (3, 3)
print("toy ok")
'''


def test_a_new_codec_is_one_class_and_one_registration(tmp_path):
    result = subprocess.run([sys.executable, "-c", TOY, str(tmp_path)], capture_output=True, text=True, cwd=REPO,
                            timeout=300)
    assert result.returncode == 0 and result.stdout.strip() == "toy ok", result.stderr[-3000:]


TOY_SOURCE = r'''
import sys
from pathlib import Path
import numpy as np
from surfpatch.codec import Grid, load_record
from surfpatch.sources import register_source


@register_source
class ToySource:
    """"toy:N": N frames of a tilted plane, as an SDK camera would give them."""
    kind, has_stamps, takes_camera, skipped, damage = "toy camera", True, False, {}, None

    @classmethod
    def claims(cls, path):
        return str(path).startswith("toy:")

    def __init__(self, path, options):
        self.count, self.stem, self.what = int(str(path)[4:]), "toy", "toy frames"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def describe(self):
        return f"a toy camera, {self.count} frames"

    def frames(self):
        from surfpatch.sources import SourceFrame
        for index in range(self.count):
            z = 600.0 + index + np.add.outer(np.arange(24.0), np.arange(32.0))
            yield SourceFrame(f"toy#{index}", index, lambda z=z: Grid(z), lambda z=z: (z.astype(np.uint16), {}),
                              capture_ns=index)


from surfpatch.cli import main
out = Path(sys.argv[1])
assert main(["encode", "toy:3", "-o", str(out / "records"), "--profile", "compact"]) == 0
names = sorted(p.name for p in (out / "records").glob("*.spc"))
assert names == ["toy_000000.spc", "toy_000001.spc", "toy_000002.spc"], names
assert np.array_equal(load_record(out / "records" / "toy_000002.spc").z_mm,
                      602.0 + np.add.outer(np.arange(24.0), np.arange(32.0)))
assert main(["bench", "toy:2", "--no-peers", "--no-temporal", "--max-error", "1", "--recording-frames", "2",
             "--json"]) == 0
assert main(["encode", "toy:2", "frame.png", "-o", str(out / "x")]) == 2      # one stream at a time
print("toy source ok")
'''


def test_a_new_source_is_one_class_and_one_registration(tmp_path):
    result = subprocess.run([sys.executable, "-c", TOY_SOURCE, str(tmp_path)], capture_output=True, text=True,
                            cwd=REPO, timeout=300)
    assert result.returncode == 0 and result.stdout.strip().endswith("toy source ok"), result.stderr[-3000:]


TOY_SINK = r'''
import sys
from pathlib import Path
import numpy as np
from surfpatch.codec import CompactCodec
from surfpatch.daemon import config as cfg
from surfpatch.daemon.checkpoint import Quarantine
from surfpatch.daemon.encoding import encode_frame
from surfpatch.daemon.receiver import Receiver
from surfpatch.daemon.sinks import Sink, register_sink
from surfpatch.daemon.wire import pack_frame


class Tally(Sink):
    """A toy output (a fusion or a live view would go here): it notes each frame and
    cannot store seq 1."""
    name, quarantines = "tally", True

    def __init__(self):
        self.seen, self.closed = [], False

    def write(self, frame):
        self.seen.append((frame.message.sensor, frame.message.seq, frame.grid.shape))
        return [("save_failed", "tally: seq 1 does not fit")] if frame.message.seq == 1 else []

    def close(self):
        self.closed = True


tally = Tally()


@register_sink
def toy(settings, context):
    return tally if settings["out"] else None


out = Path(sys.argv[1])
settings = cfg.resolve(cfg.RECEIVER_SETTINGS, {"connect": ["tcp://127.0.0.1:1"], "out": str(out)}, environ={})
receiver = Receiver(settings, emit=lambda event: None)
receiver.jsonl = open(out / "frames.jsonl", "a", buffering=1)
receiver.quarantine = Quarantine(out / "quarantine", 1 << 20)
receiver.open_outputs()
assert [sink.name for sink in receiver.sinks] == ["tally"]
for seq in range(3):
    depth = (600 + seq + np.add.outer(np.arange(24), np.arange(32))).astype(np.uint16)
    parts, _ = encode_frame(pack_frame(depth, sensor="cam0", seq=seq, capture_ns=1_700_000_000_000_000_000 + seq),
                            CompactCodec(1.0).get_config())
    receiver.handle(parts)
receiver.jsonl.close()
assert tally.seen == [("cam0", 0, (24, 32)), ("cam0", 1, (24, 32)), ("cam0", 2, (24, 32))], tally.seen
assert receiver.counts["records"] == 3 and receiver.counts["error:save_failed"] == 1
assert receiver.counts["quarantined"] == 1 and len(list((out / "quarantine").glob("*.json"))) == 1
value = receiver.registry.get_sample_value
assert value("surfpatch_receiver_sink_frames_total", {"sink": "tally"}) == 2
assert value("surfpatch_receiver_sink_failures_total", {"sink": "tally", "reason": "save_failed"}) == 1
assert value("surfpatch_receiver_sink_write_seconds_count", {"sink": "tally"}) == 3
for sink in receiver.sinks:
    sink.close()
assert tally.closed
print("toy sink ok")
'''


def test_a_new_sink_is_one_class_and_one_registration(tmp_path):
    """A sink registered from outside gets every reconstructed frame in order, its
    failure is counted and quarantines the record, and its metrics are there."""
    result = subprocess.run([sys.executable, "-c", TOY_SINK, str(tmp_path)], capture_output=True, text=True,
                            cwd=REPO, timeout=300)
    assert result.returncode == 0 and result.stdout.strip().endswith("toy sink ok"), result.stderr[-3000:]


def test_the_simulator_is_a_source_like_the_others():
    """``sim:SCENE`` through the one front door (what the demo streams): the frames the
    simulator renders, each once, with its ground truth as ``detail``, and a grid that
    is its wire frame's."""
    import numpy as np
    pytest.importorskip("open3d")
    from surfpatch.base import InputError
    from surfpatch.simulators import build_simulator
    from surfpatch.sources import SimulatorSource, SourceOptions, open_source
    settings = {"size": (64, 48), "seed": 3, "pose": "orbit"}
    with open_source(["sim:tabletop"], SourceOptions(simulator={"frames": 3, **settings})) as source:
        assert isinstance(source, SimulatorSource) and source.count == 3 and source.stem == "tabletop"
        assert source.describe() == "3 simulated frames of tabletop (pinhole 64x48)"
        frames = list(source.frames())
    assert [f.index for f in frames] == [0, 1, 2] and frames[2].name == "sim:tabletop#000002"
    again = build_simulator("tabletop", **settings)
    for frame in frames:
        depth, fields = frame.wire()
        np.testing.assert_array_equal(depth, again.render(frame.index).depth_uint16())      # seeded: the same frames
        assert depth.dtype == np.uint16 and fields["camera"].width == 64 and fields["pose"].shape == (4, 4)
        np.testing.assert_array_equal(frame.load().z_mm, np.where(depth > 0, depth, np.nan))
        assert frame.detail.ideal_mm.shape == (48, 64)
    assert not np.array_equal(frames[0].wire()[0], frames[2].wire()[0])                  # the orbit moves
    with pytest.raises(InputError, match="unknown sensor 'sonar'"):
        open_source(["sim:tabletop"], SourceOptions(simulator={"sensor": "sonar"}))


def test_the_registry_tells_each_record_by_its_first_line():
    compact = CompactCodec(1.0)
    from surfpatch.codec import Grid
    import numpy as np
    grid = Grid(np.full((4, 6), 700.0))
    assert record_codec(compact.encode(grid)) is CompactCodec
    assert record_codec(PaperCodec("dct", 50).encode(grid)) is PaperCodec
    assert declared_shape(compact.encode(grid)) == declared_shape(PaperCodec().encode(grid)) == (4, 6)
    with pytest.raises(RecordError, match=r"neither a paper header \(k1 k2 D1 D2 Q\) nor a compact header"):
        record_codec("hello\n")


def test_only_codec_classes_register():
    with pytest.raises(TypeError, match="a Codec subclass with a codec_id"):
        register_codec(type("Loose", (), {"codec_id": "x"}))
