"""Jobs, results, recordings' sources and idempotency keys in one database, shared by API and workers.

The database is the only truth: SQLite (WAL, under the data directory) by default, or PostgreSQL
(``KEEPOUT_DATABASE_URL``) so that several API processes and workers on other machines share it; one
SQLAlchemy Core layer speaks to both (``service.storage``). A running job carries the ``claim`` token
of the worker run that owns it; every write a worker makes is fenced on that token and on
``status='running'``, so a job cancelled, re-queued or timed out meanwhile can never be overwritten by
a late worker. Every database error leaves the store as a ``StorageError``.

On PostgreSQL, where claims and submissions from several processes interleave under READ COMMITTED,
a claim and a batch of submissions each take a transaction-scoped advisory lock first: the count of
running big jobs (lanes) and of a client's active jobs is then read and acted on atomically, as
SQLite's single writer gives for free.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine, Row

from schemas import Job, JobKind, JobLinks, JobPage, JobStatus
from schemas.job import JobOutcome
from service.problems import failure_message
from service.storage import migrate
from service.storage.engine import IMMEDIATE, Synchronous, open_engine, sqlite_url
from service.storage.errors import StorageError
from service.storage.tables import artifacts, idempotency, job_tags, jobs

__all__ = ["StorageError"]  # re-exported: what callers catch

JOBS_PATH = "/v1/jobs"
ACTIVE: tuple[JobStatus, ...] = ("queued", "running")
TERMINAL: tuple[JobStatus, ...] = ("succeeded", "failed", "cancelled")
# A cursor is a job's seq (a non-negative 64-bit integer, below 2**63) as 16 hex digits: the pattern
# states exactly which cursors are accepted, so the OpenAPI document can say it.
CURSOR_PATTERN = "^[0-7][0-9a-f]{15}$"
_CURSOR = re.compile(CURSOR_PATTERN)
# pg_advisory_xact_lock keys (fixed 64-bit numbers no other code of the database uses).
_CLAIM_LOCK_KEY = 0x6B65_6570_6F75_7402
_SUBMIT_LOCK_KEY = 0x6B65_6570_6F75_7403

_JOB_COLUMNS = (jobs.c.id, jobs.c.kind, jobs.c.status, jobs.c.progress, jobs.c.message, jobs.c.created_at,
                jobs.c.started_at, jobs.c.finished_at, jobs.c.cost, jobs.c.name, jobs.c.tags, jobs.c.outcome, jobs.c.artifacts)
_N_JOB_COLUMNS = len(_JOB_COLUMNS)
_RUNNING = jobs.c.status == "running"
_log = logging.getLogger("keepout.store")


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
class Labels:
    """What a person finds a job by: an optional name and tags, given at submission."""

    name: str | None = None
    tags: tuple[str, ...] = field(default_factory=tuple)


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
class Artifact:
    """A file an experiment job produced (CSV, PNG, JSON, a recording), stored with the job."""

    name: str
    media_type: str
    content: bytes


@dataclass(frozen=True)
class StoredArtifact:
    """What GET .../artifacts/{name} needs: the job, and the artifact (None when the job has none of that name)."""

    job: Job
    name: str
    artifact: Artifact | None


@dataclass(frozen=True)
class Cancelled:
    job: Job
    previous: JobStatus
    claim: str | None


def _datetime(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, tz=UTC)


def _job(row: Row | tuple) -> Job:
    job_id = row[0]
    base = f"{JOBS_PATH}/{job_id}"
    return Job(
        id=job_id, kind=row[1], status=row[2], progress=row[3], message=row[4],
        created_at=_datetime(row[5]), started_at=_datetime(row[6]), finished_at=_datetime(row[7]), cost=row[8],
        name=row[9], tags=json.loads(row[10]) if row[10] else [], outcome=row[11],
        links=JobLinks(self=base, result=f"{base}/result", recording=f"{base}/recording.rrd",
                       artifacts={name: f"{base}/artifacts/{name}" for name in json.loads(row[12])} if row[12] else None),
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


def _requeue(db: Connection, where: sa.ColumnElement[bool], message: str) -> int:
    """Queue running jobs again (``where`` picks them): unclaimed, not started, no progress."""
    return db.execute(jobs.update().where(_RUNNING, where).values(
        status="queued", claim=None, started_at=None, progress=0, message=message, heartbeat_at=None,
        published_at=None)).rowcount


def _fail(db: Connection, where: sa.ColumnElement[bool], problem: dict[str, Any]) -> int:
    """Fail running jobs (``where`` picks them) with ``problem``."""
    return db.execute(jobs.update().where(_RUNNING, where).values(
        status="failed", outcome="failed", finished_at=time.time(), message=failure_message(problem),
        problem=json.dumps(problem))).rowcount


def _insert_artifacts(db: Connection, job_id: str, files: list[Artifact]) -> None:
    db.execute(artifacts.insert(), [{"job_id": job_id, "name": f.name, "media_type": f.media_type, "content": f.content}
                                    for f in files])
    db.execute(jobs.update().where(jobs.c.id == job_id).values(artifacts=json.dumps([f.name for f in files])))


def _advisory_lock(db: Connection, key: int) -> None:
    if db.dialect.name == "postgresql":
        db.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"), {"key": key})


# What a claim returns of the job it took: the ClaimedJob's fields, in _claimed's order.
_CLAIMED_COLUMNS = (jobs.c.id, jobs.c.kind, jobs.c.request, jobs.c.options, jobs.c.cost, jobs.c.created_at)


def _claimed(row: Row | None, token: str) -> ClaimedJob | None:
    if row is None:
        return None
    return ClaimedJob(id=row[0], kind=row[1], request=row[2], options=json.loads(row[3]), claim=token,
                      cost=row[4], created_at=row[5])


class JobStore:
    """One instance per process, safe to share between its threads (the engine pools connections).

    ``location`` is a database URL (``sqlite:///…``, ``postgresql://…``) or the path of a SQLite file.
    The schema is migrated to the current revision on opening unless ``migrate`` is False (workers
    open a store their API has already migrated).
    """

    def __init__(self, location: str | Path, *, synchronous: Synchronous = "FULL", migrate_schema: bool = True) -> None:
        if isinstance(location, Path):
            location = sqlite_url(location)
        database = sa.make_url(location).database
        if location.startswith("sqlite") and database and database != ":memory:":
            Path(database).parent.mkdir(parents=True, exist_ok=True)
        self.url = location
        self.engine: Engine = open_engine(location, synchronous=synchronous)
        self.postgres = self.engine.dialect.name == "postgresql"
        if migrate_schema:
            migrate.upgrade(self.engine)
        self._writer = self.engine.execution_options(**{IMMEDIATE: True})
        self._committer = _GroupCommitter(self)
        # Called by the submission writer with the jobs a batch created, once it has committed: where a
        # broker backend publishes them (after the commit, so no message names a job that is not stored).
        self.on_queued: Callable[[list[Job]], None] | None = None

    def _transaction(self) -> Any:
        """A write transaction (on SQLite, BEGIN IMMEDIATE: the write lock up front)."""
        return self._writer.begin()

    def _read(self) -> Any:
        return self.engine.connect()

    # The store's companions on the same database (service.trial_store) write and read through these.
    def transaction(self) -> Any:
        return self._transaction()

    def reading(self) -> Any:
        return self._read()

    def close(self) -> None:
        self.engine.dispose()

    # --- the API side -------------------------------------------------------------------------

    def submit(self, kind: JobKind, request: str, options: dict[str, Any], *,
               idempotency_key: str | None = None, fingerprint: str | None = None,
               cost: int = 0, client: str | None = None, max_active: int = 0,
               labels: Labels | None = None) -> tuple[Job, bool]:
        """Queue a job; with a key already used, return its job instead. Returns (job, created).

        With ``max_active``, a ``client`` that already has that many queued or running jobs gets
        TooManyActiveJobs (a retry of an accepted job is still answered). Concurrent submissions
        share one transaction, so one commit (one fsync under FULL) serves many.
        """
        return self.submit_future(kind, request, options, idempotency_key=idempotency_key, fingerprint=fingerprint,
                                  cost=cost, client=client, max_active=max_active, labels=labels).result()

    def submit_future(self, kind: JobKind, request: str, options: dict[str, Any], *,
                      idempotency_key: str | None = None, fingerprint: str | None = None,
                      cost: int = 0, client: str | None = None, max_active: int = 0,
                      labels: Labels | None = None) -> Future:
        """``submit`` without waiting: a future of its (job, created), set once the batch has committed."""
        return self._committer.submit(_Submission(kind, request, options, idempotency_key, fingerprint,
                                                  cost, client, max_active, labels or Labels()))

    @classmethod
    def _insert(cls, db: Connection, item: _Submission) -> tuple[Job, bool]:
        if item.key is not None:
            row = db.execute(sa.select(idempotency.c.fingerprint, idempotency.c.job_id)
                             .where(idempotency.c.key == item.key)).first()
            if row is not None:
                if row[0] != item.fingerprint:
                    raise IdempotencyMismatch(item.key, row[1])
                return cls._job_in(db, row[1]), False
        if item.max_active and item.client is not None:
            # In the batch's transaction: submissions batched together count each other.
            active = db.execute(sa.select(sa.func.count()).select_from(jobs)
                                .where(jobs.c.client == item.client, jobs.c.status.in_(ACTIVE))).scalar_one()
            if active >= item.max_active:
                raise TooManyActiveJobs(active, item.max_active)
        job_id, now = str(uuid.uuid4()), time.time()
        tags = list(dict.fromkeys(item.labels.tags))  # in the order given, each once
        db.execute(jobs.insert().values(
            id=job_id, kind=item.kind, status="queued", created_at=now, request=item.request,
            options=json.dumps(item.options), cost=item.cost, client=item.client,
            name=item.labels.name, tags=json.dumps(tags)))
        if tags:
            db.execute(job_tags.insert(), [{"job_id": job_id, "tag": tag} for tag in tags])
        if item.key is not None:
            db.execute(idempotency.insert().values(key=item.key, fingerprint=item.fingerprint, job_id=job_id, created_at=now))
        return cls._job_in(db, job_id), True

    def get(self, job_id: str) -> Job | None:
        with self._read() as db:
            return self._get(db, job_id)

    @classmethod
    def _job_in(cls, db: Connection, job_id: str) -> Job:
        """A job this transaction has just written or found: it exists."""
        job = cls._get(db, job_id)
        assert job is not None, job_id
        return job

    @staticmethod
    def _get(db: Connection, job_id: str) -> Job | None:
        row = db.execute(sa.select(*_JOB_COLUMNS).where(jobs.c.id == job_id)).first()
        return None if row is None else _job(row)

    def page(self, *, status: JobStatus | None = None, kind: JobKind | None = None, name: str | None = None,
             tag: str | None = None, outcome: JobOutcome | None = None,
             limit: int = 50, cursor: str | None = None) -> JobPage:
        """Newest first, filtered by every criterion given. ``cursor`` is the ``next_cursor`` of the
        previous page (InvalidCursor if forged)."""
        query = sa.select(*_JOB_COLUMNS, jobs.c.seq)
        if status is not None:
            query = query.where(jobs.c.status == status)
        if kind is not None:
            query = query.where(jobs.c.kind == kind)
        if name is not None:
            query = query.where(jobs.c.name == name)
        if outcome is not None:
            query = query.where(jobs.c.outcome == outcome)
        if tag is not None:
            query = query.where(sa.exists().where(job_tags.c.job_id == jobs.c.id, job_tags.c.tag == tag))
        if cursor is not None:
            query = query.where(jobs.c.seq < decode_cursor(cursor))
        with self._read() as db:
            rows = db.execute(query.order_by(jobs.c.seq.desc()).limit(limit + 1)).all()
        more = len(rows) > limit
        rows = rows[:limit]
        return JobPage(data=[_job(row) for row in rows], next_cursor=encode_cursor(rows[-1][-1]) if more else None)

    def outcome(self, job_id: str) -> StoredOutcome | None:
        with self._read() as db:
            row = db.execute(sa.select(*_JOB_COLUMNS, jobs.c.result, jobs.c.problem).where(jobs.c.id == job_id)).first()
        return None if row is None else StoredOutcome(_job(row), *row[_N_JOB_COLUMNS:])

    def recording_of(self, job_id: str) -> StoredRecording | None:
        with self._read() as db:
            row = db.execute(sa.select(*_JOB_COLUMNS, jobs.c.request, jobs.c.result).where(jobs.c.id == job_id)).first()
        return None if row is None else StoredRecording(_job(row), *row[_N_JOB_COLUMNS:])

    def artifact(self, job_id: str, name: str) -> StoredArtifact | None:
        """The job and its artifact ``name`` in one query; None if there is no such job."""
        joined = jobs.outerjoin(artifacts, sa.and_(artifacts.c.job_id == jobs.c.id, artifacts.c.name == name))
        query = sa.select(*_JOB_COLUMNS, artifacts.c.media_type, artifacts.c.content).select_from(joined).where(jobs.c.id == job_id)
        with self._read() as db:
            row = db.execute(query).first()
        if row is None:
            return None
        media_type, content = row[_N_JOB_COLUMNS:]
        return StoredArtifact(_job(row), name, None if media_type is None else Artifact(name, media_type, bytes(content)))

    def cancel(self, job_id: str) -> Cancelled | None:
        """Queued or running -> cancelled at once. None if there is no such job."""
        with self._transaction() as db:
            # FOR UPDATE (PostgreSQL): a worker finishing the run meanwhile waits for this decision.
            row = db.execute(sa.select(jobs.c.status, jobs.c.claim).where(jobs.c.id == job_id).with_for_update()).first()
            if row is None:
                return None
            if row[0] in ACTIVE:
                db.execute(jobs.update().where(jobs.c.id == job_id, jobs.c.status.in_(ACTIVE))
                           .values(status="cancelled", finished_at=time.time(), message="cancelled by request"))
            return Cancelled(job=self._job_in(db, job_id), previous=row[0], claim=row[1])

    def is_cancelled(self, job_id: str) -> bool:
        """Whether the job was cancelled (or deleted): what a run checks between its steps."""
        with self._read() as db:
            status = db.execute(sa.select(jobs.c.status).where(jobs.c.id == job_id)).scalar()
        return status in (None, "cancelled")

    def delete(self, job_id: str) -> bool:
        """Remove a job with its result, tags and idempotency keys; False if there was none."""
        with self._transaction() as db:
            return db.execute(jobs.delete().where(jobs.c.id == job_id).returning(jobs.c.id)).first() is not None

    def counts(self) -> dict[tuple[str, str], int]:
        with self._read() as db:
            rows = db.execute(sa.select(jobs.c.kind, jobs.c.status, sa.func.count()).group_by(jobs.c.kind, jobs.c.status)).all()
        return {(kind, status): count for kind, status, count in rows}

    def ping(self) -> None:
        with self._read() as db:
            db.execute(sa.select(jobs.c.seq).limit(1)).all()

    # --- the worker side ----------------------------------------------------------------------

    def claim(self, worker: str, lanes: Lanes | None = None) -> ClaimedJob | None:
        """Take the oldest queued job this worker may run (see Lanes), or None."""
        with self._transaction() as db:
            return self._claim(db, worker, lanes)

    @staticmethod
    def _claim(db: Connection, worker: str, lanes: Lanes | None) -> ClaimedJob | None:
        _advisory_lock(db, _CLAIM_LOCK_KEY)
        token = f"{worker}:{uuid.uuid4().hex[:12]}"
        oldest = sa.select(jobs.c.seq).where(jobs.c.status == "queued")
        if lanes is not None:
            running_big = (sa.select(sa.func.count()).select_from(jobs)
                           .where(_RUNNING, jobs.c.cost >= lanes.big_cost).scalar_subquery())
            oldest = oldest.where(sa.or_(jobs.c.cost < lanes.big_cost, running_big < lanes.big_slots))
        # One statement, so the count of running big jobs and the claim are one atomic write.
        row = db.execute(
            jobs.update()
            .where(jobs.c.seq == oldest.order_by(jobs.c.seq).limit(1).scalar_subquery(), jobs.c.status == "queued")
            .values(status="running", started_at=time.time(), claim=token, attempts=jobs.c.attempts + 1,
                    progress=0, message="running")
            .returning(*_CLAIMED_COLUMNS)
        ).first()
        return _claimed(row, token)

    def report_progress(self, claim: str, fraction: float, message: str) -> bool:
        with self._transaction() as db:
            return db.execute(jobs.update().where(jobs.c.claim == claim, _RUNNING)
                              .values(progress=min(max(fraction, 0.0), 1.0), message=message)).rowcount == 1

    def finish(self, claim: str, status: JobStatus, message: str, *, result: str | None = None,
               problem: dict[str, Any] | None = None, outcome: JobOutcome | None = None,
               artifacts: list[Artifact] | None = None) -> bool:
        """Record the end of a run (with an experiment's ``artifacts``); False when the job is no longer
        this run's (cancelled meanwhile)."""
        with self._transaction() as db:
            return self._finish(db, claim, status, message, result, problem, outcome, artifacts)

    def finish_and_claim(self, claim: str, status: JobStatus, message: str, *, worker: str, lanes: Lanes | None,
                         result: str | None = None, problem: dict[str, Any] | None = None,
                         outcome: JobOutcome | None = None, artifacts: list[Artifact] | None = None) -> tuple[bool, ClaimedJob | None]:
        """``finish`` this run and ``claim`` the worker's next job in one transaction: one commit per job, not two."""
        with self._transaction() as db:
            stored = self._finish(db, claim, status, message, result, problem, outcome, artifacts)
            return stored, self._claim(db, worker, lanes)

    @staticmethod
    def _finish(db: Connection, claim: str, status: JobStatus, message: str, result: str | None,
                problem: dict[str, Any] | None, outcome: JobOutcome | None, files: list[Artifact] | None = None) -> bool:
        if outcome is None and status == "failed":
            outcome = "failed"
        row = db.execute(jobs.update().where(jobs.c.claim == claim, _RUNNING).values(
            status=status, progress=1, message=message, finished_at=time.time(), result=result,
            problem=None if problem is None else json.dumps(problem), outcome=outcome).returning(jobs.c.id)).first()
        if row is not None and files:
            _insert_artifacts(db, row[0], files)
        return row is not None

    def keep_cancelled_run(self, claim: str, message: str, *, result: str, artifacts: list[Artifact]) -> bool:
        """Store what a cancelled experiment run did before it stopped (its trials done): the job stays
        cancelled and serves them. False when the job is no longer this run's cancelled job (deleted,
        failed by a timeout, or kept already)."""
        with self._transaction() as db:
            row = db.execute(jobs.update().where(jobs.c.claim == claim, jobs.c.status == "cancelled", jobs.c.result.is_(None))
                             .values(message=message, result=result).returning(jobs.c.id)).first()
            if row is not None and artifacts:
                _insert_artifacts(db, row[0], artifacts)
            return row is not None

    # --- the supervisor side ------------------------------------------------------------------

    def running_claims(self, worker: str) -> list[str]:
        return [claim for claim, _ in self.running_jobs(worker)]

    def running_jobs(self, worker: str) -> list[tuple[str, str]]:
        """(claim, job id) of the runs ``worker`` holds."""
        with self._read() as db:
            rows = db.execute(sa.select(jobs.c.claim, jobs.c.id)
                              .where(_RUNNING, jobs.c.claim.startswith(worker + ":", autoescape=True))).all()
        return [(row[0], row[1]) for row in rows]

    def release(self, claim: str, *, max_attempts: int, problem: dict[str, Any], count_attempt: bool = True) -> JobStatus | None:
        """A run ended without finishing (its worker died): queue it again, or fail it after max_attempts."""
        with self._transaction() as db:
            row = db.execute(sa.select(jobs.c.id, jobs.c.attempts).where(jobs.c.claim == claim, _RUNNING)
                             .with_for_update()).first()
            if row is None:
                return None
            job_id, attempts = row
            if not count_attempt:
                db.execute(jobs.update().where(jobs.c.id == job_id).values(attempts=jobs.c.attempts - 1))
                attempts -= 1
            if attempts < max_attempts:
                _requeue(db, jobs.c.id == job_id, "re-queued: its worker stopped")
                return "queued"
            _fail(db, jobs.c.id == job_id, problem)
            return "failed"

    def fail(self, claim: str, problem: dict[str, Any]) -> bool:
        """Fail this run's job; False when the job is no longer this run's (finished or cancelled meanwhile)."""
        with self._transaction() as db:
            return _fail(db, jobs.c.claim == claim, problem) == 1

    def requeue_interrupted(self, *, max_attempts: int, problem: dict[str, Any], boot: str | None = None) -> tuple[int, int]:
        """At start-up no run of an earlier boot can be alive (one server per data directory): every
        'running' job not claimed by this ``boot`` was cut short.

        A graceful stop has already re-queued its runs uncounted, so what is left was stopped by a kill
        of the whole server. Such a run counts as an attempt: a job that takes the server down with it
        runs again until ``max_attempts``, then fails with ``problem``. Returns (re-queued, failed).
        """
        where: sa.ColumnElement[bool] = sa.true()
        if boot is not None:
            where = sa.or_(jobs.c.claim.is_(None), sa.not_(jobs.c.claim.startswith(boot, autoescape=True)))
        with self._transaction() as db:
            requeued = _requeue(db, sa.and_(jobs.c.attempts < max_attempts, where), "re-queued after a restart")
            failed = _fail(db, where, problem)
        return requeued, failed

    def has_queued(self) -> bool:
        """Whether any job is queued: a read, so idle workers poll without taking the write lock."""
        with self._read() as db:
            return db.execute(sa.select(jobs.c.seq).where(jobs.c.status == "queued").limit(1)).first() is not None

    # --- the broker backend (service.queue): workers claim the job their message names -----------

    def claim_job(self, job_id: str, worker: str, *, stale_before: float | None = None,
                  max_attempts: int | None = None) -> ClaimedJob | None:
        """Claim the job a delivered message names: if it is queued, or (with ``stale_before``) running
        under a lease not renewed since then, with fewer than ``max_attempts`` runs (its worker vanished:
        this run takes over). None otherwise: finished, cancelled, or running under a live lease (a
        duplicate message), so a message delivered twice runs the job once."""
        token = f"{worker}:{uuid.uuid4().hex[:12]}"
        now = time.time()
        claimable: sa.ColumnElement[bool] = jobs.c.status == "queued"
        if stale_before is not None:
            taken_over = sa.and_(_RUNNING, jobs.c.heartbeat_at < stale_before)
            if max_attempts is not None:
                taken_over = sa.and_(taken_over, jobs.c.attempts < max_attempts)
            claimable = sa.or_(claimable, taken_over)
        with self._transaction() as db:
            row = db.execute(
                jobs.update().where(jobs.c.id == job_id, claimable)
                .values(status="running", started_at=now, heartbeat_at=now, claim=token, attempts=jobs.c.attempts + 1,
                        progress=0, message="running")
                .returning(*_CLAIMED_COLUMNS)
            ).first()
        return _claimed(row, token)

    def job_of_claim(self, claim: str) -> str | None:
        with self._read() as db:
            return db.execute(sa.select(jobs.c.id).where(jobs.c.claim == claim)).scalar()

    def heartbeat(self, claim: str) -> bool:
        """Renew a run's lease; False when the job is no longer this run's (cancelled, timed out, re-queued)."""
        with self._transaction() as db:
            return db.execute(jobs.update().where(jobs.c.claim == claim, _RUNNING)
                              .values(heartbeat_at=time.time())).rowcount == 1

    def mark_published(self, job_ids: list[str]) -> None:
        if job_ids:
            with self._transaction() as db:
                db.execute(jobs.update().where(jobs.c.id.in_(job_ids), jobs.c.status == "queued")
                           .values(published_at=time.time()))

    def to_publish(self, *, unpublished_before: float, published_before: float, limit: int = 1000) -> list[tuple[str, int]]:
        """(id, cost) of queued jobs whose message may be lost: never published (and older than
        ``unpublished_before``, so a publish in flight is not repeated), or last published before
        ``published_before``; oldest first."""
        query = (sa.select(jobs.c.id, jobs.c.cost)
                 .where(jobs.c.status == "queued",
                        sa.or_(sa.and_(jobs.c.published_at.is_(None), jobs.c.created_at < unpublished_before),
                               jobs.c.published_at < published_before))
                 .order_by(jobs.c.seq).limit(limit))
        with self._read() as db:
            return [(row[0], row[1]) for row in db.execute(query).all()]

    def requeue_stale(self, *, heartbeat_before: float, max_attempts: int, problem: dict[str, Any]) -> tuple[list[str], list[str]]:
        """Running jobs whose lease lapsed (no heartbeat since ``heartbeat_before``: the worker vanished)
        are queued again, or failed with ``problem`` after ``max_attempts``. Returns (re-queued, failed) ids."""
        stale = sa.and_(jobs.c.heartbeat_at.isnot(None), jobs.c.heartbeat_at < heartbeat_before)
        with self._transaction() as db:
            rows = db.execute(sa.select(jobs.c.id, jobs.c.attempts).where(_RUNNING, stale).with_for_update()).all()
            again = [job_id for job_id, attempts in rows if attempts < max_attempts]
            failed = [job_id for job_id, attempts in rows if attempts >= max_attempts]
            if again:
                _requeue(db, jobs.c.id.in_(again), "re-queued: its worker stopped answering")
            if failed:
                _fail(db, jobs.c.id.in_(failed), problem)
        return again, failed

    def running_since(self) -> list[tuple[str, str, int, float]]:
        """(id, claim, cost, started_at) of every running job: what the timeouts are checked against."""
        with self._read() as db:
            rows = db.execute(sa.select(jobs.c.id, jobs.c.claim, jobs.c.cost, jobs.c.started_at).where(_RUNNING)).all()
        return [(row[0], row[1], row[2], row[3]) for row in rows]

    def purge_finished_before(self, cutoff: float) -> list[str]:
        """Delete terminal jobs finished before ``cutoff`` (unix s); returns their ids."""
        with self._transaction() as db:
            rows = db.execute(jobs.delete().where(jobs.c.status.in_(TERMINAL), jobs.c.finished_at < cutoff)
                              .returning(jobs.c.id)).all()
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
    labels: Labels = field(default_factory=Labels)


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
                _advisory_lock(db, _SUBMIT_LOCK_KEY)
                for item, future in batch:
                    try:
                        # A savepoint per refusal would cost a round trip each; a refusal writes nothing.
                        outcomes.append((future, self.store._insert(db, item)))
                    except (IdempotencyMismatch, TooManyActiveJobs) as refusal:
                        outcomes.append((future, refusal))
        except Exception as error:  # the transaction rolled back: nobody's job was queued
            for _, future in batch:
                future.set_exception(error)
            return
        on_queued = self.store.on_queued
        if on_queued is not None:
            created = [outcome[0] for _, outcome in outcomes if not isinstance(outcome, BaseException) and outcome[1]]
            if created:
                try:
                    on_queued(created)
                except Exception:  # the jobs are stored: the reconciler publishes what this did not
                    _log.exception("handing %d queued job(s) to the broker failed", len(created))
        for future, outcome in outcomes:
            if isinstance(outcome, BaseException):
                future.set_exception(outcome)
            else:
                future.set_result(outcome)
