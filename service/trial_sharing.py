"""An experiment's trials shared out over the workers, through the job store.

The worker running an experiment job (its coordinator) opens the trials as rows of the store, asks
other workers to help (``announce``: a broker message each, or nothing for the embedded pool, whose
idle workers poll), and runs trials itself until none is left to claim; then it waits for the ones
helpers are running. So the run never waits on help, and help only shortens it. A helper that
vanishes leaves its trial under a lease that lapses, and someone else takes it over. A coordinator
that vanishes has its job re-queued (as any job), and the next run keeps the trials done.

Every trial is seeded by its own (root seed, level, repetition), so who ran it changes nothing: the
rows, and the files made from them, are those of a run in one process.

What a trial calls is stored by name (a function of ``core.experiments``) and its config as the JSON of
a pydantic model: nothing is unpickled from the database, and nothing outside ``core.experiments``
can be named there.
"""

from __future__ import annotations

import importlib
import inspect
import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from pydantic import BaseModel

from core.experiments.trials import Progress, ShouldStop, Trial, TrialFunction
from core.forward.solvers import kernels
from service.storage.errors import StorageError
from service.trial_store import ClaimedTrial, TrialStore, Work

_log = logging.getLogger("keepout.experiments")

TRIAL_MODULES = ("core.experiments.",)
_POLL_S = 0.2
# A helper gives its worker back after this long (re-announcing what is left), so jobs queued meanwhile
# are not held behind a long experiment's trials.
HELP_SLICE_S = 20.0
_STORE_ATTEMPTS = 10
_STORE_RETRY_S = 1.0
# A run that stops (a cancel, its time budget, or another run taking its job over) waits this long at
# most for the trials helpers are running, inside the 30 s a cancelled run has before it is killed;
# a trial finishing later is still stored on its row (fenced), only not in this run's files.
STOP_WAIT_S = 20.0
_T = TypeVar("_T")


class TrialFailed(Exception):
    """A trial raised (on whichever worker ran it), or lost its worker ``max_attempts`` times."""


@dataclass(frozen=True)
class Leases:
    heartbeat_s: float
    lease_s: float
    max_attempts: int

    def stale_before(self) -> float:
        return time.time() - self.lease_s


def name_of(function: TrialFunction, modules: Sequence[str] = TRIAL_MODULES) -> str:
    name = f"{function.__module__}:{function.__qualname__}"
    if not function.__module__.startswith(tuple(modules)) or not function.__qualname__.isidentifier():
        raise TypeError(f"{name} cannot be shared: only module-level functions of {', '.join(modules)} can")
    return name


def resolve(name: str, modules: Sequence[str] = TRIAL_MODULES, *, model: bool = False) -> Any:
    """What a stored name calls: a function (or, with ``model``, a pydantic model) defined at the top level
    of a module under ``modules``, nothing it merely imports or any attribute reached through it."""
    module, _, qualname = name.partition(":")
    refused = TrialFailed(f"{name!r} is not something a shared trial may call")
    if not module.startswith(tuple(modules)) or not qualname.isidentifier():
        raise refused
    try:
        target = getattr(importlib.import_module(module), qualname)
    except (ImportError, AttributeError):
        raise refused from None
    defined_here = getattr(target, "__module__", None) == module
    if model:
        if not (defined_here and inspect.isclass(target) and issubclass(target, BaseModel)):
            raise refused
    elif not (defined_here and inspect.isfunction(target)):
        raise refused
    return target


def work_of(function: TrialFunction, config: Any, modules: Sequence[str] = TRIAL_MODULES) -> Work:
    if not isinstance(config, BaseModel):
        raise TypeError(f"a shared trial's config must be a pydantic model, not {type(config).__name__}")
    kind = type(config)
    return Work(name_of(function, modules), f"{kind.__module__}:{kind.__qualname__}", config.model_dump_json())


