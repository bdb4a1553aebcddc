"""The Docker image (issue 8): built from this repository, a fresh container answers /readyz, its
workers load the numba kernels from the image's cache instead of compiling them, and it solves the
paper's example through the HTTP API.

Skipped only when no Docker engine answers `docker info`. Deselect with `-m "not image"`.
The base image: $KEEPOUT_TEST_BASE_IMAGE if set, else local/python:3.11-bookworm when that image
exists (machines without a reachable registry build it locally), else the Dockerfile's default.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.image

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "paper_2robot.json"
TAG = "keepout:test"
LOCAL_BASE = "local/python:3.11-bookworm"
NUMBA_CACHE_DIR = "/var/cache/keepout/numba"  # the Dockerfile's NUMBA_CACHE_DIR
BUILD_TIMEOUT_S = 1500  # a cold build downloads ~0.5 GB of wheels and compiles the kernels
READY_TIMEOUT_S = 120
JOB_TIMEOUT_S = 120
WORKERS = 2
KERNELS_READY = "Riccati kernels ready: "  # each worker logs it, then how: "loaded from cache" or "compiled"
TERMINAL = {"succeeded", "failed", "cancelled"}


def _docker(*args: str, timeout: float = 60, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check and result.returncode != 0:
        pytest.fail(f"docker {' '.join(args)} exited {result.returncode}:\n{result.stderr[-4000:]}")
    return result


def _no_engine_reason() -> str | None:
    if shutil.which("docker") is None:
        return "no `docker` command on PATH"
    try:
        info = _docker("info", timeout=30, check=False)
    except subprocess.TimeoutExpired:
        return "`docker info` did not answer within 30 s"
    if info.returncode != 0:
        return f"no Docker engine answers `docker info`: {info.stderr.strip().splitlines()[-1:]}"
    return None


def _base_image() -> str | None:
    if os.environ.get("KEEPOUT_TEST_BASE_IMAGE"):
        return os.environ["KEEPOUT_TEST_BASE_IMAGE"]
    if _docker("image", "inspect", LOCAL_BASE, check=False).returncode == 0:
        return LOCAL_BASE
    return None


@pytest.fixture(scope="module")
def image() -> str:
    reason = _no_engine_reason()
    if reason:
        pytest.skip(reason)
    base = _base_image()
    build_args = ["--build-arg", f"BASE_IMAGE={base}"] if base else []
    _docker("build", "-q", "-t", TAG, *build_args, str(ROOT), timeout=BUILD_TIMEOUT_S)
    return TAG


@pytest.fixture
def container(image: str):
    name = f"keepout-test-{uuid.uuid4().hex[:12]}"
    api_key = secrets.token_hex(16)  # the image binds 0.0.0.0, where the service refuses to run without one
    # Docker picks a free localhost port: no race between choosing one and binding it.
    _docker("run", "-d", "--name", name, "-e", f"KEEPOUT_API_KEY={api_key}", "-e", f"KEEPOUT_WORKERS={WORKERS}",
            "-p", "127.0.0.1::8000", image)
    try:
        mapping = _docker("port", name, "8000/tcp").stdout.split()[0]  # e.g. 127.0.0.1:32768
        yield name, f"http://{mapping}", api_key
    finally:
        # -v: also the anonymous /data volume, so repeated runs leave nothing behind.
        _docker("rm", "-f", "-v", name, check=False)


def _wait_ready(name: str, base_url: str) -> float:
    start = time.monotonic()
    while time.monotonic() - start < READY_TIMEOUT_S:
        try:
            if httpx.get(f"{base_url}/readyz", timeout=2.0).status_code == 200:
                return time.monotonic() - start
        except httpx.TransportError:
            pass
        state = _docker("inspect", "--format", "{{.State.Status}}", name).stdout.strip()
        if state != "running":
            logs = _docker("logs", name, check=False)
            pytest.fail(f"container is {state} before /readyz answered:\n{(logs.stdout + logs.stderr)[-4000:]}")
        time.sleep(0.25)
    logs = _docker("logs", name, check=False)
    pytest.fail(f"/readyz not 200 within {READY_TIMEOUT_S} s:\n{(logs.stdout + logs.stderr)[-4000:]}")


def _kernel_loads(name: str) -> list[str]:
    """How each worker got its kernels, once all have (workers load them in the background)."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while True:
        logs = _docker("logs", name, check=False)
        loads = [line.split(KERNELS_READY, 1)[1] for line in (logs.stdout + logs.stderr).splitlines() if KERNELS_READY in line]
        if len(loads) >= WORKERS:
            return loads
        if time.monotonic() > deadline:
            pytest.fail(f"{len(loads)} of {WORKERS} workers loaded the kernels within {READY_TIMEOUT_S} s:\n"
                        f"{(logs.stdout + logs.stderr)[-4000:]}")
        time.sleep(0.25)


def _numba_cache_writes(name: str) -> list[str]:
    """Files the container added or changed in the image's numba cache: any means it compiled."""
    changed = _docker("diff", name).stdout.splitlines()
    return [line for line in changed if line.split(maxsplit=1)[-1].startswith(NUMBA_CACHE_DIR + "/")]


def test_fresh_container_serves_a_solve(container, record_property):
    name, base_url, api_key = container
    ready_s = _wait_ready(name, base_url)
    record_property("ready_s", round(ready_s, 2))
    loads = _kernel_loads(name)
    assert all(how.startswith("loaded from cache") for how in loads), loads
    assert _numba_cache_writes(name) == [], "the workers compiled kernels the image should have cached"

    with httpx.Client(base_url=base_url, headers={"X-API-Key": api_key}, timeout=10.0) as client:
        submitted = client.post("/v1/solve", content=EXAMPLE.read_bytes(), headers={"content-type": "application/json"})
        assert submitted.status_code == 202, submitted.text
        job = submitted.json()
        deadline = time.monotonic() + JOB_TIMEOUT_S
        while job["status"] not in TERMINAL:
            assert time.monotonic() < deadline, f"job still {job['status']} after {JOB_TIMEOUT_S} s"
            time.sleep(0.2)
            polled = client.get(job["links"]["self"])
            assert polled.status_code == 200, polled.text
            job = polled.json()
        assert job["status"] == "succeeded", job
        fetched = client.get(job["links"]["result"])
        assert fetched.status_code == 200, fetched.text
        result = fetched.json()

    assert result["status"] == "solved", result["message"]
    assert result["diagnostics"]["kkt_residual"] <= 1e-6
    assert _numba_cache_writes(name) == [], "the first job compiled kernels the image should have cached"
