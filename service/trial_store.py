"""The job store's side of shared experiment trials: open a run's trials, claim one under a lease, renew
it, store its row, and count where the run stands.

A trial is claimed as a job is: while pending, or while running under a lease not renewed since
``stale_before`` (its worker vanished) with fewer than ``max_attempts`` claims, and only while its job
is running (a cancelled or finished job's trials are left alone). A claim is fenced on its token, so a
trial taken over from a worker that was only slow is stored once.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass

import sqlalchemy as sa

from core.experiments.trials import Trial
from service.storage.tables import experiment_trials, experiment_work, jobs
from service.store import JobStore

_T = experiment_trials.c


@dataclass(frozen=True)
class Work:
    """What a run's trials call: ``function`` (module:qualname) on ``config`` (JSON of ``config_type``)."""

    function: str
    config_type: str
    config: str


@dataclass(frozen=True)
class ClaimedTrial:
    job_id: str
    index: int
    trial: Trial
    claim: str


@dataclass(frozen=True)
class TrialCounts:
    total: int
    done: int
    pending: int
    running: int
    errors: list[tuple[int, str]]  # (index, what it raised)
    lost: list[int]  # running under a lapsed lease, with no claims left: its worker died each time
    stale: int  # running under a lapsed lease (the lost among them)
    dropped: int  # left unrun by a run that stopped early

    @property
    def settled(self) -> bool:
        """Nothing left to run or wait for."""
        return self.pending == 0 and self.running == len(self.lost)

    @property
    def settled_when_stopping(self) -> bool:
        """Nothing still being run by a live worker (what is pending is left unrun)."""
        return self.running == self.stale


