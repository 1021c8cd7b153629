"""The compact profile in numcodecs and zarr: stacks of depth frames in chunked stores.

* :class:`SurfpatchCompact` (here), a numcodecs ``Codec`` (id ``surfpatch_compact``),
  found through the ``numcodecs.codecs`` entry point, so ``numcodecs.get_codec({"id":
  "surfpatch_compact", ...})`` and zarr v2's ``compressor=`` take it;
* :class:`~surfpatch.zarr3.CompactArrayCodec`, a zarr v3 array-to-bytes codec
  (``"surfpatch.compact"``), found through the ``zarr.codecs`` entry point, in place of
  ``BytesCodec``::

      zarr.create_array(store, shape=(n, 480, 640), chunks=(1, 480, 640), dtype="uint16",
                        fill_value=0, serializer=CompactArrayCodec(max_error=1.0))

A chunk is one frame: (H, W) or (1, H, W); any other chunk shape is refused when the
chunk is written, with the shape to use.  ``uint16`` chunks count mm with 0 invalid
(zarr's fill value 0 is then "nothing seen"), float chunks mm with NaN invalid.  Each
chunk decodes within the bound, the invalid set exactly (:mod:`surfpatch.arrays`).
"""

import numpy as np
from numcodecs.abc import Codec

from .arrays import compact_decode, compact_encode, store_settings

__all__ = ["SurfpatchCompact"]


class SurfpatchCompact(Codec):
    """numcodecs codec: a chunk (one depth frame) to its compact record's bytes.

    Its settings are the compact codec's (``max_error`` in mm, ``relative_error``,
    ``effort``: :data:`~surfpatch.arrays.STORE_SETTINGS`, declared once in
    :mod:`surfpatch.codec.params`) and the chunks' ``dtype``; its config is those."""

    codec_id = "surfpatch_compact"

    def __init__(self, *, dtype="<u2", **settings):
        vars(self).update(store_settings(self.codec_id, **settings))
        self.dtype = np.dtype(dtype).str
        if np.dtype(self.dtype) != np.uint16 and np.dtype(self.dtype).kind != "f":
            raise ValueError(f"surfpatch_compact stores uint16 or float depth, not {self.dtype}")

    def encode(self, buf):
        return compact_encode(np.asarray(buf), self.max_error, self.relative_error, effort=self.effort)

    def decode(self, buf, out=None):
        return compact_decode(buf, out=out, dtype=self.dtype)
