"""The fuzz corpus (tests/fuzz/corpus), replayed as ordinary tests: every input the
coverage-guided fuzzer kept, and every crash it once found (crash-*), must meet only
the project's own errors.  The fuzzer itself runs on demand: tests/fuzz/targets.py."""

from pathlib import Path

import pytest

from fuzz.targets import TARGETS

CORPUS = Path(__file__).parent / "fuzz" / "corpus"


@pytest.mark.parametrize("target", sorted(TARGETS))
def test_the_corpus_meets_only_clean_errors(target):
    inputs = sorted((CORPUS / target).iterdir())
    assert len(inputs) >= 20, "the corpus went missing"
    for path in inputs:
        TARGETS[target](path.read_bytes())          # raises on anything but a clean error


def test_the_crashes_found_are_in_the_corpus():
    assert len(list((CORPUS / "record").glob("crash-*"))) >= 3
    # Small recordings (12 x 16 Kinect crops) that rosbags' and sqlite's errors took out
    # of 0.6's reader mid-recording: 60 of 2,400 mutants (a torn MCAP chunk, a bad size).
    assert len(list((CORPUS / "recording").glob("crash-*"))) >= 30
