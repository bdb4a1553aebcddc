"""The supervisor side of the worker pool, without worker processes: what it kills, replaces and sweeps,
and that a store it cannot write (a full disk) never stops it from replacing workers."""

from __future__ import annotations

import os
import time

import pytest

from service.metrics import Metrics
from service.settings import Settings
from service.store import JobStore, StorageError
from service.workers import WorkerPool, _Run, _Worker

DISK_FULL = StorageError("database or disk is full", full=True)


class _FakeProcess:
    def __init__(self, exitcode: int | None = None) -> None:
        self.killed = False
        self.exitcode = exitcode

    def is_alive(self) -> bool:
        return not self.killed and self.exitcode is None

    def kill(self) -> None:
        self.killed = True

    def join(self, timeout: float | None = None) -> None:
        pass


class _FakeConn:
    def poll(self) -> bool:
        return False

    def close(self) -> None:
        pass


@pytest.fixture
def pool(tmp_path) -> WorkerPool:
    settings = Settings(data_dir=tmp_path / "data", workers=0, job_timeout_s=5.0, job_timeout_min_s=1.0,
                        job_timeout_ms_per_cost=1.0)
    store = JobStore(settings.store_url, synchronous="NORMAL")
    return WorkerPool(settings, store, Metrics(store))


def _run(claim: str, started: float | None = None, timeout_s: float | None = 5.0) -> _Run:
    return _Run(claim=claim, job_id="job", kind="solve", started=time.monotonic() if started is None else started,
                timeout_s=timeout_s)


def _worker(pool: WorkerPool, name: str, current: str | None, started: float | None = None,
            process: _FakeProcess | None = None) -> _Worker:
    worker = _Worker(slot=0, name=name, process=process or _FakeProcess(), conn=_FakeConn())
    worker.current = None if current is None else _run(current, started)
    pool._workers[0] = worker
    return worker


def test_a_cancel_kills_the_worker_only_while_it_runs_that_claim(pool):
    worker = _worker(pool, "boot.0.0", current="boot.0.0:next-job")
    assert pool.stop_run("boot.0.0:cancelled-job") is False
    assert not worker.process.killed, "the worker has moved on to its next job"
    worker.current = _run("boot.0.0:cancelled-job")
    assert pool.stop_run("boot.0.0:cancelled-job") is True and worker.process.killed


def test_a_cancel_seen_before_its_runs_start_message_kills_once_that_arrives(pool):
    worker = _worker(pool, "boot.0.0", current=None)
    assert pool.stop_run("boot.0.0:job") is False and not worker.process.killed
    pool._on_message(worker, ("started", "boot.0.0:job", "job-id", "solve", 88, time.time()))
    assert worker.process.killed and worker.stop_reason == "cancel"


def test_the_timeout_kills_only_a_worker_still_running_the_overdue_claim(pool):
    job, _ = pool.store.submit("solve", "{}", {})
    claim = pool.store.claim("boot.0.0").claim
    assert pool.store.finish(claim, "succeeded", "done", result="{}")  # it finished just in time
    worker = _worker(pool, "boot.0.0", current=claim, started=time.monotonic() - 60.0)
    pool._enforce_timeouts()
    assert not worker.process.killed and pool.store.get(job.id).status == "succeeded"


def test_a_runs_timeout_grows_with_its_cost_up_to_job_timeout_s(pool):
    cheap, dear = (pool.store.submit("solve", "{}", {}, cost=cost)[0] for cost in (100, 10**6))
    for job, age_s in ((cheap, 1.2), (dear, 4.0)):
        claim = pool.store.claim(f"boot.0.{job.cost}")
        worker = _worker(pool, f"boot.0.{job.cost}", current=None)
        pool._on_message(worker, ("started", claim.claim, job.id, "solve", job.cost, time.time()))
        assert worker.current.timeout_s == {100: 1.1, 10**6: 5.0}[job.cost]  # 1 s + 1 ms per unit, at most 5 s
        worker.current.started -= age_s
        pool._enforce_timeouts()
        # 1.2 s is past the cheap job's 1.1 s; 4 s is within the dear one's capped 5 s.
        assert worker.process.killed is (job is cheap), job.cost
        assert pool.store.get(job.id).status == ("failed" if job is cheap else "running")
    assert "timeout of 1.1 s" in pool.store.get(cheap.id).message


