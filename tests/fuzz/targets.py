"""Fuzz targets for the record parsers and the wire readers, and the harness that runs
them under atheris (coverage-guided) on demand.

    pip install atheris            # or: pip install -e ".[fuzz]"
    python tests/fuzz/targets.py record tests/fuzz/corpus/record -max_total_time=300
    python tests/fuzz/targets.py wire tests/fuzz/corpus/wire -max_total_time=300
    python tests/fuzz/targets.py recording tests/fuzz/corpus/recording -max_total_time=300

Each target takes bytes and may raise only the project's own errors for bad input
(RecordError / InputError for records, WireError for messages, BagError for
recordings): anything else is a
crash, which atheris reports with the input that caused it.  New corpus entries
that atheris writes into the folder are replayed by ``tests/test_fuzz_corpus.py``
as ordinary tests, so a crash once found stays fixed.
"""

import sys

from surfpatch.codec import SurfpatchError
from surfpatch.codec.compact import decode_compact
from surfpatch.codec.records import loads
from surfpatch.daemon.lifecycle import TooManyParts
from surfpatch.daemon.wire import WireError, unpack, unpack_delivery, unpack_parts

#: The limit the fuzzer decodes within: a forged header may not make it allocate more.
MAX_SAMPLES = 1 << 16


def record_target(data):
    """A record: compact when it says so, else the paper's text for each transform."""
    text = data.decode("latin-1")
    try:
        if text.startswith("surfpatch-compact/"):
            decode_compact(text, source="fuzz", max_samples=MAX_SAMPLES)
        else:
            for transform in ("dct", "dft", "dwt"):
                try:
                    loads(text, transform, source="fuzz", max_samples=MAX_SAMPLES)
                except SurfpatchError:
                    pass
    except SurfpatchError:
        pass


def _split(data):
    """Frames of a fuzz input: each frame is a length byte, then that many bytes
    (the last frame takes the rest)."""
    frames, offset = [], 0
    while offset < len(data) and len(frames) < 8:
        size = data[offset]
        frames.append(data[offset + 1:offset + 1 + size] if len(frames) < 7 else data[offset + 1:])
        offset += 1 + size
    return frames


def wire_target(data):
    """A message, a delivery envelope and a spooled body, from the same bytes."""
    frames = _split(data)
    for reader in (unpack, unpack_delivery):
        try:
            reader(frames)
        except (WireError, TooManyParts):
            pass
    try:
        unpack_parts(data)
    except WireError:
        pass


def recording_target(data):
    """A recording: the first byte picks a ROS 1 bag (even) or an MCAP file (odd), the
    rest is the file.  Every frame it yields is read; only BagError may come out."""
    import tempfile
    from pathlib import Path

    from surfpatch.bags import BagError, DepthRecording
    if not data:
        return
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / ("depth.mcap" if data[0] % 2 else "depth.bag")
        path.write_bytes(data[1:])
        try:
            with DepthRecording(path) as recording:
                for _ in recording.frames():
                    pass
        except BagError:
            pass


TARGETS = {"record": record_target, "wire": wire_target, "recording": recording_target}


def main():
    import atheris
    if len(sys.argv) < 2 or sys.argv[1] not in TARGETS:
        sys.exit(f"usage: {sys.argv[0]} {{{','.join(TARGETS)}}} CORPUS_DIR [libFuzzer options]")
    target = TARGETS[sys.argv[1]]
    atheris.instrument_all()
    atheris.Setup([sys.argv[0]] + sys.argv[2:], target)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