class _Renewer(threading.Thread):
    """Renews the lease of the trial this worker is running, every heartbeat."""

    def __init__(self, trials: TrialStore, interval_s: float) -> None:
        super().__init__(name="keepout-trial-heartbeat", daemon=True)
        self.trials, self.interval_s = trials, interval_s
        self.claimed: list[ClaimedTrial] = []
        self.done = threading.Event()
        self._lock = threading.Lock()

    def __enter__(self) -> _Renewer:
        self.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.done.set()
        self.join(timeout=self.interval_s + 5.0)

    def holding(self, claimed: ClaimedTrial | None) -> None:
        with self._lock:
            self.claimed = [claimed] if claimed else []

    def run(self) -> None:
        while not self.done.wait(self.interval_s):
            with self._lock:
                claimed = list(self.claimed)
            try:
                self.trials.heartbeat(claimed)
            except StorageError as error:  # the lease lapses if this lasts, and another worker takes the trial
                _log.warning("renewing the lease of a shared trial failed: %s", error)
            except Exception:  # never die silently: a lease that is not renewed hands the trial to another worker
                _log.exception("renewing the lease of a shared trial raised")


def _run_claimed(claimed: ClaimedTrial, function: TrialFunction, config: Any, trials: TrialStore) -> None:
    try:
        outcome, error = json.dumps(function(config, claimed.trial)), False
    except Exception as raised:
        _log.exception("trial %d of job %s raised", claimed.index, claimed.job_id)
        outcome, error = f"{type(raised).__name__}: {raised}", True
    _store(claimed, outcome, trials, error=error)


def _retrying(what: str, call: Callable[[], _T]) -> _T:
    """``call``, retried while the store does not answer (e.g. the database restarting)."""
    for attempt in range(_STORE_ATTEMPTS):
        try:
            return call()
        except StorageError as trouble:
            if attempt == _STORE_ATTEMPTS - 1:
                raise
            _log.warning("%s: the store did not answer (%s); retrying", what, trouble)
            time.sleep(_STORE_RETRY_S)
    raise AssertionError("unreachable")


def _store(claimed: ClaimedTrial, outcome: str, trials: TrialStore, *, error: bool) -> None:
    """A trial's row (or what it raised), retried while the store does not answer."""
    for attempt in range(_STORE_ATTEMPTS):
        try:
            trials.finish(claimed, outcome, error=error)
            return
        except StorageError as trouble:
            if attempt == _STORE_ATTEMPTS - 1:  # its lease lapses, and the trial is run again
                _log.warning("could not store trial %d of job %s: %s", claimed.index, claimed.job_id, trouble)
            else:
                time.sleep(_STORE_RETRY_S)


class SharedTrials:
    """core's TrialRunner over the job store, for the run of job ``job_id`` under the job claim ``job_claim``."""

    def __init__(self, trials: TrialStore, job_id: str, job_claim: str, leases: Leases, announce: Callable[[int], None], *,
                 modules: Sequence[str] = TRIAL_MODULES) -> None:
        self.trials, self.job_id, self.job_claim, self.leases, self.announce = trials, job_id, job_claim, leases, announce
        self.worker = job_claim.rsplit(":", 1)[0]
        self.modules = tuple(modules)

    def __call__(self, function: TrialFunction, config: Any, trials: Sequence[Trial], *, workers: int = 1,
                 progress: Progress | None = None, should_stop: ShouldStop | None = None) -> tuple[list[dict], bool]:
        work = work_of(function, config, self.modules)
        done_before = _retrying(f"job {self.job_id}: opening its trials", lambda: self.trials.open(self.job_id, work, trials))
        if done_before:
            _log.info("job %s resumes with %d of its %d trials done", self.job_id, done_before, len(trials))
        if len(trials) - done_before > 1:
            self.announce(len(trials) - done_before - 1)
        stopped_at: float | None = None
        reported, waiting = -1, False
        with _Renewer(self.trials, self.leases.heartbeat_s) as renewer:
            while True:
                try:
                    counts = self.trials.counts(self.job_id, stale_before=self.leases.stale_before(),
                                                max_attempts=self.leases.max_attempts)
                    if stopped_at is None and (counts.errors or counts.lost):
                        if counts.errors:
                            index, raised = counts.errors[0]
                            raise TrialFailed(f"trial {index} raised {raised}")
                        raise TrialFailed(f"trial {counts.lost[0]} lost its worker {self.leases.max_attempts} times")
                    # Reported while waiting too: the report is where a cancel is heard (the store refuses it),
                    # and a cancelled job's trials can no longer be claimed, so no trial would end the wait.
                    if progress is not None and (counts.done != reported or waiting):
                        reported = counts.done
                        progress(counts.done, counts.total)
                    if stopped_at is not None:
                        if counts.settled_when_stopping or time.monotonic() - stopped_at > STOP_WAIT_S:
                            break
                    elif counts.settled:
                        if not counts.dropped:
                            break
                        # Left unrun by a run this one took over from: this run finishes them.
                        self.trials.reopen_dropped(self.job_id)
                        continue
                    if stopped_at is None and should_stop is not None and should_stop():
                        # The running ones finish and are kept; the rest are left unrun. Retried with the loop
                        # if the store does not answer, so helpers never go on with a stopped run's trials.
                        self.trials.drop_pending(self.job_id, self.job_claim)
                        stopped_at = time.monotonic()
                        continue
                    claimed = None if stopped_at is not None else self.trials.claim(
                        self.worker, stale_before=self.leases.stale_before(), max_attempts=self.leases.max_attempts,
                        job_id=self.job_id)
                except StorageError as error:  # e.g. the database restarting: the trials stay where they are
                    _log.warning("job %s: the shared trials' store did not answer (%s); retrying", self.job_id, error)
                    time.sleep(_STORE_RETRY_S)
                    continue
                waiting = claimed is None
                if claimed is None:
                    time.sleep(_POLL_S)  # helpers are running the rest
                    continue
                renewer.holding(claimed)
                _run_claimed(claimed, function, config, self.trials)
                renewer.holding(None)
        rows = _retrying(f"job {self.job_id}: reading its trials", lambda: self.trials.rows(self.job_id))
        return [json.loads(row) for row in rows], stopped_at is not None


