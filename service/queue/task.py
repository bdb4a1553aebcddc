"""What a Celery worker process does with one message: claim the job it names, run it with a lease
renewed by heartbeats, store its outcome once.

A store is opened per worker process, on its first task: a connection pool must not cross a fork.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

from service.queue.app import TRIALS_TASK_NAME, queue_name
from service.settings import get_settings
from service.store import JobStore, StorageError
from service.trial_sharing import help_with_trials
from service.trial_store import TrialStore
from service.workers import KERNELS_LOCK, WorkerConfig, run_job

_log = logging.getLogger("keepout.queue")


@dataclass
class _Process:
    pid: int
    store: JobStore
    config: WorkerConfig
    name: str


_process: _Process | None = None


def _this_process() -> _Process:
    global _process
    if _process is None or _process.pid != os.getpid():
        import core  # here, not at import: the worker's parent process stays light

        settings = get_settings()
        config = WorkerConfig.of(settings)
        settings.data_dir.mkdir(parents=True, exist_ok=True)  # the compiled kernels' lock lives there
        core.warm_up(background=True, lock_path=settings.data_dir / KERNELS_LOCK)
        from core.forward.shape_cache import SHAPE_CACHE

        SHAPE_CACHE.set_budget_mb(config.shape_cache_mb)
        store = JobStore(settings.store_url, synchronous="NORMAL", migrate_schema=False)
        _process = _Process(os.getpid(), store, config, f"celery.{socket.gethostname()}.{os.getpid()}")
    return _process


class _Heartbeat(threading.Thread):
    """Renews the run's lease every ``interval_s`` while it runs; notes when the job stopped being this run's."""

    def __init__(self, store: JobStore, claim: str, interval_s: float) -> None:
        super().__init__(name="keepout-heartbeat", daemon=True)
        self.store, self.claim, self.interval_s = store, claim, interval_s
        self.done = threading.Event()
        self.lost = False

    def run(self) -> None:
        while not self.done.wait(self.interval_s):
            try:
                if not self.store.heartbeat(self.claim):
                    self.lost = True  # cancelled or timed out: the reconciler's revoke is the backstop
                    return
            except StorageError as error:  # the lease lapses if this lasts: another run may then take the job
                _log.warning("heartbeat of %s failed: %s", self.claim, error)


def run(task: Any, job_id: str) -> str:
    """The ``keepout.run`` task: returns what happened, for Celery's log."""
    return _run_one(task, job_id, retry_when_leased=True)


def run_batch(task: Any, job_ids: list[str]) -> str:
    """The ``keepout.run_batch`` task: small jobs one after the other, each claimed and stored on its own.

    A job of the batch still leased by a vanished worker is left to the reconciler (the lease re-queues
    it), rather than holding back the rest of the batch.
    """
    return "; ".join(f"{job_id}: {_run_one(task, job_id, retry_when_leased=False)}" for job_id in job_ids)


def help_trials(task: Any, job_id: str) -> str:
    """The ``keepout.trials`` task: run trials of experiment ``job_id`` while it has some left to claim.

    After a slice (service.trial_sharing.HELP_SLICE_S) with trials left, the help is asked for again
    behind what was queued meanwhile, rather than holding this worker for the whole experiment.
    """
    process = _this_process()
    settings = get_settings()
    try:
        count, more = help_with_trials(TrialStore(process.store), process.name, process.config.trial_leases(), job_id=job_id,
                                       wait_for_kernels=True)
    except StorageError as error:  # the experiment's own worker runs what is left
        return f"no help: the store did not answer ({error})"
    if more:
        _ask_for_help(task.app, job_id, 1, settings)
    return f"ran {count} trial(s) of {job_id}"


def _ask_for_help(app: Any, job_id: str, count: int, settings: Any) -> None:
    """``count`` messages asking other workers to share ``job_id``'s trials (the experiment's own lane)."""
    try:
        with app.producer_or_acquire() as producer:
            for _ in range(count):
                app.send_task(TRIALS_TASK_NAME, args=[job_id], producer=producer, queue=queue_name("big"),
                              time_limit=settings.job_timeout_s)
    except Exception as error:  # every broker client error: the experiment's own worker runs its trials alone
        _log.warning("asking for help with the trials of %s failed (%s): its worker runs them alone", job_id, type(error).__name__)


def _run_one(task: Any, job_id: str, *, retry_when_leased: bool) -> str:
    process = _this_process()
    settings = get_settings()
    redelivered = bool((task.request.delivery_info or {}).get("redelivered"))
    try:
        job = process.store.claim_job(job_id, process.name, stale_before=time.time() - settings.lease_s,
                                      max_attempts=settings.max_attempts)
        current = None if job is not None else process.store.get(job_id)
    except StorageError as error:
        # Not run: the message comes back later (a batch's finished jobs are then skipped), and the
        # reconciler publishes the job again anyway.
        raise task.retry(countdown=settings.lease_s, max_retries=None, exc=error) from error
    if job is None:
        if retry_when_leased and redelivered and current is not None and current.status == "running":
            # Delivered again because the worker that had it vanished, but its lease has not lapsed
            # yet: come back once it has, and take the job over then.
            raise task.retry(countdown=settings.lease_s, max_retries=3)
        return f"skipped: the job is {current.status if current else 'gone'}"
    heartbeat = _Heartbeat(process.store, job.claim, settings.heartbeat_s)
    heartbeat.start()
    try:
        outcome = run_job(job, process.store, process.config,
                          ask_for_help=lambda experiment_id, count: _ask_for_help(task.app, experiment_id, count, settings))
    finally:
        heartbeat.done.set()
    return outcome.status
