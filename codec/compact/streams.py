"""Streams of compact frames: delta frames against the previous frame of a sensor."""

import zlib

from ..errors import RecordError
from ..grid import Grid
from ..hints import FloatArray
from ..records import MAX_SAMPLES
from .bound import check_bound, check_effort, encode_bound
from .frames import decode_parts
from .header import VERSION, split_record

__all__ = ["TemporalEncoder", "TemporalDecoder"]


class TemporalEncoder:
    """Bound-mode frames of one sensor, each coded against the previous one.

    A key frame starts every ``key_interval`` frames, after :meth:`reset` (call it on
    a sequence gap) and whenever the shape or pitch changes.  A delta frame larger
    than the group's key frame (the scene moved) is coded as a key frame too, and the
    smaller of the two is sent.  After a delta frame loses that way, the next 1, then
    2, 4, ... frames (at most ``key_interval``) are key frames without a delta try, so
    a scene that keeps moving costs one coding per frame instead of two; a delta frame
    that wins resets the wait to 1.  ``effort`` and ``version`` are those of
    :func:`.encode_compact`, for every frame of the stream.
    """

    def __init__(self, max_error_mm: float = 0.0, relative_error: float = 0.0, key_interval: int = 30,
                 effort: str = "fast", version: int = VERSION) -> None:
        self.max_error_mm, self.relative_error = check_bound(max_error_mm, relative_error)
        self.effort, self.version = check_effort(effort, version)
        if int(key_interval) < 1:
            raise ValueError(f"key interval must be at least 1 frame, got {key_interval}")
        self.key_interval = int(key_interval)
        self.reset()

    def reset(self) -> None:
        self._reference: "tuple[FloatArray, int, tuple[float, float], bool] | None" = None
        self._last_seq: "int | None" = None
        self._since_key = 0
        self._key_bytes = 0
        self._skip = 0              # key frames still to send before the next delta try
        self._wait = 1              # key frames to send after the next lost delta try

    stateful = True

    def encode(self, grid: Grid, seq: "int | None" = None) -> str:
        """Record text of the next frame.  ``seq`` (the frame's sequence number, when
        known): a gap since the last one starts a key frame, as the receiver's
        reference may differ."""
        if seq is not None:
            if self._last_seq is not None and seq != self._last_seq + 1:
                self.reset()
            self._last_seq = seq
        ref = self._reference
        usable = (ref is not None and self._since_key < self.key_interval
                  and ref[0].shape == grid.shape and ref[2] == (grid.k1_mm, grid.k2_mm))
        if usable and self._skip:
            self._skip -= 1
            usable = False
        text = None
        if usable:
            text, z, crc, unit = self._encode(grid, ref)
            if len(text) > self._key_bytes:
                # Bigger than the last key frame (the scene moved): see if a key frame is smaller.
                key = self._encode(grid)
                if len(key[0]) <= len(text):
                    text, z, crc, unit = key
                    usable = False
                    self._skip, self._wait = self._wait, min(2 * self._wait, self.key_interval)
            if usable:
                self._wait = 1
        if text is None:
            text, z, crc, unit = self._encode(grid)
        if usable:
            self._since_key += 1
        else:
            self._since_key, self._key_bytes = 1, len(text)
        assert z is not None                      # every frame of a stream is reconstructed
        self._reference = (z, crc, (grid.k1_mm, grid.k2_mm), unit == 1.0)   # 1 mm units: integer values
        return text


    def _encode(self, grid: Grid, reference: "tuple[FloatArray, int, tuple[float, float], bool] | None" = None
                ) -> "tuple[str, FloatArray | None, int, float]":
        """(text, reconstructed z, payload CRC, unit) of a key frame, or of a delta
        frame against ``reference`` (the kept reference tuple)."""
        if reference is None:
            return encode_bound(grid, self.max_error_mm, self.relative_error, reconstruct=True, effort=self.effort,
                                 version=self.version)
        return encode_bound(grid, self.max_error_mm, self.relative_error, reference[0], reference[1], True,
                             reference[3], self.effort, self.version)


class TemporalDecoder:
    """Decodes one sensor's stream of compact records, keeping the reference frame.

    A delta frame whose reference is not the last frame decoded (a record was lost)
    raises RecordError; decoding resumes at the next key frame.
    """

    def __init__(self, max_samples: int = MAX_SAMPLES) -> None:
        self.max_samples = max_samples
        self.reset()

    def reset(self) -> None:
        self._reference: "tuple[FloatArray, int, bool] | None" = None

    def decode(self, text: str, source: str = "record") -> Grid:
        try:
            header, payload = split_record(text, source, self.max_samples)
            reference, integral = None, False
            if header.mode == "bound" and header.frame == "delta":
                if self._reference is None or self._reference[1] != header.ref:
                    raise RecordError(f"delta frame against reference {header.ref:08x}, which was not the last "
                                      "frame decoded (a record was lost): waiting for the next key frame",
                                      1, source)
                reference, integral = self._reference[0], self._reference[2]
            grid = decode_parts(header, payload, reference, source, integral)
        except RecordError:
            self._reference = None
            raise
        # A bound-mode frame in 1 mm units decodes to integers, which lets the next
        # delta frame map its reference by table (see reference_index).
        self._reference = (grid.z_mm, zlib.crc32(payload), header.mode == "bound" and header.unit_mm == 1.0)
        return grid
