"""The wheel (issue 8): built from this repository's sources, installed with the lock's pins into a
fresh venv, it works from a directory outside the repository, and imports itself, not the repository.

Slow-ish (a venv, ~0.4 GB of wheels from pip's cache, one numba compile). Deselect with `-m "not packaging"`.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.packaging

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "requirements.lock"
SOLVE_EXAMPLE = ROOT / "examples" / "paper_2robot.json"
LEARN_EXAMPLE = ROOT / "examples" / "learn_paper_noisy.json"
SOURCES = ("pyproject.toml", "README.md", "core", "schemas", "service")
PIP_TIMEOUT_S = 900
RUN_TIMEOUT_S = 300  # the first solve compiles the planar kernel (~20 s, longer on a busy machine)


def _run(*args: str | Path, cwd: Path, env: dict[str, str] | None = None, timeout: float = RUN_TIMEOUT_S):
    completed = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert completed.returncode == 0, f"{args} exited {completed.returncode}:\n{completed.stdout[-2000:]}\n{completed.stderr[-4000:]}"
    return completed


def _normalise(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _lock_section(title: str) -> dict[str, str]:
    """Pins under the lock's comment line starting with ``# <title>``, up to the next blank line."""
    pins, inside = {}, False
    for line in LOCK.read_text().splitlines():
        if line.startswith(f"# {title}"):
            inside = True
        elif inside and not line.strip():
            break
        elif inside and not line.startswith("#"):
            name, version = line.split("==")
            pins[_normalise(name)] = version.strip()
    assert pins, f"no '# {title}' section in {LOCK.name}"
    return pins


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("packaging")
    # Build from a copy of the sources, so the build writes nothing (build/, *.egg-info) into the repository.
    source = tmp / "source"
    source.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.py[cod]", "*.nb[ic]"))
        else:
            shutil.copy2(ROOT / name, source / name)
    env = {k: v for k, v in os.environ.items() if k not in {"PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME"}}
    python = tmp / "venv" / "bin" / "python"
    _run(sys.executable, "-m", "venv", tmp / "venv", cwd=tmp, env=env)
    pip = (python, "-m", "pip", "install", "--quiet", "-c", LOCK)
    _run(*pip, "pip", "setuptools", cwd=tmp, env=env, timeout=PIP_TIMEOUT_S)
    # The pinned setuptools builds the wheel (as in the Dockerfile): no unpinned build environment.
    _run(python, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", tmp / "dist", source,
         cwd=tmp, env=env, timeout=PIP_TIMEOUT_S)
    (wheel,) = (tmp / "dist").glob("keepout-*.whl")
    _run(*pip, wheel, cwd=tmp, env=env, timeout=PIP_TIMEOUT_S)
    work = tmp / "work"  # outside the repository: nothing here to import by accident
    work.mkdir()
    env.update(PATH=f"{python.parent}{os.pathsep}{env.get('PATH', '')}", NUMBA_CACHE_DIR=str(tmp / "numba-cache"))
    return {"root": tmp / "venv", "bin": python.parent, "python": python, "work": work, "env": env}


def test_wheel_pulls_in_exactly_the_locked_runtime_set(venv):
    listed = json.loads(_run(venv["python"], "-m", "pip", "list", "--format=json", cwd=venv["work"], env=venv["env"]).stdout)
    installed = {_normalise(d["name"]): d["version"] for d in listed}
    tools = _lock_section("Installer")
    assert {name: installed.get(name) for name in tools} == tools
    runtime = {name: version for name, version in installed.items() if name not in tools and name != "keepout"}
    assert runtime == _lock_section("Runtime")
    _run(venv["python"], "-m", "pip", "check", cwd=venv["work"], env=venv["env"])


def test_the_installed_package_is_what_imports(venv):
    probe = (
        "import json, core, schemas, service, service.cli; "
        "from pathlib import Path; "
        "print(json.dumps({m.__name__: m.__file__ for m in (core, schemas, service, service.cli)}))"
    )
    files = json.loads(_run(venv["python"], "-c", probe, cwd=venv["work"], env=venv["env"]).stdout)
    for module, file in files.items():
        path = Path(file).resolve()
        assert path.is_relative_to(venv["root"].resolve()), f"{module} imported from {path}, not the venv"
        assert not path.is_relative_to(ROOT), f"{module} imported from the repository"
    for package in ("core", "schemas", "service"):
        assert (Path(files[package]).parent / "py.typed").is_file(), f"{package}/py.typed missing from the wheel"


def test_version_is_pyprojects(venv):
    expected = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    completed = _run(venv["bin"] / "keepout", "--version", cwd=venv["work"], env=venv["env"])
    assert completed.stdout.strip() == f"keepout {expected}"


def test_solve_and_learn_from_outside_the_repository(venv):
    work, env = venv["work"], venv["env"]
    _run(venv["bin"] / "keepout", "solve", SOLVE_EXAMPLE.resolve(), "-o", "out.json", cwd=work, env=env)
    solved = json.loads((work / "out.json").read_text())
    assert solved["status"] == "solved", solved["message"]
    assert solved["diagnostics"]["kkt_residual"] <= 1e-6

    _run(venv["bin"] / "keepout", "learn", LEARN_EXAMPLE.resolve(), "-o", "learned.json", "-q", cwd=work, env=env)
    learned = json.loads((work / "learned.json").read_text())
    assert learned["status"] == "converged", learned.get("message")