def help_with_trials(trials: TrialStore, worker: str, leases: Leases, *, job_id: str | None = None, slice_s: float = HELP_SLICE_S,
                     should_yield: Callable[[], bool] | None = None, wait_for_kernels: bool = False,
                     modules: Sequence[str] = TRIAL_MODULES) -> tuple[int, bool]:
    """Run other jobs' trials (``job_id``'s, or any running job's) for up to ``slice_s``, stopping early
    when ``should_yield`` says other work waits. Returns (trials run, whether the slice ran out with
    trials possibly left).

    Trials run only once the Riccati kernels are (so who ran a trial, and when, changes no row): with
    ``wait_for_kernels`` this waits for them (a helper asked by message, whose process is still loading
    them), else it helps with none (an idle worker, which serves jobs meanwhile and asks again later).
    """
    if not kernels.available():
        if not wait_for_kernels:
            return 0, False
        kernels.wait_until_available()
    started = time.monotonic()
    count, more = _help(trials, worker, leases, job_id=job_id, slice_s=slice_s, should_yield=should_yield, modules=modules)
    if count:
        _log.info("worker %s ran %d shared trial(s) in %.1f s%s", worker, count, time.monotonic() - started,
                  f" of job {job_id}" if job_id else "")
    return count, more


def _help(trials: TrialStore, worker: str, leases: Leases, *, job_id: str | None, slice_s: float,
          should_yield: Callable[[], bool] | None, modules: Sequence[str]) -> tuple[int, bool]:
    started, count = time.monotonic(), 0
    loaded: dict[str, tuple[Any, Any]] = {}
    with _Renewer(trials, leases.heartbeat_s) as renewer:
        while True:
            if count and time.monotonic() - started > slice_s:  # at least one trial a call: no spinning
                return count, True
            if count and should_yield is not None and should_yield():
                return count, False
            claimed = trials.claim(worker, stale_before=leases.stale_before(), max_attempts=leases.max_attempts, job_id=job_id)
            if claimed is None:
                return count, False
            if claimed.job_id not in loaded:
                work = trials.work(claimed.job_id)
                if work is None:  # its job was deleted meanwhile
                    continue
                try:
                    config = resolve(work.config_type, ("schemas.", *modules), model=True).model_validate_json(work.config)
                    loaded[claimed.job_id] = (resolve(work.function, modules), config)
                except Exception as error:  # a worker of another version, say: the trial is the coordinator's to report
                    _log.exception("cannot run the trials of job %s", claimed.job_id)
                    _store(claimed, f"{type(error).__name__}: {error}", trials, error=True)
                    continue
            function, config = loaded[claimed.job_id]
            renewer.holding(claimed)
            _run_claimed(claimed, function, config, trials)
            renewer.holding(None)
            count += 1
