"""The worker pool: long-lived processes that claim queued jobs from the store and run them.

Processes, not threads: a segfault or a hang inside a solver kills or blocks one worker, never the
API. Each worker keeps core's per-shape templates warm across jobs. The supervisor (a thread of the
API process) replaces workers that exit, fails runs that exceed ``job_timeout_s``, and stops a
cancelled run by killing its worker (SIGKILL: immediate) and starting a replacement.

Wake-ups go through a counting semaphore released once per submission; a worker also polls every
``_IDLE_POLL_S`` so a lost wake-up (or a job queued by another process) only costs latency.

A worker is killed for a run (cancel, timeout) only while it is still running that claim: between
two messages it may already be on its next job.
"""

from __future__ import annotations

import ctypes
import itertools
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
import uuid
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from core.errors import ForwardSolveError, SolverFaultError
from schemas import LearnRequest, Scenario, ScenarioLimits
from service.metrics import Metrics
from service.problems import JobTimedOut, WorkerCrashed, failure, failure_message
from service.recorder import PARTIAL_SUFFIX, recording_path
from service.settings import Settings
from service.store import ClaimedJob, JobStore

_IDLE_POLL_S = 0.5
_PROGRESS_INTERVAL_S = 0.25
_SUPERVISE_TICK_S = 0.2
_HOUSEKEEPING_INTERVAL_S = 60.0
KERNELS_LOCK = "kernels.lock"
_log = logging.getLogger("keepout.workers")


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker process needs, picklable for the spawn start method."""

    database_path: Path
    limits: ScenarioLimits
    log_level: str
    shape_cache_mb: float = 1024.0

    @classmethod
    def of(cls, settings: Settings) -> "WorkerConfig":
        return cls(database_path=settings.database_path, limits=settings.limits, log_level=settings.log_level,
                   shape_cache_mb=settings.shape_cache_mb)


@dataclass
class _Worker:
    slot: int
    name: str
    process: multiprocessing.process.BaseProcess
    conn: Connection
    ready: bool = False  # core imported, claiming jobs
    current: tuple[str, float] | None = None  # (claim, monotonic start) of the run in progress
    stop_reason: str | None = None  # set when the supervisor kills it on purpose
    cancelled_claim: str | None = None  # cancelled before its "started" message was read: kill when it is

    def kill_if_running(self, claim: str, reason: str) -> bool:
        """Kill the process if its run in progress is ``claim``; call with the pool's lock held."""
        if self.current is None or self.current[0] != claim or not self.process.is_alive():
            return False
        self.stop_reason, self.current = reason, None
        self.process.kill()
        return True


@dataclass(frozen=True)
class PoolHealth:
    configured: int
    alive: int

    @property
    def ok(self) -> bool:
        # One live worker still runs jobs; a replacement starting after a cancel must not flap readiness.
        return self.configured == 0 or self.alive > 0


