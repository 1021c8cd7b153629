"""Exceptions for bad input, shared by every wing (codec, daemons, simulator, CLI).

Every message is one line that names the input and what is wrong with it, so the
command line can print it as it is and exit with status 2, and a daemon can count
and log it and go on.  This module imports nothing, so ``surfpatch --help`` and the
daemons' settings can use it without loading the numerics.
"""

from types import ModuleType

__all__ = ["SurfpatchError", "InputError", "RecordError", "import_extra"]


class SurfpatchError(ValueError):
    """Base class: a problem with what the user gave us, not a bug."""


class InputError(SurfpatchError):
    """A file or array that cannot be turned into a grid."""


class RecordError(SurfpatchError):
    """A malformed record.  ``line`` is the 1-based line number, or None."""

    def __init__(self, message: str, line: "int | None" = None, source: str = "record") -> None:
        self.message, self.line, self.source = message, line, source
        where = f"{source}: line {line}: " if line is not None else f"{source}: "
        super().__init__(where + message)


def import_extra(module: str, extra: str, purpose: str, error: "type[Exception]" = InputError) -> "ModuleType":
    """``module``, imported; if it is not installed, one line naming the extra that
    brings it (``pip install 'surfpatch[EXTRA]'``).  The core install leaves open3d
    (``mesh``) and matplotlib (``report``) out."""
    import importlib
    try:
        return importlib.import_module(module)
    except ImportError as exc:       # not installed, or a system library it needs is missing (libusb)
        raise error(f"{purpose} needs {module.split('.')[0]}, which cannot be imported here ({exc}): "
                    f"pip install 'surfpatch[{extra}]'") from None
