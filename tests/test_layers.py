"""Layering: codec/ needs only numpy, scipy, pywt (open3d only in codec/mesh.py, loaded
when a mesh is used; numba only in the compiled kernels, loaded when a compact record
is coded or a grid densified); the project's daemon is surfpatch.daemon, never a bare `daemon`."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from support import REPO

NUMERIC_ONLY = {"zmq", "msgpack", "open3d", "numba"}
ALLOWED = {"mesh.py": {"open3d"}}


def _is_kernel(path):
    """The numba kernels live in ``kernels`` packages (codec/kernels, codec/compact/kernels)."""
    return path.parent.name == "kernels"


def _imports(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def test_codec_never_imports_the_wire_and_keeps_open3d_and_numba_in_their_modules():
    for path in sorted((REPO / "codec").rglob("*.py")):
        found = set(_imports(path)) & NUMERIC_ONLY
        allowed = {"numba"} if _is_kernel(path) else ALLOWED.get(path.name, set())
        assert found <= allowed, f"{path.name} imports {sorted(found - allowed)}"


def test_no_lazily_exported_name_is_also_a_module_name():
    """Importing a submodule sets the package's attribute of its name: a function
    exported lazily under the same name (``codec.densify`` was both) would then be the
    module for whoever imported it after, depending on import order."""
    import surfpatch.codec
    import surfpatch.simulators
    for package, folder in ((surfpatch.codec, REPO / "codec"), (surfpatch.simulators, REPO / "simulators")):
        modules = {p.stem for p in folder.glob("*.py")} | {p.name for p in folder.iterdir() if p.is_dir()}
        exported = set(dir(package))
        assert not exported & modules, f"{package.__name__} exports module names {sorted(exported & modules)}"


def _run(code, cwd):
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, check=True).stdout


def test_importing_the_codec_and_reading_a_frame_does_not_load_open3d(tmp_path):
    out = _run(f"import sys; import surfpatch.codec as c; "
               f"g = c.load_grid({str(REPO / 'examples' / 'kinect_capture0001_depth_mm.png')!r}); "
               "c.decode(c.encode(g, 'dct', 20), 'dct'); "
               "print(sorted(m for m in ('open3d', 'zmq', 'msgpack', 'numba') if m in sys.modules))", tmp_path)
    assert out.strip() == "[]"           # the paper profile needs numpy, scipy and pywt only


def test_project_modules_are_our_own_and_daemon_is_not_shadowed(tmp_path):
    out = _run("import importlib.util, sys, surfpatch.daemon, surfpatch.codec, surfpatch.simulators; "
               "print(surfpatch.daemon.__file__); print(surfpatch.codec.__file__); "
               "print(surfpatch.simulators.__file__); "
               "print(importlib.util.find_spec('codec') is None or 'surfpatch' not in str(importlib.util.find_spec('codec').origin)); "
               "spec = importlib.util.find_spec('daemon'); "
               "print(spec is None or not str(spec.origin).startswith(" + repr(str(REPO)) + "))",
               tmp_path)
    lines = out.split()
    assert Path(lines[0]) == REPO / "daemon" / "__init__.py"
    assert Path(lines[1]) == REPO / "codec" / "__init__.py"
    assert Path(lines[2]) == REPO / "simulators" / "__init__.py"
    assert lines[3] == "True" and lines[4] == "True"


# ------------------------------------------------------------------ the house: imports, sizes, complexity

#: Where each installed package lives in the repo (pyproject's package-dir).
PACKAGE_DIRS = {"surfpatch": REPO / "surfpatch", "surfpatch.codec": REPO / "codec",
                "surfpatch.daemon": REPO / "daemon", "surfpatch.simulators": REPO / "simulators"}
#: Numba kernels: sequential loops over every sample, long and branchy on purpose.
KERNELS = {path for path in (REPO / "codec").rglob("*.py") if _is_kernel(path)}
PRODUCT_AND_BENCHMARKS = [REPO / "codec", REPO / "daemon", REPO / "simulators", REPO / "surfpatch",
                          REPO / "benchmarks"]


def _modules():
    """module name -> path, for every module the project installs."""
    modules = {}
    for package, folder in PACKAGE_DIRS.items():
        for path in folder.rglob("*.py"):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join((package, *parts))
            if not any(name.startswith(other + ".") or name == other for other in PACKAGE_DIRS
                       if other != package and other.startswith(package + ".")):
                modules[name] = path
    return modules


def _top_level_imports(name, path):
    """The surfpatch modules ``name`` imports at its top level (imports inside a
    function run later, when called, and cannot make a loop at import time)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package
            for _ in range(node.level - 1):
                base = base.rpartition(".")[0]
            module = (f"{base}.{node.module}" if node.module else base) if node.level else node.module
            found.add(module)
            found |= {f"{module}.{alias.name}" for alias in node.names}
    return {m for m in found if m.startswith("surfpatch")}


