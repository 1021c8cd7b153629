"""Names of a package loaded on first use (PEP 562), so that importing the package,
and its small modules of names and errors, costs nothing until a function is used."""

import importlib
import sys
from collections.abc import Callable
from typing import Any

__all__ = ["lazy_exports", "load_entry_points"]

_loaded_groups: "set[str]" = set()


def load_entry_points(group: str, failed: "Callable[[Any, Exception], object] | None" = None) -> None:
    """Import every module named under the entry point ``group``, once a process (each
    registers what it holds as it is imported).  ``failed(entry, exc)`` hears of one
    that does not import, and the rest still load; without it the error is raised."""
    if group in _loaded_groups:
        return
    _loaded_groups.add(group)
    from importlib.metadata import entry_points
    for entry in entry_points(group=group):
        try:
            entry.load()
        except Exception as exc:
            if failed is None:
                raise
            failed(entry, exc)


def lazy_exports(package: str, exports: "dict[str, str]") -> "tuple[Callable[[str], Any], Callable[[], list[str]]]":
    """(``__getattr__``, ``__dir__``) for ``package`` whose public names are the keys of
    ``exports`` (name -> the relative module that defines it), plus what it already has.
    Call it from the package's ``__init__``, which is in ``sys.modules`` by then."""
    namespace = vars(sys.modules[package])

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, package), name)
        namespace[name] = value          # the next look-up is a plain attribute
        return value

    def __dir__() -> "list[str]":
        return sorted(set(namespace.get("__all__", ())) | set(exports))

    return __getattr__, __dir__
