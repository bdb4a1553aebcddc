"""The worker pool: long-lived processes that claim queued jobs from the store and run them.

Processes, not threads: a segfault or a hang inside a solver kills or blocks one worker, never the
API. Each worker keeps core's per-shape templates warm across jobs. The supervisor (a thread of the
API process) replaces workers that exit, fails runs that exceed their timeout (it grows with the
job's cost estimate, capped by ``job_timeout_s``), and stops a cancelled run by killing its worker
(SIGKILL: immediate) and starting a replacement; a cancelled experiment instead stops by itself after
its current trial, keeping the trials done, and is killed only if it has not within a grace.

Lanes: a job whose cost estimate reaches ``big_job_cost`` is claimed only while fewer than
``big_lane_workers`` such jobs run, so with two or more workers a small job never waits behind big
ones. Recycling: a worker that has run ``worker_max_jobs`` jobs, or whose resident memory exceeds
``worker_max_rss_mb`` after a job, says so and exits; its replacement is not counted as a crash.

Storage that cannot be written (a full disk) stops nothing for good: a worker retries its claim and
the storing of its result until the store takes them, the supervisor retries its own writes, and
it always starts a replacement for a worker that exited.

Wake-ups go through a counting semaphore released once per submission; a worker also polls every
``_IDLE_POLL_S`` so a lost wake-up (or a job queued by another process) only costs latency.

A worker is killed for a run (cancel, timeout) only while it is still running that claim: between
two messages it may already be on its next job.
"""

from __future__ import annotations

import ctypes
import functools
import itertools
import json
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Protocol

from pydantic import TypeAdapter

from core.errors import ForwardSolveError, SolverFaultError
from schemas import JobStatus, LearnRequest, Scenario, ScenarioLimits
from schemas.experiment import ExperimentRequest
from schemas.job import JobOutcome
from service.cost import Experiment
from service.lock import DatabasePoolLock
from service.logs import job_event
from service.metrics import Metrics
from service.problems import JobTimedOut, WorkerCrashed, failure, failure_message
from service.recorder import PARTIAL_SUFFIX, recording_path
from service.settings import Settings
from service.store import Artifact, ClaimedJob, JobStore, Lanes, StorageError
from service.trial_sharing import Leases, SharedTrials, help_with_trials
from service.trial_store import TrialStore

