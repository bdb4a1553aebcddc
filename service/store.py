"""Jobs, results, recordings and idempotency keys in one SQLite database (WAL), shared by API and workers.

The database is the only truth. A running job carries the ``claim`` token of the worker run that
owns it; every write a worker makes is fenced on that token and on ``status='running'``, so a job
cancelled, re-queued or timed out meanwhile can never be overwritten by a late worker.
"""

from __future__ import annotations

import json
import queue
import re
import sqlite3
import threading
import time
import uuid
from concurrent.futures import Future
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from schemas import Job, JobKind, JobLinks, JobPage, JobStatus
from service.problems import failure_message

JOBS_PATH = "/v1/jobs"
ACTIVE: tuple[JobStatus, ...] = ("queued", "running")
TERMINAL: tuple[JobStatus, ...] = ("succeeded", "failed", "cancelled")
# A cursor is a job's seq (a non-negative SQLite INTEGER, below 2**63) as 16 hex digits: the pattern
# states exactly which cursors are accepted, so the OpenAPI document can say it.
CURSOR_PATTERN = "^[0-7][0-9a-f]{15}$"
_CURSOR = re.compile(CURSOR_PATTERN)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq         INTEGER PRIMARY KEY AUTOINCREMENT,
    id          TEXT NOT NULL UNIQUE,
    kind        TEXT NOT NULL,
    status      TEXT NOT NULL,
    progress    REAL NOT NULL DEFAULT 0,
    message     TEXT NOT NULL DEFAULT '',
    created_at  REAL NOT NULL,
    started_at  REAL,
    finished_at REAL,
    request     TEXT NOT NULL,
    options     TEXT NOT NULL DEFAULT '{}',
    result      TEXT,
    problem     TEXT,
    attempts    INTEGER NOT NULL DEFAULT 0,
    claim       TEXT,
    cost        INTEGER NOT NULL DEFAULT 0,
    client      TEXT
);
CREATE INDEX IF NOT EXISTS jobs_by_status ON jobs(status, seq);
CREATE INDEX IF NOT EXISTS jobs_by_kind ON jobs(kind, seq);
CREATE INDEX IF NOT EXISTS jobs_by_claim ON jobs(claim) WHERE claim IS NOT NULL;
CREATE TABLE IF NOT EXISTS idempotency (
    key         TEXT PRIMARY KEY,
    fingerprint TEXT NOT NULL,
    job_id      TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    created_at  REAL NOT NULL
);
"""
# Columns added since the first release, for databases created before them.
_ADDED_COLUMNS = {"cost": "INTEGER NOT NULL DEFAULT 0", "client": "TEXT"}
# Indexes on added columns come after the columns exist.
_INDEXES_ON_ADDED = """
CREATE INDEX IF NOT EXISTS jobs_active_by_client ON jobs(client) WHERE status IN ('queued', 'running');
"""

_JOB_COLUMNS = "id, kind, status, progress, message, created_at, started_at, finished_at, cost"
_N_JOB_COLUMNS = 9
_TERMINAL_SQL = "(" + ", ".join(f"'{status}'" for status in TERMINAL) + ")"


class TooManyActiveJobs(Exception):
    """The client already has its limit of queued and running jobs."""

    def __init__(self, active: int, limit: int) -> None:
        super().__init__(active, limit)
        self.active, self.limit = active, limit


class IdempotencyMismatch(Exception):
    """The key was first used with another request body."""

    def __init__(self, key: str, job_id: str) -> None:
        super().__init__(key, job_id)
        self.key, self.job_id = key, job_id


@dataclass(frozen=True)
class ClaimedJob:
    id: str
    kind: JobKind
    request: str
    options: dict[str, Any]
    claim: str
    cost: int = 0
    created_at: float = 0.0


@dataclass(frozen=True)
class Lanes:
    """Which queued jobs a worker may claim: a job costing ``big_cost`` or more runs only while fewer
    than ``big_slots`` such jobs run, so the remaining workers stay free for the small ones."""

    big_cost: int
    big_slots: int


@dataclass(frozen=True)
class StoredOutcome:
    """What GET .../result needs: the job and whichever document it ended with."""

    job: Job
    result: str | None
    problem: str | None

    @property
    def status(self) -> JobStatus:
        return self.job.status


@dataclass(frozen=True)
class StoredRecording:
    """What GET .../recording.rrd needs: the job, and the request and result its recording is made from."""

    job: Job
    request: str
    result: str | None


@dataclass(frozen=True)
class Cancelled:
    job: Job
    previous: JobStatus
    claim: str | None


def _datetime(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, tz=UTC)


def _job(row: tuple) -> Job:
    job_id = row[0]
    base = f"{JOBS_PATH}/{job_id}"
    return Job(
        id=job_id, kind=row[1], status=row[2], progress=row[3], message=row[4],
        created_at=_datetime(row[5]), started_at=_datetime(row[6]), finished_at=_datetime(row[7]), cost=row[8],
        links=JobLinks(self=base, result=f"{base}/result", recording=f"{base}/recording.rrd"),
    )


def encode_cursor(seq: int) -> str:
    return f"{seq:016x}"


class InvalidCursor(ValueError):
    """A ``cursor`` this store did not hand out."""


def decode_cursor(cursor: str) -> int:
    """The seq a cursor points below; InvalidCursor (a ValueError) for a cursor this store did not hand out."""
    if not _CURSOR.fullmatch(cursor):
        shown = cursor if len(cursor) <= 32 else cursor[:32] + "…"
        raise InvalidCursor(f"not a cursor returned by this API: {shown!r} (16 hex digits, the first 0-7)")
    return int(cursor, 16)


def _like_prefix(prefix: str) -> str:
    """A LIKE pattern (ESCAPE '\\') matching every string that starts with ``prefix``."""
    return prefix.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"


def _requeue(db: sqlite3.Connection, where: str, args: tuple, message: str) -> int:
    """Queue running jobs again (``where`` picks them): unclaimed, not started, no progress."""
    cursor = db.execute("UPDATE jobs SET status = 'queued', claim = NULL, started_at = NULL, progress = 0, message = ? "
                        f"WHERE status = 'running' AND {where}", (message, *args))
    return cursor.rowcount


def _fail(db: sqlite3.Connection, where: str, args: tuple, problem: dict[str, Any]) -> int:
    """Fail running jobs (``where`` picks them) with ``problem``."""
    cursor = db.execute("UPDATE jobs SET status = 'failed', finished_at = ?, message = ?, problem = ? "
                        f"WHERE status = 'running' AND {where}",
                        (time.time(), failure_message(problem), json.dumps(problem), *args))
    return cursor.rowcount


class JobStore:
    """One instance per process; each thread gets its own connection (sqlite3 objects are per thread)."""

    def __init__(self, path: Path, *, synchronous: Literal["NORMAL", "FULL"] = "FULL") -> None:
        self.path = Path(path)
        self.synchronous = synchronous
        self._local = threading.local()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        db = self._connection()
        db.executescript(_SCHEMA)
        present = {row[1] for row in db.execute("PRAGMA table_info(jobs)")}
        for name, declaration in _ADDED_COLUMNS.items():
            if name not in present:
                db.execute(f"ALTER TABLE jobs ADD COLUMN {name} {declaration}")
        db.executescript(_INDEXES_ON_ADDED)
        self._committer = _GroupCommitter(self)

    def _connection(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, isolation_level=None, timeout=30.0)
            db.execute("PRAGMA journal_mode=WAL")
            # In WAL mode NORMAL survives a killed process; FULL also survives power loss.
            db.execute(f"PRAGMA synchronous={self.synchronous}")
            db.execute("PRAGMA foreign_keys=ON")
            self._local.db = db
        return db

    def _transaction(self) -> _Transaction:
        return _Transaction(self._connection())

    def close(self) -> None:
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None

    # --- the API side -------------------------------------------------------------------------

    def submit(self, kind: JobKind, request: str, options: dict[str, Any], *,
               idempotency_key: str | None = None, fingerprint: str | None = None,
               cost: int = 0, client: str | None = None, max_active: int = 0) -> tuple[Job, bool]:
        """Queue a job; with a key already used, return its job instead. Returns (job, created).

        With ``max_active``, a ``client`` that already has that many queued or running jobs gets
        TooManyActiveJobs (a retry of an accepted job is still answered). Concurrent submissions
        share one transaction, so one commit (one fsync under FULL) serves many.
        """
        return self.submit_future(kind, request, options, idempotency_key=idempotency_key, fingerprint=fingerprint,
                                  cost=cost, client=client, max_active=max_active).result()

    def submit_future(self, kind: JobKind, request: str, options: dict[str, Any], *,
                      idempotency_key: str | None = None, fingerprint: str | None = None,
                      cost: int = 0, client: str | None = None, max_active: int = 0) -> Future:
        """``submit`` without waiting: a future of its (job, created), set once the batch has committed."""
        return self._committer.submit(_Submission(kind, request, options, idempotency_key, fingerprint,
                                                  cost, client, max_active))

    @classmethod
    def _insert(cls, db: sqlite3.Connection, item: _Submission) -> tuple[Job, bool]:
        if item.key is not None:
            row = db.execute("SELECT fingerprint, job_id FROM idempotency WHERE key = ?", (item.key,)).fetchone()
            if row is not None:
                if row[0] != item.fingerprint:
                    raise IdempotencyMismatch(item.key, row[1])
                return cls._job_in(db, row[1]), False
        if item.max_active and item.client is not None:
            # In the batch's transaction: submissions batched together count each other.
            active = db.execute("SELECT COUNT(*) FROM jobs WHERE client = ? AND status IN ('queued', 'running')",
                                (item.client,)).fetchone()[0]
            if active >= item.max_active:
                raise TooManyActiveJobs(active, item.max_active)
        job_id, now = str(uuid.uuid4()), time.time()
        db.execute(
            "INSERT INTO jobs (id, kind, status, created_at, request, options, cost, client) "
            "VALUES (?, ?, 'queued', ?, ?, ?, ?, ?)",
            (job_id, item.kind, now, item.request, json.dumps(item.options), item.cost, item.client),
        )
        if item.key is not None:
            db.execute("INSERT INTO idempotency (key, fingerprint, job_id, created_at) VALUES (?, ?, ?, ?)",
                       (item.key, item.fingerprint, job_id, now))
        return cls._job_in(db, job_id), True

    def get(self, job_id: str) -> Job | None:
        return self._get(self._connection(), job_id)

    @classmethod
    def _job_in(cls, db: sqlite3.Connection, job_id: str) -> Job:
        """A job this transaction has just written or found: it exists."""
        job = cls._get(db, job_id)
        assert job is not None, job_id
        return job

    @staticmethod
    def _get(db: sqlite3.Connection, job_id: str) -> Job | None:
        row = db.execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else _job(row)

    def page(self, *, status: JobStatus | None = None, kind: JobKind | None = None,
             limit: int = 50, cursor: str | None = None) -> JobPage:
        """Newest first. ``cursor`` is the ``next_cursor`` of the previous page (InvalidCursor if forged)."""
        where: list[str] = []
        args: list[object] = []
        if status is not None:
            where.append("status = ?")
            args.append(status)
        if kind is not None:
            where.append("kind = ?")
            args.append(kind)
        if cursor is not None:
            where.append("seq < ?")
            args.append(decode_cursor(cursor))
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        rows = self._connection().execute(
            f"SELECT {_JOB_COLUMNS}, seq FROM jobs {clause} ORDER BY seq DESC LIMIT ?", (*args, limit + 1)
        ).fetchall()
        more = len(rows) > limit
        rows = rows[:limit]
        return JobPage(data=[_job(row) for row in rows], next_cursor=encode_cursor(rows[-1][-1]) if more else None)

    def outcome(self, job_id: str) -> StoredOutcome | None:
        row = self._connection().execute(f"SELECT {_JOB_COLUMNS}, result, problem FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else StoredOutcome(_job(row), *row[_N_JOB_COLUMNS:])

    def recording_of(self, job_id: str) -> StoredRecording | None:
        row = self._connection().execute(f"SELECT {_JOB_COLUMNS}, request, result FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else StoredRecording(_job(row), *row[_N_JOB_COLUMNS:])

    def cancel(self, job_id: str) -> Cancelled | None:
        """Queued or running -> cancelled at once. None if there is no such job."""
        with self._transaction() as db:
            row = db.execute("SELECT status, claim FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None
            if row[0] in ACTIVE:
                db.execute(
                    "UPDATE jobs SET status = 'cancelled', finished_at = ?, message = 'cancelled by request' WHERE id = ?",
                    (time.time(), job_id),
                )
            return Cancelled(job=self._job_in(db, job_id), previous=row[0], claim=row[1])

    def delete(self, job_id: str) -> bool:
        """Remove a finished job with its result and idempotency keys; False if there was none."""
        with self._transaction() as db:
            return db.execute("DELETE FROM jobs WHERE id = ? RETURNING id", (job_id,)).fetchone() is not None

    def counts(self) -> dict[tuple[str, str], int]:
        rows = self._connection().execute("SELECT kind, status, COUNT(*) FROM jobs GROUP BY kind, status").fetchall()
        return {(kind, status): count for kind, status, count in rows}

    def ping(self) -> None:
        self._connection().execute("SELECT 1 FROM jobs LIMIT 1").fetchall()

    # --- the worker side ----------------------------------------------------------------------

    def claim(self, worker: str, lanes: Lanes | None = None) -> ClaimedJob | None:
        """Take the oldest queued job this worker may run (see Lanes), or None."""
        return self._claim(self._connection(), worker, lanes)

    @staticmethod
    def _claim(db: sqlite3.Connection, worker: str, lanes: Lanes | None) -> ClaimedJob | None:
        token = f"{worker}:{uuid.uuid4().hex[:12]}"
        # One statement, so the count of running big jobs and the claim are one atomic write.
        eligible = "" if lanes is None else (
            "AND (cost < :big OR (SELECT COUNT(*) FROM jobs WHERE status = 'running' AND cost >= :big) < :slots) ")
        row = db.execute(
            "UPDATE jobs SET status = 'running', started_at = :now, claim = :claim, attempts = attempts + 1, "
            "progress = 0, message = 'running' "
            f"WHERE seq = (SELECT seq FROM jobs WHERE status = 'queued' {eligible}ORDER BY seq LIMIT 1) "
            "RETURNING id, kind, request, options, cost, created_at",
            {"now": time.time(), "claim": token, "big": 0 if lanes is None else lanes.big_cost,
             "slots": 0 if lanes is None else lanes.big_slots},
        ).fetchone()
        if row is None:
            return None
        return ClaimedJob(id=row[0], kind=row[1], request=row[2], options=json.loads(row[3]), claim=token,
                          cost=row[4], created_at=row[5])

    def report_progress(self, claim: str, fraction: float, message: str) -> bool:
        cursor = self._connection().execute(
            "UPDATE jobs SET progress = ?, message = ? WHERE claim = ? AND status = 'running'",
            (min(max(fraction, 0.0), 1.0), message, claim),
        )
        return cursor.rowcount == 1

    def finish(self, claim: str, status: JobStatus, message: str, *, result: str | None = None,
               problem: dict[str, Any] | None = None) -> bool:
        """Record the end of a run; False when the job is no longer this run's (cancelled meanwhile)."""
        return self._finish(self._connection(), claim, status, message, result, problem)

    def finish_and_claim(self, claim: str, status: JobStatus, message: str, *, worker: str, lanes: Lanes | None,
                         result: str | None = None, problem: dict[str, Any] | None = None) -> tuple[bool, ClaimedJob | None]:
        """``finish`` this run and ``claim`` the worker's next job in one transaction: one commit per job, not two."""
        with self._transaction() as db:
            stored = self._finish(db, claim, status, message, result, problem)
            return stored, self._claim(db, worker, lanes)

    @staticmethod
    def _finish(db: sqlite3.Connection, claim: str, status: JobStatus, message: str, result: str | None,
                problem: dict[str, Any] | None) -> bool:
        cursor = db.execute(
            "UPDATE jobs SET status = ?, progress = 1, message = ?, finished_at = ?, result = ?, problem = ? "
            "WHERE claim = ? AND status = 'running'",
            (status, message, time.time(), result, None if problem is None else json.dumps(problem), claim),
        )
        return cursor.rowcount == 1

    # --- the supervisor side ------------------------------------------------------------------

    def running_claims(self, worker: str) -> list[str]:
        return [claim for claim, _ in self.running_jobs(worker)]

    def running_jobs(self, worker: str) -> list[tuple[str, str]]:
        """(claim, job id) of the runs ``worker`` holds."""
        rows = self._connection().execute(
            "SELECT claim, id FROM jobs WHERE status = 'running' AND claim LIKE ? ESCAPE '\\'", (_like_prefix(worker + ":"),),
        ).fetchall()
        return [(row[0], row[1]) for row in rows]

    def release(self, claim: str, *, max_attempts: int, problem: dict[str, Any], count_attempt: bool = True) -> JobStatus | None:
        """A run ended without finishing (its worker died): queue it again, or fail it after max_attempts."""
        with self._transaction() as db:
            row = db.execute("SELECT id, attempts FROM jobs WHERE claim = ? AND status = 'running'", (claim,)).fetchone()
            if row is None:
                return None
            job_id, attempts = row
            if not count_attempt:
                db.execute("UPDATE jobs SET attempts = attempts - 1 WHERE id = ?", (job_id,))
                attempts -= 1
            if attempts < max_attempts:
                _requeue(db, "id = ?", (job_id,), "re-queued: its worker stopped")
                return "queued"
            _fail(db, "id = ?", (job_id,), problem)
            return "failed"

    def fail(self, claim: str, problem: dict[str, Any]) -> bool:
        """Fail this run's job; False when the job is no longer this run's (finished or cancelled meanwhile)."""
        return _fail(self._connection(), "claim = ?", (claim,), problem) == 1

    def requeue_interrupted(self, *, max_attempts: int, problem: dict[str, Any], boot: str | None = None) -> tuple[int, int]:
        """At start-up no run of an earlier boot can be alive (one server per data directory): every
        'running' job not claimed by this ``boot`` was cut short.

        A graceful stop has already re-queued its runs uncounted, so what is left was stopped by a kill
        of the whole server. Such a run counts as an attempt: a job that takes the server down with it
        runs again until ``max_attempts``, then fails with ``problem``. Returns (re-queued, failed).
        """
        where: str = "1"
        args: tuple[str, ...] = ()
        if boot is not None:
            where, args = "(claim IS NULL OR claim NOT LIKE ? ESCAPE '\\')", (_like_prefix(boot),)
        with self._transaction() as db:
            requeued = _requeue(db, f"attempts < ? AND {where}", (max_attempts, *args), "re-queued after a restart")
            failed = _fail(db, where, args, problem)
        return requeued, failed

    def has_queued(self) -> bool:
        """Whether any job is queued: a read, so idle workers poll without taking the write lock."""
        return self._connection().execute("SELECT 1 FROM jobs WHERE status = 'queued' LIMIT 1").fetchone() is not None

    def purge_finished_before(self, cutoff: float) -> list[str]:
        """Delete terminal jobs finished before ``cutoff`` (unix s); returns their ids."""
        with self._transaction() as db:
            rows = db.execute(
                f"DELETE FROM jobs WHERE status IN {_TERMINAL_SQL} AND finished_at < ? RETURNING id",
                (cutoff,),
            ).fetchall()
        return [row[0] for row in rows]