class TrialStore:
    def __init__(self, store: JobStore) -> None:
        self.store = store

    def open(self, job_id: str, work: Work, trials: Sequence[Trial]) -> int:
        """Open a run's trials; returns how many are already done. The same work on a job that has its
        trials (a run taken over, or one that resumes) keeps the trials done; other work replaces them."""
        with self.store.transaction() as db:
            known = db.execute(sa.select(experiment_work.c.function, experiment_work.c.config_type, experiment_work.c.config)
                               .where(experiment_work.c.job_id == job_id)).first()
            if known is not None and Work(*known) == work and self._count(db, job_id) == len(trials):
                db.execute(experiment_trials.update().where(_T.job_id == job_id, _T.status == "dropped").values(status="pending"))
                return int(db.execute(sa.select(sa.func.count()).where(_T.job_id == job_id, _T.status == "done")).scalar_one())
            db.execute(experiment_work.delete().where(experiment_work.c.job_id == job_id))
            db.execute(experiment_work.insert().values(job_id=job_id, function=work.function, config_type=work.config_type,
                                                      config=work.config))
            if trials:
                db.execute(experiment_trials.insert(), [
                    {"job_id": job_id, "trial_index": index, "level": trial.level, "repetition": trial.repetition,
                     "seed": trial.seed, "status": "pending"} for index, trial in enumerate(trials)])
        return 0

    @staticmethod
    def _count(db: sa.Connection, job_id: str) -> int:
        return int(db.execute(sa.select(sa.func.count()).where(_T.job_id == job_id)).scalar_one())

    def work(self, job_id: str) -> Work | None:
        with self.store.reading() as db:
            row = db.execute(sa.select(experiment_work.c.function, experiment_work.c.config_type, experiment_work.c.config)
                             .where(experiment_work.c.job_id == job_id)).first()
        return None if row is None else Work(*row)

    def claim(self, worker: str, *, stale_before: float, max_attempts: int, job_id: str | None = None) -> ClaimedTrial | None:
        """The next trial to run, of ``job_id`` or of any running job; None when there is none."""
        token = f"{worker}:{uuid.uuid4().hex[:12]}"
        taken_over = sa.and_(_T.status == "running", _T.heartbeat_at < stale_before, _T.attempts < max_attempts)
        claimable = sa.and_(sa.or_(_T.status == "pending", taken_over),
                            _T.job_id.in_(sa.select(jobs.c.id).where(jobs.c.status == "running")))
        if job_id is not None:
            claimable = sa.and_(claimable, _T.job_id == job_id)
        with self.store.transaction() as db:
            row = db.execute(sa.select(_T.job_id, _T.trial_index, _T.level, _T.repetition, _T.seed).where(claimable)
                             .order_by(_T.trial_index).limit(1).with_for_update(skip_locked=True, of=experiment_trials)).first()
            if row is None:
                return None
            db.execute(experiment_trials.update().where(_T.job_id == row[0], _T.trial_index == row[1])
                       .values(status="running", claim=token, heartbeat_at=time.time(), attempts=_T.attempts + 1))
        return ClaimedTrial(row[0], row[1], Trial(row[2], row[3], row[4]), token)

    def heartbeat(self, claimed: Sequence[ClaimedTrial]) -> None:
        """Renew the leases of these claimed trials (each found by its key, so the write lock is held briefly)."""
        if claimed:
            with self.store.transaction() as db:
                for trial in claimed:
                    db.execute(experiment_trials.update()
                               .where(_T.job_id == trial.job_id, _T.trial_index == trial.index, _T.claim == trial.claim,
                                      _T.status == "running")
                               .values(heartbeat_at=time.time()))

    def finish(self, claimed: ClaimedTrial, row_json: str, *, error: bool = False) -> bool:
        """Store a trial's row (or, with ``error``, what it raised); False if the trial is no longer this claim's."""
        with self.store.transaction() as db:
            return db.execute(experiment_trials.update()
                              .where(_T.job_id == claimed.job_id, _T.trial_index == claimed.index, _T.claim == claimed.claim,
                                     _T.status == "running")
                              .values(status="error" if error else "done", row=row_json)).rowcount == 1

    def counts(self, job_id: str, *, stale_before: float, max_attempts: int) -> TrialCounts:
        with self.store.reading() as db:
            by_status = dict(db.execute(sa.select(_T.status, sa.func.count()).where(_T.job_id == job_id).group_by(_T.status)).all())
            errors = db.execute(sa.select(_T.trial_index, _T.row).where(_T.job_id == job_id, _T.status == "error")
                                .order_by(_T.trial_index)).all()
            stale = db.execute(sa.select(_T.trial_index, _T.attempts).where(_T.job_id == job_id, _T.status == "running",
                                                                            _T.heartbeat_at < stale_before)).all()
        return TrialCounts(total=sum(by_status.values()), done=by_status.get("done", 0), pending=by_status.get("pending", 0),
                           running=by_status.get("running", 0), errors=[(i, text or "") for i, text in errors],
                           lost=[index for index, attempts in stale if attempts >= max_attempts], stale=len(stale),
                           dropped=by_status.get("dropped", 0))

    def rows(self, job_id: str) -> list[str]:
        """The done trials' rows (JSON), in trial order."""
        with self.store.reading() as db:
            return list(db.execute(sa.select(_T.row).where(_T.job_id == job_id, _T.status == "done").order_by(_T.trial_index)).scalars())

    def drop_pending(self, job_id: str, job_claim: str) -> None:
        """A run that stops early: its trials not yet started are left unrun (reopened if the same run resumes).
        Fenced on the job's claim: a run superseded by another (its lease lapsed) leaves the new run's trials alone."""
        ours = sa.exists().where(jobs.c.id == job_id, jobs.c.claim == job_claim)
        with self.store.transaction() as db:
            db.execute(experiment_trials.update().where(_T.job_id == job_id, _T.status == "pending", ours).values(status="dropped"))

    def reopen_dropped(self, job_id: str) -> None:
        """Trials another run left unrun, for this run to finish."""
        with self.store.transaction() as db:
            db.execute(experiment_trials.update().where(_T.job_id == job_id, _T.status == "dropped").values(status="pending"))

    def has_open(self) -> bool:
        """Whether a running job has a trial waiting for a worker: a read, for idle workers' polls."""
        with self.store.reading() as db:
            return db.execute(sa.select(_T.trial_index).where(
                _T.status == "pending", _T.job_id.in_(sa.select(jobs.c.id).where(jobs.c.status == "running"))).limit(1)).first() is not None
