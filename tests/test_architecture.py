"""The layering of the tree, read from the source (AST), not from what happens to be imported today.

Dependencies flow one way: service -> core -> schemas. Inside core, model/ is plain data (no solver
library), forward/ never reaches into inverse/, and nothing shipped imports the benchmarks or the
tests or reads files outside its own package (a user's installed copy has no examples/ beside it).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

import core

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ("core", "schemas", "service")
SOLVER_LIBRARIES = {"casadi", "piqp", "numba", "highspy", "highs"}


@dataclass(frozen=True)
class Source:
    path: Path
    tree: ast.Module

    @property
    def module(self) -> str:
        parts = list(self.path.relative_to(ROOT).with_suffix("").parts)
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    @property
    def package(self) -> str:
        """The package a relative import is resolved against."""
        return self.module if self.path.name == "__init__.py" else self.module.rpartition(".")[0]


def sources(folder: str) -> list[Source]:
    paths = sorted(p for p in (ROOT / folder).rglob("*.py") if "__pycache__" not in p.parts)
    assert paths, f"no Python files under {folder}/"
    return [Source(p, ast.parse(p.read_text(), filename=str(p))) for p in paths]


def _is_call_to(node: ast.AST, *names: str) -> bool:
    if not isinstance(node, ast.Call):
        return False
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
    return name in names


def imported_modules(source: Source) -> set[str]:
    """Every module a file imports, absolute and dotted, wherever the import sits (lazy ones too).

    `from a.b import c` yields a.b and a.b.c (c may be a submodule); relative imports are resolved;
    importlib.import_module / __import__ with a literal count, and so do `core.solve` / `core.learn` /
    `core.warm_up`, which import their modules on first use (core/__init__.py's _ENTRY_POINTS).
    """
    names: set[str] = set()
    dynamic = False
    for node in ast.walk(source.tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = source.package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            names.add(module)
            names.update(f"{module}.{alias.name}" for alias in node.names if alias.name != "*")
        elif _is_call_to(node, "import_module", "__import__"):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                names.add(node.args[0].value)
            else:
                dynamic = True
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "core":
            if node.attr in core._ENTRY_POINTS:
                names.add(core._ENTRY_POINTS[node.attr])
    if dynamic:
        # A computed import: count every dotted literal of the file that names one of our packages.
        for node in ast.walk(source.tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                head = node.value.split(".")[0]
                if head in {*SHIPPED, "benchmarks", "tests"} and all(p.isidentifier() for p in node.value.split(".")):
                    names.add(node.value)
    return names


def imports_of(folder: str) -> dict[str, set[str]]:
    return {str(s.path.relative_to(ROOT)): imported_modules(s) for s in sources(folder)}


def offenders(folder: str, forbidden: set[str]) -> dict[str, list[str]]:
    """file -> the imported modules that are, or are inside, a forbidden package."""
    found = {}
    for path, modules in imports_of(folder).items():
        bad = sorted(m for m in modules if any(m == f or m.startswith(f + ".") for f in forbidden))
        if bad:
            found[path] = bad
    return found


@pytest.mark.parametrize(
    "folder,forbidden,why",
    [
        ("core", {"service", "fastapi", "starlette", "uvicorn", "sqlite3", "httpx", "rerun"},
         "core is the maths: no HTTP, storage or recording"),
        ("core", {"benchmarks", "tests"}, "shipped code cannot depend on what is not installed"),
        ("schemas", {"core", "service", "casadi", "numpy", "benchmarks", "tests"},
         "schemas is the shared language, below everything"),
        ("service", {"numpy", "scipy", "casadi", "numba", "piqp", "benchmarks", "tests"},
         "the service is a door, not a solver: geometry belongs in core.geometry"),
        ("core/model", SOLVER_LIBRARIES, "core/model is plain data; core/forward/template.py builds the QP"),
        ("core/forward", {"core.inverse"}, "the forward solve does not depend on learning"),
    ],
)
def test_layers(folder, forbidden, why):
    assert offenders(folder, forbidden) == {}, why


def test_the_import_scanner_sees_what_the_rules_rely_on():
    """Guard the guard: the scanner must resolve the forms of import used in this tree."""
    tree = ast.parse(
        "import casadi as ca\n"
        "from ..inverse import sensitivity\n"
        "from . import template\n"
        "def lazy():\n    import service.store\n    return core.learn\n"
        "importlib.import_module('benchmarks.naive_opti')\n"
    )
    source = Source(ROOT / "core" / "forward" / "example.py", tree)
    found = imported_modules(source)
    assert {"casadi", "core.inverse.sensitivity", "core.forward.template", "service.store",
            "core.inverse.learn", "benchmarks.naive_opti"} <= found, found


def test_the_plain_model_loads_no_solver_library():
    """Import-time, not just source: the data model must not pull a solver in transitively."""
    probe = (
        "import sys, core.model.game, core.model.scenario\n"
        "print(sorted(m for m in ('casadi', 'piqp', 'numba', 'highspy') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", f"importing core.model loaded {done.stdout.strip()}"


def _levels_climbed(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> int | None:
    """How many directories above the file an expression built on __file__ reaches (None: unknown)."""
    levels, current = 0, node
    while current in parents:
        parent = parents[current]
        if isinstance(parent, ast.Call) and current in parent.args:
            name = parent.func.attr if isinstance(parent.func, ast.Attribute) else getattr(parent.func, "id", "")
            if name == "dirname":
                levels += 1
            elif name == "join":
                levels += sum(1 for a in parent.args if isinstance(a, ast.Constant) and a.value == "..")
            elif name not in ("Path", "PurePath", "abspath", "realpath", "normpath", "fspath", "str"):
                return levels
        elif isinstance(parent, ast.Call) and parent.func is current:  # .resolve(), .absolute()
            pass
        elif isinstance(parent, ast.Attribute):
            if parent.attr == "parent":
                levels += 1
            elif parent.attr == "parents":
                grand = parents.get(parent)
                if not (isinstance(grand, ast.Subscript) and isinstance(grand.slice, ast.Constant)):
                    return None
                levels += grand.slice.value + 1
                current = grand
                continue
            elif parent.attr not in ("resolve", "absolute"):
                return levels
        elif isinstance(parent, ast.BinOp) and isinstance(parent.op, ast.Div):
            if isinstance(parent.right, ast.Constant) and ".." in str(parent.right.value).split("/"):
                return None
            return levels
        else:
            return levels
        current = parent
    return levels


def test_shipped_code_reads_no_file_outside_its_own_package():
    """An installed package has nothing beside it: a path from __file__ must stay inside its package."""
    escapes = []
    for package in SHIPPED:
        for source in sources(package):
            parents = {child: node for node in ast.walk(source.tree) for child in ast.iter_child_nodes(node)}
            depth = len(source.path.relative_to(ROOT / package).parts)  # climbing more than this leaves the package
            for node in ast.walk(source.tree):
                if isinstance(node, ast.Name) and node.id == "__file__":
                    levels = _levels_climbed(node, parents)
                    if levels is None or levels > depth:
                        escapes.append(f"{source.path.relative_to(ROOT)}:{node.lineno}")
                if isinstance(node, ast.Constant) and isinstance(node.value, str) and "examples" in Path(node.value).parts:
                    escapes.append(f"{source.path.relative_to(ROOT)}:{node.lineno} names {node.value!r}")
    assert escapes == [], "files read outside the package (not in a user's install): " + ", ".join(escapes)


def test_the_path_check_catches_the_usual_escapes():
    cases = {
        "Path(__file__).resolve().parents[2] / 'examples'": 3,
        "Path(__file__).resolve().parent.parent": 2,
        "os.path.dirname(os.path.dirname(__file__))": 2,
        "Path(__file__).with_name('data.json')": 0,
        "Path(__file__).parent / 'kernels'": 1,
    }
    for text, levels in cases.items():
        tree = ast.parse(text)
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        name = next(n for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id == "__file__")
        assert _levels_climbed(name, parents) == levels, text
