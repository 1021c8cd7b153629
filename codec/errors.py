"""The exceptions the codec raises for bad input: :mod:`surfpatch.errors`'s, here
too so that ``surfpatch.codec`` is complete on its own."""

from surfpatch.errors import InputError, RecordError, SurfpatchError

__all__ = ["SurfpatchError", "InputError", "RecordError"]
