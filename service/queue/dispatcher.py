"""The API side of the broker backend: publishes queued jobs after their commit, and reconciles.

It stands where the process pool stands in an embedded server (``start``, ``stop``, ``notify``,
``stop_run``, ``health``). One thread does all of its broker and reconciling work:

- **publish after commit** (an outbox): the store hands over each committed batch of new jobs; their
  messages are published, then the jobs are marked published. A publish that fails (broker down)
  leaves them unpublished, and the next reconciling pass publishes them;
- **reconcile**, every ``_RECONCILE_INTERVAL_S``: queued jobs never published, or published more than
  ``republish_after_s`` ago (the message may be lost, e.g. by a broker restart), are published again:
  a duplicate message is harmless, since a worker claims a job only while it is queued;
- **leases**: a running job whose heartbeat is older than ``lease_s`` lost its worker; it is queued
  again (and published), or failed after ``max_attempts``;
- **timeouts**: a run past its timeout is failed, and its task revoked with ``terminate`` (a SIGKILL
  of the worker process running it): a backstop, as is the revoke after a cancel, since the flag in the
  store is what stops a learn and what keeps a cancelled job from being claimed.

Every API replica runs one: their passes may overlap, and each step is a fenced write or a duplicate
message, so overlapping passes do no harm.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from dataclasses import dataclass

from schemas import Job
from service.logs import job_event
from service.metrics import Metrics
from service.problems import JobTimedOut, WorkerCrashed, failure
from service.queue.app import BATCH_TASK_NAME, TASK_NAME, lane_of, make_app, queue_name
from service.settings import Settings
from service.store import JobStore, StorageError
from service.workers import EXPERIMENT_STOP_GRACE_S, PoolHealth

_RECONCILE_INTERVAL_S = 2.0
# A new job is left to the publisher this long before the reconciler publishes it instead.
_PUBLISH_GRACE_S = 5.0
# The broker's client libraries raise their own errors (kombu, amqp, redis, OSError): all mean "not now".
_log = logging.getLogger("keepout.queue")


@dataclass(frozen=True)
class _Message:
    job_id: str
    cost: int


class CeleryDispatcher:
    def __init__(self, settings: Settings, store: JobStore, metrics: Metrics) -> None:
        self.settings, self.store, self.metrics = settings, store, metrics
        self.app = make_app(settings)
        self._batches: queue.SimpleQueue[list[_Message]] = queue.SimpleQueue()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._broker_ok = True
        self._next_reconcile = 0.0

    # --- what the API calls ----------------------------------------------------------------------

    def start(self) -> None:
        self.store.on_queued = self._queued
        self._thread = threading.Thread(target=self._run, name="keepout-dispatcher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self.store.on_queued = None
        self._stopping.set()
        self._batches.put([])  # wakes the thread
        if self._thread is not None:
            self._thread.join(timeout=10)

    def notify(self) -> None:
        """Nothing to do: the store hands each committed batch over (``on_queued``)."""

    def stop_run(self, claim: str) -> bool:
        """A running job was cancelled in the store: its learn stops at its next progress report; revoke
        with terminate is the backstop for a run that checks nothing (a long solve)."""
        try:
            job_id = self.store.job_of_claim(claim)
            job = None if job_id is None else self.store.get(job_id)
        except StorageError:
            return False
        if job_id is None or job is None:
            return False
        # An experiment stops by itself after its current trial and stores the trials done: revoked only after a grace.
        delay_s = EXPERIMENT_STOP_GRACE_S if job.kind == "experiment" else 2 * self.settings.heartbeat_s
        # Celery kills only a process whose active request is this task: a run that already stopped is left alone.
        timer = threading.Timer(delay_s, self._revoke, args=(job_id,), kwargs={"terminate": True})
        timer.daemon = True
        timer.start()
        return True

    def health(self) -> PoolHealth:
        # No local workers. Readiness is the store's (/readyz checks it): with the broker down, jobs are
        # still accepted, stored, and published once it is back, so this replica stays in service.
        return PoolHealth(configured=0, alive=0)

    # --- the thread --------------------------------------------------------------------------------

    def _queued(self, jobs: list[Job]) -> None:
        self._batches.put([_Message(job.id, job.cost) for job in jobs])

    def _run(self) -> None:
        while not self._stopping.is_set():
            timeout = max(0.0, self._next_reconcile - time.monotonic())
            try:
                batch = self._batches.get(timeout=timeout)
            except queue.Empty:
                batch = None
            try:
                if batch:
                    while True:  # whatever else is waiting goes in the same pass
                        try:
                            batch += self._batches.get_nowait()
                        except queue.Empty:
                            break
                    self._publish(batch)
                if time.monotonic() >= self._next_reconcile:
                    self._next_reconcile = time.monotonic() + _RECONCILE_INTERVAL_S
                    self._reconcile()
            except Exception:  # the dispatcher must outlive any one bad pass
                _log.exception("dispatcher pass failed")

    def _publish(self, messages: list[_Message]) -> None:
        published: list[str] = []
        try:
            with self.app.producer_or_acquire() as producer:
                for lane, ids, cost in self._messages_by_lane(messages):
                    if len(ids) == 1:
                        self.app.send_task(TASK_NAME, args=[ids[0]], task_id=ids[0], producer=producer, queue=queue_name(lane),
                                           time_limit=self._hard_limit_s(cost))
                    else:
                        self.app.send_task(BATCH_TASK_NAME, args=[ids], task_id=f"batch-{uuid.uuid4()}", producer=producer,
                                           queue=queue_name(lane), time_limit=self._hard_limit_s(cost))
                    published += ids
        except Exception as error:  # every broker client error means: publish later
            if self._broker_ok:
                _log.warning("publishing to the broker failed (%s): %d job(s) wait for the reconciler",
                             type(error).__name__, len(messages) - len(published))
            self._broker_ok = False
        else:
            if not self._broker_ok:
                _log.warning("publishing to the broker resumed")
            self._broker_ok = True
        try:
            self.store.mark_published(published)
        except StorageError as error:  # they stay unpublished in the store: published again, harmlessly
            _log.warning("could not mark %d published job(s): %s", len(published), error)

    def _messages_by_lane(self, messages: list[_Message]) -> list[tuple[str, list[str], int]]:
        """(lane, job ids, summed cost) per message: big jobs one each, small ones KEEPOUT_BATCH_SIZE at a time."""
        out: list[tuple[str, list[str], int]] = []
        small: list[_Message] = []
        for message in messages:
            if lane_of(message.cost, self.settings) == "big" or self.settings.batch_size == 1:
                out.append((lane_of(message.cost, self.settings), [message.job_id], message.cost))
            else:
                small.append(message)
        size = self.settings.batch_size
        for start in range(0, len(small), size):
            chunk = small[start:start + size]
            out.append(("small", [m.job_id for m in chunk], sum(m.cost for m in chunk)))
        return out

    def _hard_limit_s(self, cost: int) -> float:
        # A backstop above the run's own timeout, which the reconciler enforces.
        return self.settings.timeout_s(cost) + 4 * self.settings.lease_s

    def _reconcile(self) -> None:
        now = time.time()
        try:
            self._expire_leases(now)
            self._enforce_timeouts(now)
            lost = self.store.to_publish(unpublished_before=now - _PUBLISH_GRACE_S,
                                         published_before=now - self.settings.republish_after_s)
        except StorageError as error:
            _log.warning("reconciling with the store failed: %s", error)
            return
        if lost:
            _log.info("publishing %d queued job(s) again (never published, or their message may be lost)", len(lost))
            self._publish([_Message(job_id, cost) for job_id, cost in lost])

    def _expire_leases(self, now: float) -> None:
        crash = failure(WorkerCrashed(f"the worker running this job stopped answering, {self.settings.max_attempts} time(s)"))
        again, failed = self.store.requeue_stale(heartbeat_before=now - self.settings.lease_s,
                                                 max_attempts=self.settings.max_attempts, problem=crash)
        for job_id in again:
            job_event("queued", job_id, cause="lease-expired")
        for job_id in failed:
            job_event("failed", job_id, cause="lease-expired")
        # Re-queueing cleared their published_at: the to_publish that follows, in the same pass, sends them.

    def _enforce_timeouts(self, now: float) -> None:
        for job_id, claim, cost, started_at in self.store.running_since():
            timeout_s = self.settings.timeout_s(cost)
            if now - started_at <= timeout_s:
                continue
            timed_out = failure(JobTimedOut(
                f"the run exceeded its timeout of {timeout_s:g} s (KEEPOUT_JOB_TIMEOUT_MIN_S plus "
                f"KEEPOUT_JOB_TIMEOUT_MS_PER_COST per unit of its cost, at most KEEPOUT_JOB_TIMEOUT_S) and was stopped"))
            if self.store.fail(claim, timed_out):
                job_event("failed", job_id, cause="timeout", timeout_s=timeout_s)
                self._revoke(job_id, terminate=True)

    def _revoke(self, job_id: str, *, terminate: bool) -> None:
        try:
            self.app.control.revoke(job_id, terminate=terminate, signal="SIGKILL")
        except Exception as error:  # a backstop: the flag in the store already stopped the job
            _log.warning("revoking the task of job %s failed (%s)", job_id, type(error).__name__)
