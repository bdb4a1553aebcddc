"""The supervisor side of the worker pool, without worker processes: what it kills, and what it sweeps."""

from __future__ import annotations

import os
import time

import pytest

from service.metrics import Metrics
from service.settings import Settings
from service.store import JobStore
from service.workers import WorkerPool, _Worker


class _FakeProcess:
    def __init__(self) -> None:
        self.killed = False

    def is_alive(self) -> bool:
        return not self.killed

    def kill(self) -> None:
        self.killed = True


@pytest.fixture
def pool(tmp_path) -> WorkerPool:
    settings = Settings(data_dir=tmp_path / "data", workers=0, job_timeout_s=5.0)
    store = JobStore(settings.database_path, synchronous="NORMAL")
    return WorkerPool(settings, store, Metrics(store))


def _worker(pool: WorkerPool, name: str, current: str | None, started: float | None = None) -> _Worker:
    worker = _Worker(slot=0, name=name, process=_FakeProcess(), conn=None)
    worker.current = None if current is None else (current, time.monotonic() if started is None else started)
    pool._workers[0] = worker
    return worker


def test_a_cancel_kills_the_worker_only_while_it_runs_that_claim(pool):
    worker = _worker(pool, "boot.0.0", current="boot.0.0:next-job")
    assert pool.stop_run("boot.0.0:cancelled-job") is False
    assert not worker.process.killed, "the worker has moved on to its next job"
    worker.current = ("boot.0.0:cancelled-job", time.monotonic())
    assert pool.stop_run("boot.0.0:cancelled-job") is True and worker.process.killed


def test_a_cancel_seen_before_its_runs_start_message_kills_once_that_arrives(pool):
    worker = _worker(pool, "boot.0.0", current=None)
    assert pool.stop_run("boot.0.0:job") is False and not worker.process.killed
    pool._on_message(worker, ("started", "boot.0.0:job", "solve"))
    assert worker.process.killed and worker.stop_reason == "cancel"


def test_the_timeout_kills_only_a_worker_still_running_the_overdue_claim(pool):
    job, _ = pool.store.submit("solve", "{}", {})
    claim = pool.store.claim("boot.0.0").claim
    assert pool.store.finish(claim, "succeeded", "done", result="{}")  # it finished just in time
    worker = _worker(pool, "boot.0.0", current=claim, started=time.monotonic() - 60.0)
    pool._enforce_timeouts()
    assert not worker.process.killed and pool.store.get(job.id).status == "succeeded"


def test_orphaned_partial_recordings_are_swept_at_start_and_when_stale(pool):
    recordings = pool.settings.recordings_dir
    recordings.mkdir(parents=True)
    (recordings / "killed-mid-write.rrd.partial").write_bytes(b"x")
    (recordings / "whole.rrd").write_bytes(b"x")
    pool.start()
    try:
        assert [p.name for p in recordings.iterdir()] == ["whole.rrd"]
        stale, fresh = recordings / "stale.rrd.partial", recordings / "being-written.rrd.partial"
        stale.write_bytes(b"x")
        fresh.write_bytes(b"x")
        old = time.time() - 2 * pool.settings.job_timeout_s
        os.utime(stale, (old, old))
        pool._housekeeping(force=True)
        assert sorted(p.name for p in recordings.iterdir()) == ["being-written.rrd.partial", "whole.rrd"]
    finally:
        pool.stop()
