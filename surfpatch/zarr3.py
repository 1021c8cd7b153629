"""The compact profile as a zarr v3 array-to-bytes codec (see :mod:`surfpatch.storage`)."""

from dataclasses import dataclass

import numpy as np
from zarr.abc.codec import ArrayBytesCodec

from .arrays import STORE_SETTINGS, compact_decode, compact_encode, store_settings

__all__ = ["CompactArrayCodec"]


@dataclass(frozen=True)
class CompactArrayCodec(ArrayBytesCodec):
    """zarr v3 array-to-bytes codec: each chunk, one depth frame, as a compact record.

    Its settings, keyword-only, are the compact codec's (:data:`~surfpatch.arrays.STORE_SETTINGS`,
    declared once in :mod:`surfpatch.codec.params`); the fields below are the same
    names, for the dataclass's equality and hash (``tests/test_storage.py`` holds them to it)."""

    is_fixed_size = False
    max_error: float
    relative_error: float
    effort: str

    def __init__(self, **settings):
        for key, value in store_settings("surfpatch.compact", **settings).items():
            object.__setattr__(self, key, value)

    @classmethod
    def from_dict(cls, data):
        from zarr.core.common import parse_named_configuration
        _, configuration = parse_named_configuration(data, "surfpatch.compact", require_configuration=False)
        return cls(**(configuration or {}))

    def to_dict(self):
        return {"name": "surfpatch.compact",
                "configuration": {key: getattr(self, key) for key in STORE_SETTINGS}}

    async def _decode_single(self, chunk_bytes, chunk_spec):
        frame = np.empty(chunk_spec.shape, chunk_spec.dtype.to_native_dtype())
        compact_decode(chunk_bytes.to_bytes(), out=frame)
        return chunk_spec.prototype.nd_buffer.from_ndarray_like(frame)

    async def _encode_single(self, chunk_array, chunk_spec):
        data = compact_encode(chunk_array.as_numpy_array(), self.max_error, self.relative_error, effort=self.effort)
        return chunk_spec.prototype.buffer.from_bytes(data)

    def compute_encoded_size(self, input_byte_length, chunk_spec):
        raise NotImplementedError("a compact record's size depends on the frame")
