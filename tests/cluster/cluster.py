"""A local cluster for the broker backend's tests: a fresh PostgreSQL schema, a fresh RabbitMQ virtual
host (or Redis database), API processes (``keepout serve``) and Celery workers (``keepout worker``) as real processes.

Each test module gets its own schema and vhost, so runs (and engineers sharing the servers) never see
each other's jobs or messages. In CI (``CI=true``) a server that does not answer fails the tests.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.service.databases import postgres_schema
from tests.service.server import API_KEY, ROOT, Server

RABBITMQ_URL = os.environ.get("KEEPOUT_TEST_RABBITMQ_URL", "amqp://guest:guest@127.0.0.1:5672")
WORKER_READY_TIMEOUT_S = 180.0  # a fresh install compiles the kernels before the worker is ready


def _rabbitmqctl(*args: str) -> None:
    subprocess.run(["rabbitmqctl", *args], check=True, capture_output=True, timeout=60)


def _unavailable(reason: str) -> None:
    """A server the test needs does not answer: a failure in CI, which must run the cluster tests; a skip elsewhere."""
    if os.environ.get("CI") == "true":
        pytest.fail(f"{reason}; CI must run the cluster tests")
    pytest.skip(reason)


@contextmanager
def rabbitmq_vhost() -> Iterator[str]:
    """The broker URL of a new virtual host of the local RabbitMQ, deleted afterwards."""
    vhost = f"keepout-test-{uuid.uuid4().hex[:10]}"
    try:
        _rabbitmqctl("add_vhost", vhost)
        _rabbitmqctl("set_permissions", "-p", vhost, "guest", ".*", ".*", ".*")
    except (OSError, subprocess.SubprocessError) as error:
        _unavailable(f"no local RabbitMQ to make a virtual host on ({type(error).__name__})")
    try:
        yield f"{RABBITMQ_URL}/{vhost}"
    finally:
        subprocess.run(["rabbitmqctl", "delete_vhost", vhost], capture_output=True, timeout=60)


REDIS_URL = os.environ.get("KEEPOUT_TEST_REDIS_URL", "redis://127.0.0.1:6379")
_REDIS_DATABASES = range(1, 16)  # 0 is left to whoever else uses the server


@contextmanager
def redis_database() -> Iterator[str]:
    """The broker URL of an empty database of the local Redis, emptied again afterwards."""
    import redis

    try:
        for number in _REDIS_DATABASES:
            client = redis.Redis.from_url(f"{REDIS_URL}/{number}", socket_timeout=5)
            # Taken for this test by a key of its own, so two test runs never share a database.
            if client.set("keepout-test-owner", uuid.uuid4().hex, nx=True) and client.dbsize() == 1:
                break
            client.close()
        else:
            pytest.fail("every test database of the local Redis is in use")
    except redis.exceptions.ConnectionError as error:
        _unavailable(f"no local Redis at {REDIS_URL} ({type(error).__name__})")
    try:
        yield f"{REDIS_URL}/{number}"
    finally:
        client.flushdb()
        client.close()


@dataclass
class Worker:
    """One ``keepout worker`` (a Celery main process and its pool processes)."""

    env: dict[str, str]
    log_path: Path
    queues: str = "small,big"
    concurrency: int = 1
    process: subprocess.Popen | None = None

    def start(self) -> Worker:
        log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--queues", self.queues, "--concurrency", str(self.concurrency)],
            cwd=ROOT, env={**os.environ, **self.env}, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        deadline = time.monotonic() + WORKER_READY_TIMEOUT_S
        while "ready." not in self.log():
            if self.process.poll() is not None:
                raise AssertionError(f"keepout worker exited with {self.process.returncode}:\n{self.log()[-3000:]}")
            assert time.monotonic() < deadline, f"keepout worker not ready within {WORKER_READY_TIMEOUT_S} s:\n{self.log()[-3000:]}"
            time.sleep(0.1)
        return self

    def children(self) -> list[int]:
        assert self.process is not None
        path = Path(f"/proc/{self.process.pid}/task/{self.process.pid}/children")
        return [int(pid) for pid in path.read_text().split()] if path.exists() else []

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)  # warm shutdown of the main process and its pool
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=5)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


@dataclass
class Cluster:
    root: Path
    env: dict[str, str]
    servers: list[Server] = field(default_factory=list)
    workers: list[Worker] = field(default_factory=list)

    def server(self, **extra_env: str) -> Server:
        index = len(self.servers)
        server = Server(data_dir=self.root / f"api{index}", workers=0, env={**self.env, **extra_env}).start()
        self.servers.append(server)
        return server

    def worker(self, *, queues: str = "small,big", concurrency: int = 1) -> Worker:
        index = len(self.workers)
        # At info: readiness ("ready.") and each task's outcome are read from the worker's log.
        worker = Worker(env={**self.env, "KEEPOUT_DATA_DIR": str(self.root / f"worker{index}"), "KEEPOUT_LOG_LEVEL": "info"},
                        log_path=self.root / f"worker{index}.log", queues=queues, concurrency=concurrency).start()
        self.workers.append(worker)
        return worker

    def stop(self) -> None:
        for worker in self.workers:
            worker.stop()
        for server in self.servers:
            server.stop()


BROKERS = ("rabbitmq", "redis")


@contextmanager
def cluster(root: Path, broker: str = "rabbitmq", **settings: str) -> Iterator[Cluster]:
    """A fresh store and broker (a RabbitMQ virtual host, or a Redis database); the API processes and
    workers the test starts are stopped at the end."""
    root.mkdir(parents=True, exist_ok=True)
    with postgres_schema() as database_url, (rabbitmq_vhost() if broker == "rabbitmq" else redis_database()) as broker_url:
        env = {"KEEPOUT_API_KEY": API_KEY, "KEEPOUT_DATABASE_URL": database_url, "KEEPOUT_BROKER_URL": broker_url,
               "KEEPOUT_LOG_LEVEL": "info", **settings}
        running = Cluster(root=root, env=env)
        try:
            yield running
        finally:
            running.stop()