def _wing(module):
    if module == "surfpatch.base" or module.startswith("surfpatch.base."):
        return "base"                # the floor: imports nothing of ours
    for wing in ("surfpatch.codec", "surfpatch.daemon", "surfpatch.simulators"):
        if module == wing or module.startswith(wing + "."):
            return wing.rpartition(".")[2]
    return "app"                     # the command line, the demo, the bench, the report


def _cycle(graph):
    """A cycle of ``graph`` (node -> set of nodes) as a list, or None."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for other in sorted(graph.get(node, ())):
            if state.get(other) == "open":
                return stack[stack.index(other):] + [other]
            if other not in state:
                found = visit(other)
                if found:
                    return found
        state[node] = "done"
        stack.pop()
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_no_import_loop_between_modules_or_wings():
    modules = _modules()
    graph = {name: {m for m in _top_level_imports(name, path) if m in modules and m != name}
             for name, path in modules.items()}
    assert _cycle(graph) is None, f"modules import each other in a loop: {' -> '.join(_cycle(graph))}"
    wings = {}
    for name, imported in graph.items():
        wings.setdefault(_wing(name), set()).update(_wing(m) for m in imported if _wing(m) != _wing(name))
    assert _cycle(wings) is None, f"wings import each other in a loop: {' -> '.join(_cycle(wings))}"
    assert wings.get("codec", set()) <= {"base"}         # the codec needs only its numerics
    assert "app" not in set().union(*wings.values())     # nothing but the app imports the app


def test_the_base_package_imports_nothing_above_it():
    """surfpatch.base is the floor: no import of it, at its top or inside a function,
    reaches another surfpatch package (nor does the ``surfpatch`` package's own
    ``__init__``, which every import of a layer runs first)."""
    found = []
    for name, path in _modules().items():
        if name != "surfpatch" and _wing(name) != "base":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found += [f"{name}: {a.name}" for a in node.names if a.name.startswith("surfpatch")]
            elif isinstance(node, ast.ImportFrom) and (node.level > 1 or (node.module or "").startswith("surfpatch")):
                found.append(f"{name}: {'.' * node.level}{node.module or ''}")
    assert found == []
    assert _wing("surfpatch.base.errors") == "base" and _wing("surfpatch.errors") == "app"


def test_the_loop_detector_finds_a_loop():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def _python_files():
    return sorted(p for folder in PRODUCT_AND_BENCHMARKS for p in folder.rglob("*.py"))


def test_no_module_above_500_lines_outside_the_kernels():
    long = {str(p.relative_to(REPO)): n for p in _python_files() if p not in KERNELS
            and (n := len(p.read_text().splitlines())) > 500}
    assert long == {}


def test_no_function_above_complexity_20_outside_the_kernels():
    from radon.complexity import cc_visit
    complex_ = [f"{p.relative_to(REPO)}:{block.lineno} {block.name} ({block.complexity})"
                for p in _python_files() if p not in KERNELS
                for block in cc_visit(p.read_text()) if block.complexity > 20]
    assert complex_ == []


def test_tests_that_start_processes_are_marked():
    """The processes marker comes from the source (tests/conftest.py): every console
    script test is marked, and a pure codec test is not."""
    from conftest import starters_in

    def tests_in(path):
        return {node.name for node in ast.parse(path.read_text()).body
                if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")}

    here = Path(__file__).parent
    assert tests_in(here / "test_cli.py") <= starters_in(str(here / "test_cli.py"))
    assert not tests_in(here / "test_streams.py") & starters_in(str(here / "test_streams.py"))


def test_test_modules_share_helpers_through_support_not_each_other():
    imports = []
    for path in sorted((REPO / "tests").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            imports += [f"{path.name}: {name}" for name in names if name.split(".")[0].startswith("test_")]
    assert imports == []


#: The codec's modules that import nothing heavy, which the command line's parser and the
#: daemons' settings tables are built from: its names and choices, its parameters.
LIGHT_CODEC_MODULES = ("surfpatch.codec.names", "surfpatch.codec.params")


def test_outside_the_codec_only_its_front_door_is_imported():
    """The daemons, the simulator and the application reach codecs through
    ``surfpatch.codec`` (the contract and its registry), its ``names`` and its
    ``params``, never a codec's modules: then a new codec is one class and one
    registration (issue 29)."""
    inside = []
    for name, path in _modules().items():
        if name == "surfpatch.codec" or name.startswith("surfpatch.codec."):
            continue
        for node in ast.walk(ast.parse(path.read_text())):          # function-level imports too
            modules = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                       [node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            inside += [f"{name}: {m}" for m in modules
                       if m.startswith("surfpatch.codec.") and m not in LIGHT_CODEC_MODULES]
    assert inside == []


def _private(name):
    return name.startswith("_") and not name.startswith("__")


def _private_uses(path, ours):
    """Where ``path`` reaches another module's private name: ``from m import _x``, a
    private module in an import (``m._k``), or ``m._x`` on a module it imported, for the
    modules ``ours(module, level)`` says are the project's (not the standard library's
    ``argparse._SubParsersAction``, the one way to walk a parser's subcommands)."""
    tree = ast.parse(path.read_text())
    found, modules = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if ours(alias.name, 0):
                    modules.add(alias.asname or alias.name.split(".")[0])
                    found += [f"import {alias.name}"] if any(map(_private, alias.name.split("."))) else []
        elif isinstance(node, ast.ImportFrom) and ours(node.module or "", node.level):
            spelt = "." * node.level + (node.module or "")
            found += [f"from {spelt}"] if any(map(_private, (node.module or "").split("."))) else []
            found += [f"{alias.name} from {spelt}" for alias in node.names if _private(alias.name)]
            modules |= {alias.asname or alias.name for alias in node.names}
    found += [f"{node.value.id}.{node.attr}" for node in ast.walk(tree)
              if isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name)
              and node.value.id in modules]
    return found


