"""The job store on its own: fencing of worker writes, cancel, re-queue after a crash, retention, idempotency,
names, tags and outcomes; on SQLite and on the real PostgreSQL alike (each test on a fresh database)."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from concurrent.futures import Future

import pytest

from service.storage import migrate
from service.store import (
    IdempotencyMismatch,
    JobStore,
    Labels,
    Lanes,
    StorageError,
    TooManyActiveJobs,
    _Submission,
    decode_cursor,
    encode_cursor,
)
from tests.service.databases import BACKENDS, database_url


@pytest.fixture(params=BACKENDS)
def url(request, tmp_path) -> str:
    with database_url(request.param, tmp_path) as location:
        yield location


@pytest.fixture
def store(url) -> JobStore:
    opened = JobStore(url, synchronous="NORMAL")
    yield opened
    opened.close()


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


@pytest.mark.parametrize("forged", ["", "MTA", "8000000000000000", "000000000000000A", "0" * 15, "0" * 17, "-000000000000001"])
def test_cursors_other_than_16_hex_digits_below_2_63_are_refused(forged):
    with pytest.raises(ValueError, match="not a cursor"):
        decode_cursor(forged)


def test_every_cursor_in_the_sequence_range_round_trips():
    for seq in (0, 1, 2**63 - 1):
        assert decode_cursor(encode_cursor(seq)) == seq


def test_big_jobs_never_take_the_last_workers(store):
    lanes = Lanes(big_cost=1000, big_slots=2)
    big = [store.submit("solve", "{}", {}, cost=5000)[0].id for _ in range(3)]
    small = store.submit("solve", "{}", {}, cost=10)[0].id
    claimed = [store.claim(f"w{i}", lanes).id for i in range(3)]
    # Two big jobs fill the big lane; the third worker skips the queued big one for the small one behind it.
    assert claimed == [big[0], big[1], small]
    assert store.claim("w3", lanes) is None, "the third big job waits for the big lane, not for any worker"
    (claim,) = store.running_claims("w0")
    assert store.finish(claim, "succeeded", "ok", result="{}")  # a big run finishing frees the lane
    assert store.claim("w0", lanes).id == big[2]


def test_a_client_over_its_limit_is_refused_but_its_retries_are_answered(store):
    for _ in range(2):
        store.submit("solve", "{}", {}, client="a", max_active=2)
    with pytest.raises(TooManyActiveJobs) as refused:
        store.submit("solve", "{}", {}, client="a", max_active=2)
    assert (refused.value.active, refused.value.limit) == (2, 2)
    store.submit("solve", "{}", {}, client="b", max_active=2)  # another client has its own count
    first, _ = store.submit("solve", "{}", {}, client="c", max_active=1, idempotency_key="k", fingerprint="f")
    again, created = store.submit("solve", "{}", {}, client="c", max_active=1, idempotency_key="k", fingerprint="f")
    assert again.id == first.id and not created, "a retry of an accepted job is not a new job"
    store.cancel(first.id)  # finished jobs do not count
    store.submit("solve", "{}", {}, client="c", max_active=1)


def test_a_store_made_before_cost_and_client_columns_gains_them(tmp_path):
    path = tmp_path / "old.sqlite3"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE, kind TEXT NOT NULL, "
                   "status TEXT NOT NULL, progress REAL NOT NULL DEFAULT 0, message TEXT NOT NULL DEFAULT '', "
                   "created_at REAL NOT NULL, started_at REAL, finished_at REAL, request TEXT NOT NULL, "
                   "options TEXT NOT NULL DEFAULT '{}', result TEXT, problem TEXT, attempts INTEGER NOT NULL DEFAULT 0, claim TEXT)")
        db.execute("INSERT INTO jobs (id, kind, status, created_at, request) VALUES ('old', 'solve', 'queued', 0, '{}')")
    store = JobStore(path, synchronous="NORMAL")
    assert store.get("old").cost == 0
    assert store.submit("solve", "{}", {}, cost=7, client="a")[0].cost == 7
    assert migrate.current(store.engine) == migrate.head()


def test_a_store_made_before_names_and_outcomes_gains_them_with_outcomes_of_finished_jobs(tmp_path):
    path = tmp_path / "before-labels.sqlite3"
    store = JobStore(path, synchronous="NORMAL")
    with store.engine.begin() as db:  # back to revision 0001: what a store of the previous release holds
        for table in ("job_tags", "artifacts", "experiment_trials", "experiment_work"):
            db.exec_driver_sql(f"DROP TABLE {table}")
        for index in ("jobs_by_name", "jobs_by_outcome"):
            db.exec_driver_sql(f"DROP INDEX {index}")
        for column in ("name", "tags", "outcome", "published_at", "heartbeat_at", "artifacts"):
            db.exec_driver_sql(f"ALTER TABLE jobs DROP COLUMN {column}")
        db.exec_driver_sql("UPDATE alembic_version SET version_num = '0001'")
        for job_id, kind, status, result in (("a", "solve", "succeeded", {"status": "infeasible"}),
                                             ("b", "learn", "succeeded", {"status": "converged"}),
                                             ("c", "solve", "failed", None), ("d", "solve", "queued", None)):
            db.exec_driver_sql("INSERT INTO jobs (id, kind, status, created_at, request, result) VALUES (?, ?, ?, 0, '{}', ?)",
                               (job_id, kind, status, None if result is None else json.dumps(result)))
    store.close()
    reopened = JobStore(path, synchronous="NORMAL")
    assert {job_id: reopened.get(job_id).outcome for job_id in "abcd"} == {"a": "infeasible", "b": "solved", "c": "failed", "d": None}
    assert reopened.get("a").tags == [] and reopened.get("a").name is None
    assert migrate.current(reopened.engine) == migrate.head()


def test_a_failed_commit_rolls_back_and_leaves_the_store_usable(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3", synchronous="NORMAL")
    with pytest.raises(StorageError) as failed:
        with store._transaction() as db:
            # Deferred foreign keys are checked by COMMIT itself: this COMMIT fails.
            db.exec_driver_sql("PRAGMA defer_foreign_keys = ON")
            db.exec_driver_sql("INSERT INTO idempotency (key, fingerprint, job_id, created_at) VALUES ('k', 'f', 'no-such-job', 0)")
    assert isinstance(failed.value.__cause__, sqlite3.IntegrityError) and not failed.value.full
    assert len(queue(store, 2)) == 2, "later transactions on the same pooled connections still begin"
    assert store.cancel(store.page().data[0].id).job.status == "cancelled"


def test_restarts_count_attempts_so_a_job_that_kills_the_server_is_failed(store):
    (job_id,) = queue(store)
    crash = {"type": "urn:keepout:problem:server-stopped", "title": "Server stopped", "status": 500, "detail": "twice"}
    store.claim("boot-1")  # attempt 1, then the server dies
    assert store.requeue_interrupted(max_attempts=2, problem=crash) == (1, 0)
    store.claim("boot-2")  # attempt 2, and it dies again
    assert store.requeue_interrupted(max_attempts=2, problem=crash) == (0, 1)
    assert store.get(job_id).status == "failed" and store.get(job_id).message == "twice"


def test_a_submission_whose_request_went_away_is_not_written_and_the_writer_goes_on(store):
    gone: Future = Future()
    assert gone.cancel(), "still pending: a disconnected client's submission is withdrawn"
    store._committer._pending.put((_Submission("solve", "{}", {}, None, None), gone))  # ahead of the next one
    kept, created = store.submit("solve", "{}", {})
    assert created and [job.id for job in store.page().data] == [kept.id]
    assert store.submit("solve", "{}", {})[1], "the writer thread is still serving"


def finish_one(store: JobStore, status: str, outcome: str | None) -> str:
    run = store.claim("w")
    assert store.finish(run.claim, status, "done", result="{}", outcome=outcome)
    return run.id


def test_names_tags_and_outcomes_are_shown_and_every_filter_narrows_the_listing(store):
    labelled = {
        "a": store.submit("solve", "{}", {}, labels=Labels("dock", ("night", "r1")))[0].id,
        "b": store.submit("solve", "{}", {}, labels=Labels("dock", ("r1", "r1")))[0].id,
        "c": store.submit("learn", "{}", {}, labels=Labels(None, ("night",)))[0].id,
        "d": store.submit("solve", "{}", {})[0].id,
    }
    # Outcomes as the workers record them: a's result was infeasible, b solved, c failed; d stays queued.
    assert [finish_one(store, *ending) for ending in (("succeeded", "infeasible"), ("succeeded", "solved"), ("failed", None))] == \
        [labelled["a"], labelled["b"], labelled["c"]]
    job = store.get(labelled["b"])
    assert (job.name, job.tags, job.outcome) == ("dock", ["r1"], "solved"), "a tag given twice is kept once"
    assert store.get(labelled["c"]).outcome == "failed", "a failed job's outcome is failed without being told"
    assert store.get(labelled["d"]).outcome is None

    def listed(**filters) -> set[str]:
        return {name for name, job_id in labelled.items() if job_id in {j.id for j in store.page(limit=100, **filters).data}}

    assert listed() == set("abcd")
    assert listed(name="dock") == {"a", "b"}
    assert listed(tag="night") == {"a", "c"} and listed(tag="r1") == {"a", "b"} and listed(tag="nothing") == set()
    assert listed(outcome="solved") == {"b"} and listed(outcome="infeasible") == {"a"} and listed(outcome="failed") == {"c"}
    assert listed(name="dock", tag="night") == {"a"} and listed(tag="night", kind="solve") == {"a"}
    assert listed(status="queued", tag="night") == set()
    first = store.page(tag="r1", limit=1)
    assert [j.id for j in first.data] == [labelled["b"]] and first.next_cursor is not None
    assert [j.id for j in store.page(tag="r1", limit=1, cursor=first.next_cursor).data] == [labelled["a"]]


def test_failures_by_timeout_crash_or_restart_carry_the_failed_outcome(store):
    queue(store, 2)
    problem = {"title": "Job timed out", "status": 504, "detail": "over"}
    timed_out = store.claim("w1")
    assert store.fail(timed_out.claim, problem)
    crashed = store.claim("w2")
    assert store.release(crashed.claim, max_attempts=1, problem=problem) == "failed"
    assert {store.get(run.id).outcome for run in (timed_out, crashed)} == {"failed"}


def test_deleting_a_job_deletes_its_tags_and_idempotency_key(store):
    job, _ = store.submit("solve", "{}", {}, idempotency_key="k", fingerprint="f", labels=Labels("x", ("t",)))
    store.cancel(job.id)
    assert store.delete(job.id)
    assert store.page(tag="t").data == []
    again, created = store.submit("solve", "{}", {}, idempotency_key="k", fingerprint="other")
    assert created and again.id != job.id, "the key went with its job"


def test_two_processes_claiming_at_once_never_take_the_same_job_and_respect_the_big_lane(url):
    """Two stores on one database stand for two worker machines: each claim is exclusive, and no more
    than ``big_slots`` big jobs ever run, however the claims interleave."""
    stores = [JobStore(url, synchronous="NORMAL") for _ in range(2)]
    lanes = Lanes(big_cost=100, big_slots=2)
    try:
        ids = {stores[0].submit("solve", "{}", {}, cost=1000 if i % 3 == 0 else 1)[0].id for i in range(60)}
        claimed: list[tuple[str, bool]] = []
        errors: list[BaseException] = []
        big_running_max = [0]
        lock = threading.Lock()

        def work(store: JobStore, name: str) -> None:
            try:
                while (run := store.claim(name, lanes)) is not None:
                    with lock:
                        claimed.append((run.id, run.cost >= 100))
                    # Any committed snapshot must hold at most big_slots running big jobs.
                    running_big = [j for j in store.page(status="running", limit=1000).data if j.cost >= 100]
                    with lock:
                        big_running_max[0] = max(big_running_max[0], len(running_big))
                    assert store.finish(run.claim, "succeeded", "ok", result="{}", outcome="solved")
            except BaseException as error:  # surfaced below, in the test's thread
                errors.append(error)

        threads = [threading.Thread(target=work, args=(store, f"m{i}.{t}")) for i, store in enumerate(stores) for t in range(3)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert not errors, errors
        assert sorted(job_id for job_id, _ in claimed) == sorted(ids), "each job claimed exactly once"
        assert big_running_max[0] <= lanes.big_slots
    finally:
        for store in stores:
            store.close()


def test_the_migrations_build_exactly_the_tables_the_store_queries(url):
    """Alembic's own comparison of the migrated database with service/storage/tables.py: a table, column,
    index or key that a migration forgot (or added) is a difference."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from service.storage.engine import open_engine
    from service.storage.tables import metadata

    engine = open_engine(url)
    try:
        migrate.upgrade(engine)
        with engine.connect() as connection:
            differences = compare_metadata(MigrationContext.configure(connection), metadata)
    finally:
        engine.dispose()
    assert differences == []