def test_a_stalled_run_is_not_timed_out(pool):
    job, _ = pool.store.submit("solve", "{}", {})
    claim = pool.store.claim("boot.0.0").claim
    worker = _worker(pool, "boot.0.0", current=None)
    pool._on_message(worker, ("started", claim, job.id, "solve", 0, time.time()))
    pool._on_message(worker, ("stalled", claim))  # solved, waiting for the store to take the result
    worker.current.started -= 3600.0
    pool._enforce_timeouts()
    assert not worker.process.killed and pool.store.get(job.id).status == "running"


def test_a_retiring_worker_is_replaced_without_counting_a_crash(pool, monkeypatch):
    spawned = []
    monkeypatch.setattr(pool, "_spawn", lambda slot, after_retirement=False: spawned.append((slot, after_retirement)))
    worker = _worker(pool, "boot.0.0", current=None, process=_FakeProcess(exitcode=0))
    pool._on_message(worker, ("retiring", "ran 3 jobs, worker_max_jobs = 3"))
    pool._retire(worker)
    assert pool.health().ok, "readiness does not drop while a retired worker's successor starts"
    pool._fill_vacancies()
    assert spawned == [(0, True)]
    assert pool.metrics.worker_restarts.labels(reason="recycle")._value.get() == 1
    assert pool.metrics.worker_restarts.labels(reason="crash")._value.get() == 0


def test_a_store_that_cannot_be_written_never_stops_the_replacement_of_workers(pool, monkeypatch):
    (job_id,) = [pool.store.submit("solve", "{}", {})[0].id]
    pool.store.claim("boot.0.0")  # the crashed worker's run
    spawned = []
    monkeypatch.setattr(pool, "_spawn", lambda slot, after_retirement=False: spawned.append(slot))

    def full(*args, **kwargs):
        raise DISK_FULL

    real_release = pool.store.release
    monkeypatch.setattr(pool.store, "release", full)
    for round_ in range(3):  # a worker that dies again and again while the disk is full is replaced each time
        worker = _worker(pool, "boot.0.0", current=None, process=_FakeProcess(exitcode=-9))
        pool._retire(worker)
        pool._fill_vacancies()
        pool._catch_up_on_storage()
        assert spawned == [0] * (round_ + 1)
    assert pool.store.get(job_id).status == "running", "not re-queued while nothing can be written"

    monkeypatch.setattr(pool.store, "release", real_release)  # space is back
    pool._catch_up_on_storage()
    assert pool.store.get(job_id).status == "queued", "the dead worker's run is queued again once the store takes it"
    assert not pool._unreleased


def test_the_start_requeues_interrupted_runs_once_the_store_can_be_written(pool, monkeypatch):
    job, _ = pool.store.submit("solve", "{}", {})
    pool.store.claim("previous-boot.0.0")  # cut short by a kill of the previous server
    real = pool.store.requeue_interrupted

    def full(**kwargs):
        raise DISK_FULL

    monkeypatch.setattr(pool.store, "requeue_interrupted", full)
    pool._requeue_pending = True
    pool._requeue_interrupted()
    assert pool._requeue_pending and pool.store.get(job.id).status == "running"
    ours = pool.store.submit("solve", "{}", {})[0]
    pool.store.claim(f"{pool._boot}.0.0")  # a worker of this boot claims meanwhile: alive, not interrupted
    monkeypatch.setattr(pool.store, "requeue_interrupted", real)
    pool._catch_up_on_storage()
    assert not pool._requeue_pending
    assert pool.store.get(job.id).status == "queued" and pool.store.get(ours.id).status == "running"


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
        old = time.time() - 2 * pool.settings.recording_timeout_s
        os.utime(stale, (old, old))
        pool._housekeeping(force=True)
        assert sorted(p.name for p in recordings.iterdir()) == ["being-written.rrd.partial", "whole.rrd"]
    finally:
        pool.stop()