_IDLE_POLL_S = 0.5
_PROGRESS_INTERVAL_S = 0.25
_SUPERVISE_TICK_S = 0.2
# A cancelled experiment stops by itself after its current trial and stores the trials done; its
# worker is killed only if it has not finished the run this long after the cancel.
EXPERIMENT_STOP_GRACE_S = 30.0
_HOUSEKEEPING_INTERVAL_S = 60.0
# A store that cannot be written is retried after this, doubling up to the maximum.
_STORAGE_RETRY_FIRST_S = 0.1
_STORAGE_RETRY_MAX_S = 2.0
# One warning per this while the same storage trouble lasts, not one per retry.
_STORAGE_LOG_INTERVAL_S = 30.0
KERNELS_LOCK = "kernels.lock"
_log = logging.getLogger("keepout.workers")


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker process needs, picklable for the spawn start method."""

    database_url: str
    data_dir: Path
    limits: ScenarioLimits
    log_level: str
    shape_cache_mb: float = 1024.0
    lanes: Lanes | None = None
    max_jobs: int = 0
    max_rss_mb: float = 0.0
    recordings: bool = True  # an experiment's plan recording is rendered with its run
    recording_timeout_s: float = 120.0
    # Settings.timeout_s's terms: an experiment stops its trials before its run would be timed out.
    job_timeout_min_s: float = 60.0
    job_timeout_ms_per_cost: float = 10.0
    job_timeout_s: float = 900.0
    # Shared experiment trials (service.trial_sharing): how many helpers a run asks for, and their leases.
    experiment_helpers: int = 16
    heartbeat_s: float = 2.0
    lease_s: float = 15.0
    max_attempts: int = 2

    @classmethod
    def of(cls, settings: Settings) -> WorkerConfig:
        return cls(database_url=settings.store_url, data_dir=settings.data_dir, limits=settings.limits, log_level=settings.log_level,
                   shape_cache_mb=settings.shape_cache_mb,
                   lanes=Lanes(big_cost=settings.big_job_cost, big_slots=settings.big_lane_workers),
                   max_jobs=settings.worker_max_jobs, max_rss_mb=settings.worker_max_rss_mb,
                   recordings=settings.recordings, recording_timeout_s=settings.recording_timeout_s,
                   job_timeout_min_s=settings.job_timeout_min_s, job_timeout_ms_per_cost=settings.job_timeout_ms_per_cost,
                   job_timeout_s=settings.job_timeout_s, experiment_helpers=settings.experiment_helpers,
                   heartbeat_s=settings.heartbeat_s, lease_s=settings.lease_s, max_attempts=settings.max_attempts)

    def trial_leases(self) -> Leases:
        return Leases(heartbeat_s=self.heartbeat_s, lease_s=self.lease_s, max_attempts=self.max_attempts)

    def experiment_budget_s(self, cost: int) -> float:
        """How long an experiment may run trials: its timeout (Settings.timeout_s), less a tenth (at least
        10 s) for its figures, recording and storing, so a run too long for its timeout keeps what it did."""
        timeout_s = min(self.job_timeout_s, self.job_timeout_min_s + cost * self.job_timeout_ms_per_cost / 1e3)
        return timeout_s - max(10.0, 0.1 * timeout_s)


@dataclass
class _Run:
    claim: str
    job_id: str
    kind: str
    started: float  # monotonic
    timeout_s: float | None  # None while the worker waits for the store to take the finished run
    stop_by: float | None = None  # monotonic: a cancelled experiment's worker is killed if still running it then


@dataclass
class _Worker:
    slot: int
    name: str
    process: multiprocessing.process.BaseProcess
    conn: Connection
    ready: bool = False  # core imported, claiming jobs
    current: _Run | None = None  # the run in progress
    stop_reason: str | None = None  # set when the supervisor kills it on purpose, or it retires
    cancelled_claim: str | None = None  # cancelled before its "started" message was read: kill when it is
    after_retirement: bool = False  # started for a worker that retired: readiness need not drop meanwhile

    def stop_if_running(self, claim: str) -> bool:
        """A cancel: kill the run now, or, for an experiment (which stops by itself and keeps its trials),
        at the end of its grace if it is still running; call with the pool's lock held."""
        if self.current is not None and self.current.claim == claim and self.current.kind == "experiment":
            self.current.stop_by = time.monotonic() + EXPERIMENT_STOP_GRACE_S
            return True
        return self.kill_if_running(claim, "cancel")

    def kill_if_running(self, claim: str, reason: str) -> bool:
        """Kill the process if its run in progress is ``claim``; call with the pool's lock held."""
        if self.current is None or self.current.claim != claim or not self.process.is_alive():
            return False
        self.stop_reason, self.current = reason, None
        self.process.kill()
        return True


@dataclass(frozen=True)
class PoolHealth:
    configured: int
    alive: int
    replacing_retired: int = 0

    @property
    def ok(self) -> bool:
        # One live worker still runs jobs; a replacement starting after a cancel or a recycling must
        # not flap readiness.
        return self.configured == 0 or self.alive > 0 or self.replacing_retired > 0


class JobRunner(Protocol):
    """What the API asks of whatever runs its jobs: this process pool, or the broker backend (service.queue)."""

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def notify(self) -> None: ...
    def stop_run(self, claim: str) -> bool: ...
    def health(self) -> PoolHealth: ...


class _Throttled:
    """Logs a recurring trouble once per _STORAGE_LOG_INTERVAL_S, and once more when it clears."""

    def __init__(self, logger: logging.Logger) -> None:
        self.logger = logger
        self._since: float | None = None
        self._last = 0.0

    def trouble(self, what: str, error: BaseException) -> None:
        now = time.monotonic()
        if self._since is None:
            self._since = now
        if now - self._last >= _STORAGE_LOG_INTERVAL_S:
            self._last = now
            self.logger.warning("%s: %s (retrying)", what, error)

    def cleared(self, what: str) -> None:
        if self._since is not None:
            self.logger.warning("%s: resumed after %.1f s", what, time.monotonic() - self._since)
            self._since, self._last = None, 0.0


