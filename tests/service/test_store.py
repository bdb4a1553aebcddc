"""The job store on its own: fencing of worker writes, cancel, re-queue after a crash, retention, idempotency."""

from __future__ import annotations

import base64
import sqlite3
import threading
import time

import pytest

from service.store import IdempotencyMismatch, JobStore, decode_cursor


@pytest.fixture
def store(tmp_path) -> JobStore:
    return JobStore(tmp_path / "jobs.sqlite3", synchronous="NORMAL")


def queue(store: JobStore, n: int = 1) -> list[str]:
    return [store.submit("solve", "{}", {"soft": False})[0].id for _ in range(n)]


def test_claims_are_oldest_first_and_exclusive(store):
    first, second = queue(store, 2)
    a, b = store.claim("w1"), store.claim("w2")
    assert (a.id, b.id) == (first, second) and a.claim != b.claim
    assert store.claim("w3") is None


def test_a_cancelled_run_cannot_be_overwritten_by_its_worker(store):
    (job_id,) = queue(store)
    run = store.claim("w1")
    cancelled = store.cancel(job_id)
    assert cancelled.previous == "running" and cancelled.claim == run.claim
    assert store.finish(run.claim, "succeeded", "late", result="{}") is False
    assert store.report_progress(run.claim, 0.5, "late") is False
    assert store.get(job_id).status == "cancelled"


def test_crashed_runs_are_requeued_then_failed_after_max_attempts(store):
    (job_id,) = queue(store)
    problem = {"title": "Worker crashed", "status": 500, "detail": "exit -11"}
    assert store.release(store.claim("w1").claim, max_attempts=2, problem=problem) == "queued"
    assert store.release(store.claim("w1").claim, max_attempts=2, problem=problem) == "failed"
    assert store.outcome(job_id).status == "failed" and "exit -11" in store.outcome(job_id).problem
    queue(store)
    for _ in range(3):  # runs stopped on purpose (cancel, shutdown) do not count
        assert store.release(store.claim("w1").claim, max_attempts=2, problem=problem, count_attempt=False) == "queued"


def test_restart_requeues_interrupted_runs(store):
    running, waiting = queue(store, 2)
    store.claim("old-boot")
    assert store.requeue_interrupted(max_attempts=2, problem={"title": "stopped"}) == (1, 0)
    assert store.get(running).status == "queued" and store.get(waiting).status == "queued"


def test_retention_purges_finished_jobs_only(store):
    done, waiting = queue(store, 2)
    run = store.claim("w1")
    assert store.finish(run.claim, "succeeded", "ok", result="{}")
    assert store.purge_finished_before(time.time() - 3600) == []
    assert store.purge_finished_before(time.time() + 1) == [done]
    assert store.get(done) is None and store.get(waiting).status == "queued"


def test_idempotency_under_concurrent_submissions(store):
    results: list = []

    def submit(body: str) -> None:
        try:
            results.append(store.submit("solve", body, {}, idempotency_key="k", fingerprint=body)[0].id)
        except IdempotencyMismatch as mismatch:
            results.append(mismatch)

    submit("same")
    threads = [threading.Thread(target=submit, args=("same",)) for _ in range(20)]
    threads.append(threading.Thread(target=submit, args=("other",)))
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    ids = {r for r in results if isinstance(r, str)}
    mismatches = [r for r in results if isinstance(r, IdempotencyMismatch)]
    assert len(ids) == 1, "every retry with the same key and body gets the same job"
    assert len(store.page(limit=100).data) == 1
    assert len(mismatches) == 1 and len(results) == 22


def test_pages_are_newest_first_and_forged_cursors_refused(store):
    ids = queue(store, 5)
    first = store.page(limit=2)
    second = store.page(limit=10, cursor=first.next_cursor)
    assert [j.id for j in first.data + second.data] == ids[::-1] and second.next_cursor is None
    with pytest.raises(ValueError, match="not a cursor"):
        store.page(cursor="%%%")


@pytest.mark.parametrize("seq", [0, -1, 2**63, 2**70])
def test_cursors_outside_the_sequence_range_are_refused(seq):
    forged = base64.urlsafe_b64encode(str(seq).encode()).decode()
    with pytest.raises(ValueError, match="not a cursor"):
        decode_cursor(forged)


def test_a_failed_commit_rolls_back_and_leaves_the_store_usable(store):
    with pytest.raises(sqlite3.IntegrityError):
        with store._transaction() as db:
            # Deferred foreign keys are checked by COMMIT itself: this COMMIT fails.
            db.execute("PRAGMA defer_foreign_keys = ON")
            db.execute("INSERT INTO idempotency (key, fingerprint, job_id, created_at) VALUES ('k', 'f', 'no-such-job', 0)")
    assert not store._connection().in_transaction
    assert len(queue(store, 2)) == 2, "later transactions on the same connection still begin"
    assert store.cancel(store.page().data[0].id).job.status == "cancelled"


def test_restarts_count_attempts_so_a_job_that_kills_the_server_is_failed(store):
    (job_id,) = queue(store)
    crash = {"type": "urn:keepout:problem:server-stopped", "title": "Server stopped", "status": 500, "detail": "twice"}
    store.claim("boot-1")  # attempt 1, then the server dies
    assert store.requeue_interrupted(max_attempts=2, problem=crash) == (1, 0)
    store.claim("boot-2")  # attempt 2, and it dies again
    assert store.requeue_interrupted(max_attempts=2, problem=crash) == (0, 1)
    assert store.get(job_id).status == "failed" and store.get(job_id).message == "twice"
