"""The exceptions the codec raises for bad input: :mod:`surfpatch.base`'s, here
too so that ``surfpatch.codec`` is complete on its own."""

from surfpatch.base import InputError, RecordError, SurfpatchError

__all__ = ["SurfpatchError", "InputError", "RecordError"]