@dataclass(frozen=True)
class _Submission:
    kind: JobKind
    request: str
    options: dict[str, Any]
    key: str | None
    fingerprint: str | None
    cost: int = 0
    client: str | None = None
    max_active: int = 0


class _GroupCommitter:
    """One writer thread inserts every pending submission in a single transaction.

    A submission blocks until its transaction has committed, so a 202 still means "durable". While
    one commit is being synced, the submissions arriving meanwhile queue up and share the next.
    """

    _MAX_BATCH = 256

    def __init__(self, store: JobStore) -> None:
        self.store = store
        self._pending: queue.SimpleQueue[tuple[_Submission, Future]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()

    def submit(self, item: _Submission) -> Future:
        if self._thread is None:
            with self._start_lock:
                if self._thread is None:
                    self._thread = threading.Thread(target=self._run, name="keepout-submit-writer", daemon=True)
                    self._thread.start()
        future: Future = Future()
        self._pending.put((item, future))
        return future

    def _run(self) -> None:
        while True:
            batch = [self._pending.get()]
            while len(batch) < self._MAX_BATCH:
                try:
                    batch.append(self._pending.get_nowait())
                except queue.Empty:
                    break
            # A submission whose request went away (its future cancelled) is not written; once running,
            # a future can no longer be cancelled, so setting its outcome below cannot fail.
            batch = [(item, future) for item, future in batch if future.set_running_or_notify_cancel()]
            if batch:
                self._commit(batch)

    def _commit(self, batch: list[tuple[_Submission, Future]]) -> None:
        outcomes: list[tuple[Future, tuple[Job, bool] | BaseException]] = []
        try:
            with self.store._transaction() as db:
                for item, future in batch:
                    try:
                        outcomes.append((future, self.store._insert(db, item)))
                    except (IdempotencyMismatch, TooManyActiveJobs) as refusal:  # writes nothing for this one
                        outcomes.append((future, refusal))
        except Exception as error:  # the transaction rolled back: nobody's job was queued
            for _, future in batch:
                future.set_exception(error)
            return
        for future, outcome in outcomes:
            if isinstance(outcome, BaseException):
                future.set_exception(outcome)
            else:
                future.set_result(outcome)


class _Transaction:
    """BEGIN IMMEDIATE takes the write lock up front, so read-then-write never deadlocks on upgrade."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self.db = db

    def __enter__(self) -> sqlite3.Connection:
        self.db.execute("BEGIN IMMEDIATE")
        return self.db

    def __exit__(self, kind: type[BaseException] | None, *_: object) -> None:
        if kind is not None:
            self.db.execute("ROLLBACK")
            return
        try:
            self.db.execute("COMMIT")
        except BaseException:
            # A failed COMMIT (disk full, I/O error, a deferred constraint) can leave the transaction
            # open; this connection is reused, so roll it back or every later BEGIN fails.
            if self.db.in_transaction:
                self.db.execute("ROLLBACK")
            raise

