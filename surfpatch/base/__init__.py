"""The floor every layer stands on: the exceptions bad input raises (:mod:`.errors`) and
lazily loaded package names (:mod:`.lazy`).  It imports nothing of surfpatch's, so the
codec, the simulators, the daemons and the application all import it and none of them
is below another because of it (``tests/test_layers.py``)."""

from .errors import InputError, RecordError, SurfpatchError, import_extra
from .lazy import lazy_exports, load_entry_points

__all__ = ["SurfpatchError", "InputError", "RecordError", "import_extra", "lazy_exports", "load_entry_points"]
