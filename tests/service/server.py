"""A real ``keepout serve`` process on a free local port, and the helpers tests use to talk to it."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
STARTUP_TIMEOUT_S = 30.0
JOB_TIMEOUT_S = 30.0
POLL_INTERVAL_S = 0.02
TERMINAL = ("succeeded", "failed", "cancelled")
API_KEY = "test-key-0123456789"
# What a solve recording of a two-robot scenario (r1, r2, one couple) contains.
SOLVE_ENTITIES = {
    "/world/robots/r1", "/world/robots/r2", "/world/paths/r1", "/world/paths/r2", "/world/goals/r1", "/world/goals/r2",
    "/world/koz/r2", "/world/hyperplanes/r1-r2", "/world/thrust/r1", "/world/thrust/r2",
}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Server:
    data_dir: Path
    workers: int
    env: dict[str, str]
    port: int = 0
    process: subprocess.Popen | None = None
    log_path: Path = field(init=False)

    def __post_init__(self) -> None:
        self.log_path = self.data_dir.parent / f"{self.data_dir.name}-server.log"

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> Server:
        self.port = free_port()
        env = {**os.environ, "KEEPOUT_LOG_LEVEL": "warning", **self.env}
        log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port), "--data-dir", str(self.data_dir),
             "--workers", str(self.workers)],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
        )
        log.close()
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise AssertionError(f"keepout serve exited with {self.process.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.base_url}/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        self.stop()
        raise AssertionError(f"keepout serve not ready within {STARTUP_TIMEOUT_S} s:\n{self.log()}")

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=5)

    def kill9(self) -> list[int]:
        """SIGKILL the server; returns the pids of its child processes, so a test can check they die too."""
        assert self.process is not None
        children = self.children()
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=5)
        return children

    def children(self) -> list[int]:
        assert self.process is not None
        pids = []
        for task in Path(f"/proc/{self.process.pid}/task").iterdir():
            pids += [int(pid) for pid in (task / "children").read_text().split()]
        return pids

    def worker_pids(self) -> list[int]:
        return [pid for pid in self.children() if "spawn_main" in _cmdline(pid)]

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path.exists() else "(no log)"

    def client(self, *, api_key: str | None = None, timeout: float = 10.0) -> httpx.Client:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def pid_alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def submit(client: httpx.Client, path: str, body: dict, **kwargs) -> dict:
    response = client.post(path, json=body, **kwargs)
    assert response.status_code == 202, f"POST {path}: {response.status_code} {response.text}"
    return response.json()


def wait_for(client: httpx.Client, job_id: str, statuses: tuple[str, ...] = TERMINAL,
             timeout: float = JOB_TIMEOUT_S) -> dict:
    deadline = time.monotonic() + timeout
    job = None
    while time.monotonic() < deadline:
        response = client.get(f"/v1/jobs/{job_id}")
        assert response.status_code == 200, response.text
        job = response.json()
        if job["status"] in statuses:
            return job
        time.sleep(POLL_INTERVAL_S)
    raise AssertionError(f"job {job_id} not {'/'.join(statuses)} within {timeout} s; last seen {job}")


def metric(client: httpx.Client, name: str, **labels: str) -> float:
    """The value of one Prometheus sample, 0 when absent."""
    text = client.get("/metrics").text
    wanted = name + ("{" + ",".join(f'{k}="{v}"' for k, v in sorted(labels.items())) + "}" if labels else "")
    for line in text.splitlines():
        if line.startswith("#"):
            continue
        key, _, value = line.rpartition(" ")
        if _normalise(key) == wanted:
            return float(value)
    return 0.0


def _normalise(key: str) -> str:
    if "{" not in key:
        return key
    name, labels = key[:-1].split("{", 1)
    parts = sorted(part for part in labels.split(",") if part)
    return name + "{" + ",".join(parts) + "}"


def verify_rrd(path: Path) -> None:
    verified = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert verified.returncode == 0, f"rrd verify failed:\n{verified.stdout}\n{verified.stderr}"


def entity_paths(path: Path) -> set[str]:
    from rerun.chunk import RrdReader  # here: the benchmark imports this module and needs no rerun

    return {chunk.entity_path for chunk in RrdReader(path).stream()}