class WorkerPool:
    def __init__(self, settings: Settings, store: JobStore, metrics: Metrics) -> None:
        self.settings, self.store, self.metrics = settings, store, metrics
        self._context = multiprocessing.get_context("spawn")
        self._wake = self._context.Semaphore(0)
        self._config = WorkerConfig.of(settings)
        self._workers: dict[int, _Worker] = {}
        self._lock = threading.Lock()
        self._boot = uuid.uuid4().hex[:8]
        self._generation = itertools.count()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._next_housekeeping = 0.0

    # --- called from the API --------------------------------------------------------------------

    def start(self) -> None:
        self.settings.recordings_dir.mkdir(parents=True, exist_ok=True)
        _sweep_partials(self.settings.recordings_dir, older_than_s=0.0)  # no run is alive yet
        crashed = failure(WorkerCrashed(
            f"the server stopped while running this job, {self.settings.max_attempts} time(s)"))
        requeued, failed = self.store.requeue_interrupted(max_attempts=self.settings.max_attempts, problem=crashed)
        if requeued or failed:
            _log.warning("of the job(s) interrupted by the previous stop, %d re-queued and %d failed after "
                         "max_attempts = %d", requeued, failed, self.settings.max_attempts)
        for slot in range(self.settings.workers):
            self._spawn(slot)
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
            # Runs cut short by a stop are not the job's fault: queue them again, uncounted.
            for claim in self.store.running_claims(worker.name):
                self.store.release(claim, max_attempts=self.settings.max_attempts, problem={}, count_attempt=False)
            worker.conn.close()
        self.metrics.workers_alive.set(0)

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
            if worker.kill_if_running(claim, "cancel"):
                return True
            worker.cancelled_claim = claim
        return False

    def health(self) -> PoolHealth:
        with self._lock:
            alive = sum(worker.ready and worker.process.is_alive() for worker in self._workers.values())
        return PoolHealth(configured=self.settings.workers, alive=alive)

    # --- the supervisor thread ------------------------------------------------------------------

    def _spawn(self, slot: int) -> None:
        receiver, sender = self._context.Pipe(duplex=False)
        name = f"{self._boot}.{slot}.{next(self._generation)}"
        process = self._context.Process(
            target=worker_main, args=(name, self._config, sender, self._wake, os.getpid()),
            name=f"keepout-worker-{slot}", daemon=True,
        )
        process.start()
        sender.close()
        with self._lock:
            self._workers[slot] = _Worker(slot=slot, name=name, process=process, conn=receiver)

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
            self._replace(worker)
        self._enforce_timeouts()
        self._housekeeping()

    def _drain(self, worker: _Worker) -> None:
        try:
            while worker.conn.poll():
                self._on_message(worker, worker.conn.recv())
        except (EOFError, OSError):
            pass  # the worker is gone; its sentinel reports it

    def _on_message(self, worker: _Worker, message: tuple) -> None:
        if message[0] == "ready":
            worker.ready = True
            self.metrics.workers_alive.set(self.health().alive)
        elif message[0] == "started":
            with self._lock:
                worker.current = (message[1], time.monotonic())
                if worker.cancelled_claim == message[1]:
                    worker.kill_if_running(message[1], "cancel")
        elif message[0] == "finished":
            _, claim, kind, status, solve_s, run_s = message
            with self._lock:
                worker.current = None
                if worker.cancelled_claim == claim:
                    worker.cancelled_claim = None
            self.metrics.finished.labels(kind=kind, status=status).inc()
            if solve_s is not None:
                self.metrics.solve_seconds.labels(kind=kind).observe(solve_s)
            self.metrics.run_seconds.labels(kind=kind).observe(run_s)

    def _replace(self, worker: _Worker) -> None:
        self._drain(worker)
        worker.process.join(timeout=1)
        code = worker.process.exitcode
        reason = worker.stop_reason or "crash"
        if reason == "crash":
            _log.error("worker %s exited with code %s", worker.name, code)
        crash = failure(WorkerCrashed(f"the worker process running this job exited with code {code}, "
                                      f"{self.settings.max_attempts} time(s)"))
        for claim in self.store.running_claims(worker.name):
            self.store.release(claim, max_attempts=self.settings.max_attempts, problem=crash,
                               count_attempt=worker.stop_reason is None)
        worker.conn.close()
        self.metrics.worker_restarts.labels(reason=reason).inc()
        self.metrics.workers_alive.set(self.health().alive)
        if not self._stopping.is_set():
            self._spawn(worker.slot)

    def _enforce_timeouts(self) -> None:
        limit = self.settings.job_timeout_s
        now = time.monotonic()
        with self._lock:
            overdue = [(w, w.current[0]) for w in self._workers.values() if w.current is not None and now - w.current[1] > limit]
        for worker, claim in overdue:
            timed_out = failure(JobTimedOut(f"the run exceeded job_timeout_s = {limit:g} s and was stopped"))
            # Fenced on the claim: False when the run finished meanwhile, and then its worker is left alone.
            if self.store.fail(claim, timed_out):
                with self._lock:
                    worker.kill_if_running(claim, "timeout")

    def _housekeeping(self, *, force: bool = False) -> None:
        """Every _HOUSEKEEPING_INTERVAL_S: sweep orphaned partial recordings, purge jobs past retention."""
        if not force and time.monotonic() < self._next_housekeeping:
            return
        self._next_housekeeping = time.monotonic() + _HOUSEKEEPING_INTERVAL_S
        # A run is stopped after job_timeout_s, so a partial file untouched for longer has no writer left.
        _sweep_partials(self.settings.recordings_dir, older_than_s=self.settings.job_timeout_s)
        days = self.settings.retention_days
        if days is not None:
            for job_id in self.store.purge_finished_before(time.time() - days * 86400.0):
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