def test_no_module_imports_another_modules_private_names():
    """A name with a leading underscore is its module's own, and nothing else imports it:
    not a sibling in the same package, not a benchmark, not a test (issue 29).  What
    modules share is public; what a package keeps to itself lives in a sub-package
    (``codec/compact/kernels``)."""
    local = {path.stem for path in (REPO / "tests").glob("*.py")} | {path.stem for path in
                                                                  (REPO / "benchmarks").glob("*.py")}

    def ours(module, level):
        return level > 0 or module.split(".")[0] in {"surfpatch", "benchmarks"} | local

    found = [f"{path.relative_to(REPO)}: {use}" for path in _python_files() + sorted((REPO / "tests").rglob("*.py"))
             for use in _private_uses(path, ours)]
    assert found == []


def test_the_private_name_check_sees_each_way_in(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("from .a import _b\nfrom surfpatch import _rvl\nimport surfpatch._k\n"
                      "from surfpatch import bags\nbags._x\nimport argparse\nargparse._SubParsersAction\n")
    assert _private_uses(module, lambda m, level: level > 0 or m.startswith("surfpatch")) == [
        "_b from .a", "_rvl from surfpatch", "import surfpatch._k", "bags._x"]


def _unannotated(function):
    arguments = function.args
    named = [*arguments.posonlyargs, *arguments.args, *arguments.kwonlyargs,
             *filter(None, (arguments.vararg, arguments.kwarg))]
    return function.returns is None or any(a.annotation is None for a in named if a.arg not in ("self", "cls"))


def test_the_daemons_public_api_is_annotated():
    """Every function a daemon module exports (its ``__all__``), and every public method
    of the classes it exports, says its types (the codec's whole API does: mypy strict)."""
    bare = []
    for path in sorted((REPO / "daemon").glob("*.py")):
        tree = ast.parse(path.read_text())
        exported = next((set(ast.literal_eval(node.value)) for node in tree.body if isinstance(node, ast.Assign)
                         and any(getattr(target, "id", "") == "__all__" for target in node.targets)), set())
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and node.name in exported and _unannotated(node):
                bare.append(f"{path.name}: {node.name}")
            if isinstance(node, ast.ClassDef) and node.name in exported:
                bare += [f"{path.name}: {node.name}.{item.name}" for item in node.body
                         if isinstance(item, ast.FunctionDef) and _unannotated(item)
                         and (not item.name.startswith("_") or item.name == "__init__")]
    assert bare == []


def _package_tree(root):
    """The installed package layout (pyproject's package-dir) as links under ``root``: a
    type checker then reads surfpatch.codec and surfpatch.daemon by their own names, and
    the daemons against the codec's types (the editable install's import hook is code,
    which mypy does not run)."""
    tree = root / "surfpatch"
    tree.mkdir()
    for path in (REPO / "surfpatch").iterdir():
        if path.name != "__pycache__":
            (tree / path.name).symlink_to(path)
    for package, folder in PACKAGE_DIRS.items():
        if package != "surfpatch":
            (tree / package.rpartition(".")[2]).symlink_to(folder)
    return root


def test_mypy_finds_nothing_in_the_codec_and_the_daemons(tmp_path):
    """The codec type-checks in mypy's strict mode (every function annotated; its numba
    kernels excepted, pyproject's [tool.mypy]) and the daemons in its default mode,
    against the codec's own types."""
    pytest.importorskip("mypy")
    root = _package_tree(tmp_path)
    for args in (["--strict", "-p", "surfpatch.codec"], ["-p", "surfpatch.daemon"]):
        result = subprocess.run([sys.executable, "-m", "mypy", "--config-file", str(REPO / "pyproject.toml"),
                                 "--cache-dir", str(tmp_path / ".mypy_cache"), "--no-error-summary", *args],
                                cwd=root, env={**os.environ, "MYPYPATH": str(root)}, capture_output=True,
                                text=True, timeout=600)
        assert result.returncode == 0, args + [result.stdout[-3000:] + result.stderr[-1000:]]