class WorkerPool:
    def __init__(self, settings: Settings, store: JobStore, metrics: Metrics) -> None:
        self.settings, self.store, self.metrics = settings, store, metrics
        self._context = multiprocessing.get_context("spawn")
        self._wake = self._context.Semaphore(0)
        self._config = WorkerConfig.of(settings)
        self._workers: dict[int, _Worker] = {}
        self._vacant: dict[int, bool] = {}  # slot -> whether its last worker retired (spawned next tick)
        self._unreleased: dict[str, bool] = {}  # exited worker -> count_attempt, runs the store has not re-queued yet
        self._requeue_pending = False
        self._lock = threading.Lock()
        self._boot = uuid.uuid4().hex[:8]
        self._generation = itertools.count()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_housekeeping = 0.0
        self._storage = _Throttled(_log)
        self._database_lock: DatabasePoolLock | None = None

    # --- called from the API --------------------------------------------------------------------

    def start(self) -> None:
        if self.settings.shared_store and self.settings.workers > 0:
            # Raises DatabaseInUse: a second pool would re-queue this one's running jobs below.
            self._database_lock = DatabasePoolLock(self.store.engine).acquire()
        self.settings.recordings_dir.mkdir(parents=True, exist_ok=True)
        _sweep_partials(self.settings.recordings_dir, older_than_s=0.0)  # no run is alive yet
        self._requeue_pending = True
        self._requeue_interrupted()
        for slot in range(self.settings.workers):
            self._vacant[slot] = False
        self._fill_vacancies()
        self._thread = threading.Thread(target=self._supervise, name="keepout-supervisor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            workers = list(self._workers.values())
            self._workers.clear()
        for worker in workers:
            worker.process.kill()
        for worker in workers:
            worker.process.join(timeout=5)
            # Runs cut short by a stop are not the job's fault: queue them again, uncounted. If the
            # store cannot be written now, the next start re-queues them (counted, as after a kill).
            try:
                for claim in self.store.running_claims(worker.name):
                    self.store.release(claim, max_attempts=self.settings.max_attempts, problem={}, count_attempt=False)
            except StorageError as error:
                _log.warning("could not re-queue the runs of worker %s at stop: %s", worker.name, error)
            worker.conn.close()
        self.metrics.workers_alive.set(0)
        if self._database_lock is not None:
            self._database_lock.release()
            self._database_lock = None

    def notify(self) -> None:
        """A job was queued: wake one idle worker."""
        self._wake.release()

    def stop_run(self, claim: str) -> bool:
        """Kill the worker running ``claim`` (the job is already cancelled in the store); it is replaced.

        If the worker's "started" message for ``claim`` has not been read yet, the kill happens when it is.
        """
        name = claim.rsplit(":", 1)[0]
        with self._lock:
            worker = next((w for w in self._workers.values() if w.name == name), None)
            if worker is None:
                return False
            if worker.stop_if_running(claim):
                return True
            worker.cancelled_claim = claim
        return False

    def health(self) -> PoolHealth:
        with self._lock:
            workers = list(self._workers.values())
        alive = sum(worker.ready and worker.process.is_alive() for worker in workers)
        # A retirement in progress: exited cleanly (not yet seen by the supervisor), a vacant slot, or the successor starting.
        replacing = sum(list(self._vacant.values())) + sum(
            (worker.after_retirement and not worker.ready) or (not worker.process.is_alive() and worker.process.exitcode == 0)
            for worker in workers)
        return PoolHealth(configured=self.settings.workers, alive=alive, replacing_retired=replacing)

    # --- the supervisor thread ------------------------------------------------------------------

    def _spawn(self, slot: int, *, after_retirement: bool = False) -> None:
        receiver, sender = self._context.Pipe(duplex=False)
        name = f"{self._boot}.{slot}.{next(self._generation)}"
        process = self._context.Process(
            target=worker_main, args=(name, self._config, sender, self._wake, os.getpid()),
            name=f"keepout-worker-{slot}", daemon=True,
        )
        try:
            process.start()
        finally:
            sender.close()
        with self._lock:
            self._workers[slot] = _Worker(slot=slot, name=name, process=process, conn=receiver,
                                          after_retirement=after_retirement)

    def _fill_vacancies(self) -> None:
        """Start a worker in every vacant slot; a slot whose start fails stays vacant for the next tick."""
        for slot, retired in list(self._vacant.items()):
            if self._stopping.is_set():
                return
            try:
                self._spawn(slot, after_retirement=retired)
            except Exception:
                _log.exception("could not start a worker in slot %d; trying again", slot)
                continue
            del self._vacant[slot]

    def _supervise(self) -> None:
        while not self._stopping.is_set():
            try:
                self._tick()
            except Exception:  # the supervisor must outlive any one bad event
                _log.exception("supervisor tick failed")
                time.sleep(_SUPERVISE_TICK_S)

    def _tick(self) -> None:
        with self._lock:
            workers = list(self._workers.values())
        by_handle: dict[Any, tuple[_Worker, bool]] = {}
        for worker in workers:
            by_handle[worker.conn] = (worker, False)
            by_handle[worker.process.sentinel] = (worker, True)
        ready = multiprocessing.connection.wait(list(by_handle), timeout=_SUPERVISE_TICK_S) if by_handle else []
        if not by_handle:
            time.sleep(_SUPERVISE_TICK_S)
        exited = []
        for handle in ready:
            worker, is_sentinel = by_handle[handle]
            if is_sentinel:
                exited.append(worker)
            else:
                self._drain(worker)
        for worker in {w.name: w for w in exited}.values():
            self._retire(worker)
        self._fill_vacancies()
        self._enforce_timeouts()
        self._catch_up_on_storage()
        self._housekeeping()

    def _drain(self, worker: _Worker) -> None:
        try:
            while worker.conn.poll():
                self._on_message(worker, worker.conn.recv())
        except (EOFError, OSError):
            pass  # the worker is gone; its sentinel reports it

    def _on_message(self, worker: _Worker, message: tuple) -> None:
        kind = message[0]
        if kind == "ready":
            worker.ready = True
            self.metrics.workers_alive.set(self.health().alive)
        elif kind == "started":
            _, claim, job_id, job_kind, cost, created_at = message
            with self._lock:
                worker.current = _Run(claim, job_id, job_kind, time.monotonic(), self.settings.timeout_s(cost))
                if worker.cancelled_claim == claim:
                    worker.stop_if_running(claim)
            job_event("running", job_id, kind=job_kind, cost=cost, wait_s=max(0.0, time.time() - created_at),
                      worker=worker.name)
        elif kind == "stalled":
            with self._lock:
                if worker.current is not None and worker.current.claim == message[1]:
                    worker.current.timeout_s = None  # solved already: a full disk is no reason to kill it
        elif kind == "finished":
            _, claim, job_id, job_kind, status, solve_s, run_s, rss_bytes = message
            with self._lock:
                worker.current = None
                if worker.cancelled_claim == claim:
                    worker.cancelled_claim = None
            if status != "cancelled":  # a cancel is logged by the request that made it
                job_event(status, job_id, kind=job_kind, solve_s=solve_s, run_s=run_s, worker=worker.name)
            self.metrics.finished.labels(kind=job_kind, status=status).inc()
            if solve_s is not None:
                self.metrics.solve_seconds.labels(kind=job_kind).observe(solve_s)
            self.metrics.run_seconds.labels(kind=job_kind).observe(run_s)
            if rss_bytes is not None:
                self.metrics.worker_rss_bytes.labels(slot=str(worker.slot)).set(rss_bytes)
        elif kind == "retiring":
            worker.stop_reason = "recycle"
            _log.info("worker %s retires (%s); a new one takes its slot", worker.name, message[1])

    def _retire(self, worker: _Worker) -> None:
        """A worker exited: queue its runs again (or fail them after max_attempts), and free its slot."""
        try:
            self._drain(worker)  # a "retiring" message may still be in the pipe
            worker.process.join(timeout=1)
            code = worker.process.exitcode
            reason = worker.stop_reason or "crash"
            if reason == "crash":
                _log.error("worker %s exited with code %s", worker.name, code)
            self.metrics.worker_restarts.labels(reason=reason).inc()
            self._unreleased[worker.name] = worker.stop_reason is None
            self._release_runs(worker.name, code)
        except Exception:
            _log.exception("could not settle the runs of worker %s; trying again", worker.name)
        finally:
            with self._lock:
                if self._workers.get(worker.slot) is worker:
                    del self._workers[worker.slot]
            try:
                worker.conn.close()
            except OSError:
                pass
            self.metrics.workers_alive.set(self.health().alive)
            if not self._stopping.is_set():
                self._vacant[worker.slot] = worker.stop_reason == "recycle"

    def _release_runs(self, name: str, code: int | None = None) -> None:
        count_attempt = self._unreleased[name]
        crash = failure(WorkerCrashed(f"the worker process running this job exited with code {code}, "
                                      f"{self.settings.max_attempts} time(s)"))
        for claim, job_id in self.store.running_jobs(name):
            outcome = self.store.release(claim, max_attempts=self.settings.max_attempts, problem=crash,
                                         count_attempt=count_attempt)
            if outcome is not None:
                job_event(outcome, job_id, cause="worker-exited", exit_code=code)
        del self._unreleased[name]

    def _requeue_interrupted(self) -> None:
        crashed = failure(WorkerCrashed(
            f"the server stopped while running this job, {self.settings.max_attempts} time(s)"))
        try:
            # This boot's own runs (claimed by workers started meanwhile) are alive: left alone.
            requeued, failed = self.store.requeue_interrupted(max_attempts=self.settings.max_attempts, problem=crashed,
                                                              boot=f"{self._boot}.")
        except StorageError as error:
            self._storage.trouble("re-queueing the runs interrupted by the previous stop", error)
            return
        self._requeue_pending = False
        if requeued or failed:
            _log.warning("of the job(s) interrupted by the previous stop, %d re-queued and %d failed after "
                         "max_attempts = %d", requeued, failed, self.settings.max_attempts)

    def _catch_up_on_storage(self) -> None:
        """Writes that failed earlier (a full disk): the start's re-queue, and exited workers' runs."""
        if self._requeue_pending:
            self._requeue_interrupted()
        for name in list(self._unreleased):
            try:
                self._release_runs(name)
            except StorageError as error:
                self._storage.trouble(f"re-queueing the runs of exited worker {name}", error)
                return
        if not self._requeue_pending and not self._unreleased:
            self._storage.cleared("the supervisor's writes to the store")

    def _enforce_timeouts(self) -> None:
        now = time.monotonic()
        with self._lock:
            for worker in self._workers.values():
                run = worker.current
                if run is not None and run.stop_by is not None and now > run.stop_by:
                    worker.kill_if_running(run.claim, "cancel")
        with self._lock:
            overdue = [(w, w.current) for w in self._workers.values()
                       if w.current is not None and w.current.timeout_s is not None and now - w.current.started > w.current.timeout_s]
        for worker, run in overdue:
            assert run.timeout_s is not None
            timed_out = failure(JobTimedOut(
                f"the run exceeded its timeout of {run.timeout_s:g} s (KEEPOUT_JOB_TIMEOUT_MIN_S plus "
                f"KEEPOUT_JOB_TIMEOUT_MS_PER_COST per unit of its cost, at most KEEPOUT_JOB_TIMEOUT_S) and was stopped"))
            try:
                # Fenced on the claim: False when the run finished meanwhile, and then its worker is left alone.
                failed = self.store.fail(run.claim, timed_out)
            except StorageError as error:
                self._storage.trouble(f"failing the overdue job {run.job_id}", error)
                continue
            if failed:
                job_event("failed", run.job_id, kind=run.kind, cause="timeout", timeout_s=run.timeout_s)
                with self._lock:
                    worker.kill_if_running(run.claim, "timeout")

    def _housekeeping(self, *, force: bool = False) -> None:
        """Every _HOUSEKEEPING_INTERVAL_S: sweep orphaned partial recordings, purge jobs past retention."""
        if not force and time.monotonic() < self._next_housekeeping:
            return
        self._next_housekeeping = time.monotonic() + _HOUSEKEEPING_INTERVAL_S
        # A rendering is stopped after recording_timeout_s, so a partial file untouched for longer has no writer left.
        _sweep_partials(self.settings.recordings_dir, older_than_s=self.settings.recording_timeout_s)
        days = self.settings.retention_days
        if days is not None:
            try:
                purged = self.store.purge_finished_before(time.time() - days * 86400.0)
            except StorageError as error:
                self._storage.trouble("purging jobs past retention", error)
                return
            for job_id in purged:
                recording_path(self.settings.recordings_dir, job_id).unlink(missing_ok=True)


def _sweep_partials(directory: Path, *, older_than_s: float) -> None:
    cutoff = time.time() - older_than_s
    for path in directory.glob(f"*{PARTIAL_SUFFIX}"):
        try:
            if path.stat().st_mtime <= cutoff:
                path.unlink()
                _log.warning("removed %s, a recording left unfinished by a stopped run", path.name)
        except FileNotFoundError:
            pass  # renamed or removed meanwhile


# --- the worker process -------------------------------------------------------------------------


def _die_with_parent(parent_pid: int) -> None:
    """A worker must not outlive the API (kill -9 of the server): ask Linux to SIGKILL it then."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the parent check between jobs still applies
    if os.getppid() != parent_pid:
        os._exit(0)


_PAGE_BYTES = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def rss_bytes() -> int | None:
    """This process's resident memory (Linux), or None where /proc is not there."""
    try:
        with open("/proc/self/statm", "rb") as statm:
            return int(statm.read().split()[1]) * _PAGE_BYTES
    except (OSError, ValueError, IndexError):
        return None


def retirement_reason(config: WorkerConfig, jobs_run: int, rss: int | None) -> str | None:
    """Why a worker should exit after its latest job (and be replaced), or None to go on."""
    if config.max_jobs and jobs_run >= config.max_jobs:
        return f"ran {jobs_run} jobs, worker_max_jobs = {config.max_jobs}"
    if config.max_rss_mb and rss is not None and rss > config.max_rss_mb * 2**20:
        return f"resident memory {rss / 2**20:.0f} MB after a job, worker_max_rss_mb = {config.max_rss_mb:g}"
    return None


def worker_main(name: str, config: WorkerConfig, conn: Connection, wake: Any, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group; the API decides when workers stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=config.log_level.upper(), format=f"%(asctime)s worker {name} %(levelname)s %(message)s")
    import core  # imported once, before the first job: no job pays for it

    # The kernels load (or, on a fresh install, compile: one worker compiles, the others wait on the
    # lock and load its cache) in the background; meanwhile jobs are answered by the other paths.
    core.warm_up(background=True, lock_path=config.data_dir / KERNELS_LOCK)
    from core.forward.shape_cache import SHAPE_CACHE

    SHAPE_CACHE.set_budget_mb(config.shape_cache_mb)

    store = JobStore(config.database_url, synchronous="NORMAL", migrate_schema=False)
    storage = _Throttled(_log)
    conn.send(("ready",))
    jobs_run, job, retiring = 0, None, None

    def claim_next() -> str | None:
        """Asked once the run is done, before it is stored: claim the next job in the same commit, unless retiring."""
        nonlocal retiring
        retiring = retirement_reason(config, jobs_run + 1, rss_bytes())
        return name if retiring is None else None

    trials = TrialStore(store)

    def ask_for_help(job_id: str, count: int) -> None:
        for _ in range(count):  # idle workers wake, and find the trials open
            wake.release()

    while os.getppid() == parent_pid:
        if job is None:
            try:
                job = store.claim(name, config.lanes) if store.has_queued() else None
                helped = 0
                if job is None and config.experiment_helpers and trials.has_open():
                    # Idle: share a running experiment's trials, giving the worker back once a job is queued.
                    helped, _ = help_with_trials(trials, name, config.trial_leases(), should_yield=store.has_queued)
            except StorageError as error:  # e.g. the disk is full: claiming is a write
                storage.trouble("claiming a job", error)
                time.sleep(_STORAGE_RETRY_MAX_S)
                continue
            storage.cleared("claiming jobs")
            if job is None:
                if not helped:
                    wake.acquire(timeout=_IDLE_POLL_S)
                continue
        conn.send(("started", job.claim, job.id, job.kind, job.cost, job.created_at))
        outcome = run_job(job, store, config, on_stall=functools.partial(conn.send, ("stalled", job.claim)),
                          claim_next=claim_next, ask_for_help=ask_for_help)
        jobs_run += 1
        conn.send(("finished", job.claim, job.id, job.kind, outcome.status, outcome.solve_s, outcome.run_s, rss_bytes()))
        if retiring is not None:
            conn.send(("retiring", retiring))
            return
        job = outcome.next_job


@dataclass(frozen=True)
class Outcome:
    status: str
    solve_s: float | None
    run_s: float
    next_job: ClaimedJob | None = None  # claimed in the commit that stored this run (see claim_next)


_EXPERIMENT = TypeAdapter(ExperimentRequest)


def _parsed(job: ClaimedJob, context: dict[str, Any]) -> Scenario | LearnRequest | Experiment:
    if job.kind == "solve":
        return Scenario.model_validate_json(job.request, context=context)
    if job.kind == "experiment":
        return _EXPERIMENT.validate_json(job.request)
    # A request may be stored with explicit nulls for the sources it leaves out (as requests were
    # canonicalised before nulls were refused): left out is what they meant.
    request = {name: value for name, value in json.loads(job.request).items() if value is not None}
    return LearnRequest.model_validate(request, context=context)


def run_job(job: ClaimedJob, store: JobStore, config: WorkerConfig, *, on_stall: Callable[[], None] | None = None,
            claim_next: Callable[[], str | None] | None = None, ask_for_help: Callable[[str, int], None] | None = None) -> Outcome:
    """Run one claimed job to its end and record it; every exception becomes a failed job with its problem.

    ``ask_for_help(job_id, count)`` asks up to ``count`` other workers to share an experiment's trials
    (None, or ``config.experiment_helpers`` = 0: this worker runs them all).

    ``claim_next``, called once the run is done, names the worker whose next job is claimed in the
    same commit that stores this one (None: claim nothing). If the store cannot take the outcome (a
    full disk), ``on_stall`` is called once and storing is retried until it can: the result is not
    thrown away, and the job stays running meanwhile.
    """
    import core

    started = time.perf_counter()
    status: JobStatus
    outcome: JobOutcome
    solve_s: float | None = None
    result_json: str | None = None
    problem: dict[str, Any] | None = None
    experiment = None
    context = {"limits": config.limits}
    try:
        model = _parsed(job, context)
        began = time.perf_counter()
        if isinstance(model, Scenario | LearnRequest):
            if isinstance(model, Scenario):
                result = core.solve(model, soft=bool(job.options.get("soft", False)))
            else:
                from core import learn  # lazily: learning pulls in more of core than solving does

                result = learn(model, progress=_ProgressReporter(store, job.claim))
            solve_s = time.perf_counter() - began
            result_json = result.model_dump_json()
            message = result.message
            if result.status == "failed":
                status = "failed"
                # A failed result is an answer from core: stored with core's own error class for its cause.
                problem = failure(SolverFaultError(result.message) if job.kind == "solve" else ForwardSolveError(result.message))
            else:
                status = "succeeded"
            outcome = job_outcome(result.status)
        else:
            from service import experiment_jobs  # lazily: it imports core's experiments

            sharing = None
            if ask_for_help is not None and config.experiment_helpers > 0:
                helpers = functools.partial(_capped, ask_for_help, job.id, config.experiment_helpers)
                sharing = SharedTrials(TrialStore(store), job.id, job.claim, config.trial_leases(), helpers)
            experiment = experiment_jobs.run(model, _ProgressReporter(store, job.claim), recordings=config.recordings,
                                             recording_timeout_s=config.recording_timeout_s,
                                             deadline=began + config.experiment_budget_s(job.cost), trial_runner=sharing)
            solve_s = time.perf_counter() - began
            if experiment.cancelled and not experiment.out_of_time:  # a cancel: the trials done are kept on the cancelled job
                experiment_jobs.keep_cancelled(store, job, experiment)
                return Outcome(status="cancelled", solve_s=solve_s, run_s=time.perf_counter() - started)
            result_json, message, status, outcome = experiment.result_json, experiment.message, "succeeded", "solved"
    except RunStopped:
        return Outcome(status="cancelled", solve_s=None, run_s=time.perf_counter() - started)
    except Exception as exc:  # a job's failure is data for the client, not a crash of the worker
        _log.warning("job %s failed", job.id, exc_info=True)
        problem = failure(exc, job_id=job.id)
        status, message, outcome = "failed", failure_message(problem), "failed"
    worker = claim_next() if claim_next is not None else None
    ending = _Ending(status, message, result_json, problem, outcome, experiment.artifacts if experiment is not None else None)
    stored, next_job = _store_outcome(store, job, ending, on_stall, worker, config.lanes)
    if not stored and experiment is not None:  # cancelled after its last trial: all of them are kept
        from service import experiment_jobs

        experiment_jobs.keep_cancelled(store, job, experiment)
    return Outcome(status=status if stored else "cancelled", solve_s=solve_s, run_s=time.perf_counter() - started,
                   next_job=next_job)


def _capped(ask_for_help: Callable[[str, int], None], job_id: str, most: int, wanted: int) -> None:
    ask_for_help(job_id, min(most, wanted))


def job_outcome(result_status: str) -> JobOutcome:
    """The job's outcome from its result's status: a solve's own (solved, infeasible, failed); a learn
    that produced values (converged, or stopped at max_iterations) counts as solved."""
    if result_status in ("solved", "infeasible", "failed"):
        return result_status  # type: ignore[return-value]  # narrowed by the test above
    return "solved"


@dataclass(frozen=True)
class _Ending:
    """How a run ended, as the store records it."""

    status: JobStatus
    message: str
    result: str | None
    problem: dict[str, Any] | None
    outcome: JobOutcome
    artifacts: list[Artifact] | None = None  # an experiment's files


def _store_outcome(store: JobStore, job: ClaimedJob, ending: _Ending, on_stall: Callable[[], None] | None,
                   worker: str | None, lanes: Lanes | None) -> tuple[bool, ClaimedJob | None]:
    delay_s = _STORAGE_RETRY_FIRST_S
    storage = _Throttled(_log)
    fields: dict[str, Any] = {"result": ending.result, "problem": ending.problem, "outcome": ending.outcome,
                              "artifacts": ending.artifacts}
    while True:
        try:
            if worker is None:
                stored, next_job = store.finish(job.claim, ending.status, ending.message, **fields), None
            else:
                stored, next_job = store.finish_and_claim(job.claim, ending.status, ending.message, worker=worker,
                                                          lanes=lanes, **fields)
        except StorageError as error:
            if on_stall is not None:
                on_stall()
                on_stall = None
            storage.trouble(f"storing the outcome of job {job.id}", error)
            time.sleep(delay_s)
            delay_s = min(2 * delay_s, _STORAGE_RETRY_MAX_S)
            continue
        storage.cleared(f"storing the outcome of job {job.id}")
        return stored, next_job


class RunStopped(Exception):
    """The job is no longer this run's (cancelled, timed out or re-queued in the store): the learn stops."""


class _ProgressReporter:
    """core.learn's progress callback, written to the store at most every _PROGRESS_INTERVAL_S.

    It is also where a learn sees the store's cancellation flag: a report the store refuses (the job
    is no longer running under this claim) raises RunStopped inside core.learn's loop.
    """

    def __init__(self, store: JobStore, claim: str) -> None:
        self.store, self.claim = store, claim
        self._last, self._fraction = 0.0, 0.0

    def __call__(self, fraction: float, message: str) -> None:
        # Learning reports per phase, and a phase may restart its own count: clients see progress never go back.
        self._fraction = max(self._fraction, fraction)
        now = time.monotonic()
        if now - self._last >= _PROGRESS_INTERVAL_S:
            self._last = now
            try:
                still_ours = self.store.report_progress(self.claim, self._fraction, message)
            except StorageError:
                return  # progress is advisory: a store that cannot take it now must not fail the job
            if not still_ours:
                raise RunStopped(self.claim)