def worker_main(name: str, config: WorkerConfig, conn: Connection, wake: Any, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    # Ctrl-C reaches the whole process group; the API decides when workers stop.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=config.log_level.upper(), format=f"%(asctime)s worker {name} %(levelname)s %(message)s")
    import core  # imported once, before the first job: no job pays for it

    # The kernels load (or, on a fresh install, compile: one worker compiles, the others wait on the
    # lock and load its cache) in the background; meanwhile jobs are answered by the other paths.
    core.warm_up(background=True, lock_path=config.database_path.parent / KERNELS_LOCK)
    from core.forward.shape_cache import SHAPE_CACHE

    SHAPE_CACHE.set_budget_mb(config.shape_cache_mb)

    store = JobStore(config.database_path, synchronous="NORMAL")
    conn.send(("ready",))
    while os.getppid() == parent_pid:
        job = store.claim(name) if store.queued_count() else None
        if job is None:
            wake.acquire(timeout=_IDLE_POLL_S)
            continue
        conn.send(("started", job.claim, job.kind))
        outcome = run_job(job, store, config)
        conn.send(("finished", job.claim, job.kind, outcome.status, outcome.solve_s, outcome.run_s))


@dataclass(frozen=True)
class Outcome:
    status: str
    solve_s: float | None
    run_s: float


def run_job(job: ClaimedJob, store: JobStore, config: WorkerConfig) -> Outcome:
    """Run one claimed job to its end and record it; every exception becomes a failed job with its problem."""
    import core

    started = time.perf_counter()
    solve_s: float | None = None
    result_json: str | None = None
    problem: dict[str, Any] | None = None
    context = {"limits": config.limits}
    try:
        if job.kind == "solve":
            model: Scenario | LearnRequest = Scenario.model_validate_json(job.request, context=context)
            began = time.perf_counter()
            result = core.solve(model, soft=bool(job.options.get("soft", False)))
        else:
            from core import learn  # lazily: learning pulls in more of core than solving does

            model = LearnRequest.model_validate_json(job.request, context=context)
            began = time.perf_counter()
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
    except Exception as exc:  # a job's failure is data for the client, not a crash of the worker
        _log.warning("job %s failed", job.id, exc_info=True)
        problem = failure(exc, job_id=job.id)
        status, message = "failed", failure_message(problem)
    stored = store.finish(job.claim, status, message, result=result_json, problem=problem)
    return Outcome(status=status if stored else "cancelled", solve_s=solve_s, run_s=time.perf_counter() - started)


class _ProgressReporter:
    """core.learn's progress callback, written to the store at most every _PROGRESS_INTERVAL_S."""

    def __init__(self, store: JobStore, claim: str) -> None:
        self.store, self.claim = store, claim
        self._last, self._fraction = 0.0, 0.0

    def __call__(self, fraction: float, message: str) -> None:
        # Learning reports per phase, and a phase may restart its own count: clients see progress never go back.
        self._fraction = max(self._fraction, fraction)
        now = time.monotonic()
        if now - self._last >= _PROGRESS_INTERVAL_S:
            self._last = now
            self.store.report_progress(self.claim, self._fraction, message)

