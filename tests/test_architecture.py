"""Dependencies flow one way: service -> core -> schemas."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def imported_top_levels(package: str) -> set[str]:
    names = set()
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize(
    "package,forbidden",
    [
        ("core", {"service", "fastapi", "uvicorn", "sqlite3", "httpx", "rerun"}),
        ("schemas", {"core", "service", "casadi", "numpy"}),
    ],
)
def test_layers_do_not_import_upwards(package, forbidden):
    assert imported_top_levels(package) & forbidden == set()
