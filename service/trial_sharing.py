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
import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from core.experiments.trials import Progress, ShouldStop, Trial, TrialFunction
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
    if not function.__module__.startswith(tuple(modules)) or "<" in function.__qualname__:
        raise TypeError(f"{name} cannot be shared: only module-level functions of {', '.join(modules)} can")
    return name


def resolve(name: str, modules: Sequence[str] = TRIAL_MODULES) -> Any:
    module, _, qualname = name.partition(":")
    if not module.startswith(tuple(modules)) or not qualname:
        raise TrialFailed(f"{name!r} is not something a shared trial may call")
    target: Any = importlib.import_module(module)
    for part in qualname.split("."):
        target = getattr(target, part)
    return target


def work_of(function: TrialFunction, config: Any, modules: Sequence[str] = TRIAL_MODULES) -> Work:
    if not isinstance(config, BaseModel):
        raise TypeError(f"a shared trial's config must be a pydantic model, not {type(config).__name__}")
    kind = type(config)
    return Work(name_of(function, modules), f"{kind.__module__}:{kind.__qualname__}", config.model_dump_json())


class _Renewer(threading.Thread):
    """Renews the leases of the trials this worker is running, every heartbeat."""

    def __init__(self, trials: TrialStore, interval_s: float) -> None:
        super().__init__(name="keepout-trial-heartbeat", daemon=True)
        self.trials, self.interval_s = trials, interval_s
        self.claims: set[str] = set()
        self.done = threading.Event()
        self._lock = threading.Lock()

    def __enter__(self) -> _Renewer:
        self.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.done.set()

    def holding(self, claim: str | None) -> None:
        with self._lock:
            self.claims = {claim} if claim else set()

    def run(self) -> None:
        while not self.done.wait(self.interval_s):
            with self._lock:
                claims = list(self.claims)
            try:
                self.trials.heartbeat(claims)
            except StorageError as error:  # the lease lapses if this lasts, and another worker takes the trial
                _log.warning("renewing the lease of a shared trial failed: %s", error)


def _run_claimed(claimed: ClaimedTrial, function: TrialFunction, config: Any, trials: TrialStore) -> None:
    try:
        outcome, error = json.dumps(function(config, claimed.trial)), False
    except Exception as raised:
        _log.exception("trial %d of job %s raised", claimed.index, claimed.job_id)
        outcome, error = f"{type(raised).__name__}: {raised}", True
    _store(claimed, outcome, trials, error=error)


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
    """core's TrialRunner over the job store, for the run of job ``job_id`` on worker ``worker``."""

    def __init__(self, trials: TrialStore, job_id: str, worker: str, leases: Leases, announce: Callable[[int], None], *,
                 modules: Sequence[str] = TRIAL_MODULES) -> None:
        self.trials, self.job_id, self.worker, self.leases, self.announce = trials, job_id, worker, leases, announce
        self.modules = tuple(modules)

    def __call__(self, function: TrialFunction, config: Any, trials: Sequence[Trial], *, workers: int = 1,
                 progress: Progress | None = None, should_stop: ShouldStop | None = None) -> tuple[list[dict], bool]:
        done_before = self.trials.open(self.job_id, work_of(function, config, self.modules), trials)
        if done_before:
            _log.info("job %s resumes with %d of its %d trials done", self.job_id, done_before, len(trials))
        if len(trials) - done_before > 1:
            self.announce(len(trials) - done_before - 1)
        stopped, reported, waiting = False, -1, False
        with _Renewer(self.trials, self.leases.heartbeat_s) as renewer:
            while True:
                try:
                    counts = self.trials.counts(self.job_id, stale_before=self.leases.stale_before(),
                                                max_attempts=self.leases.max_attempts)
                    if counts.errors:
                        index, raised = counts.errors[0]
                        raise TrialFailed(f"trial {index} raised {raised}")
                    if counts.lost:
                        raise TrialFailed(f"trial {counts.lost[0]} lost its worker {self.leases.max_attempts} times")
                    # Reported while waiting too: the report is where a cancel is heard (the store refuses it),
                    # and a cancelled job's trials can no longer be claimed, so no trial would end the wait.
                    if progress is not None and (counts.done != reported or waiting):
                        reported = counts.done
                        progress(counts.done, counts.total)
                    if counts.settled or (stopped and counts.settled_when_stopping):
                        break
                    if not stopped and should_stop is not None and should_stop():
                        stopped = True
                        self.trials.drop_pending(self.job_id)  # the running ones finish, and are kept
                        continue
                    claimed = None if stopped else self.trials.claim(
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
                renewer.holding(claimed.claim)
                _run_claimed(claimed, function, config, self.trials)
                renewer.holding(None)
        return [json.loads(row) for row in self.trials.rows(self.job_id)], stopped


def help_with_trials(trials: TrialStore, worker: str, leases: Leases, *, job_id: str | None = None, slice_s: float = HELP_SLICE_S,
                     should_yield: Callable[[], bool] | None = None, modules: Sequence[str] = TRIAL_MODULES) -> tuple[int, bool]:
    """Run other jobs' trials (``job_id``'s, or any running job's) for up to ``slice_s``, stopping early
    when ``should_yield`` says other work waits. Returns (trials run, whether the slice ran out with
    trials possibly left)."""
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
                    config = resolve(work.config_type, ("schemas.", *modules)).model_validate_json(work.config)
                    loaded[claimed.job_id] = (resolve(work.function, modules), config)
                except Exception as error:  # a worker of another version, say: the trial is the coordinator's to report
                    _log.exception("cannot run the trials of job %s", claimed.job_id)
                    _store(claimed, f"{type(error).__name__}: {error}", trials, error=True)
                    continue
            function, config = loaded[claimed.job_id]
            renewer.holding(claimed.claim)
            _run_claimed(claimed, function, config, trials)
            renewer.holding(None)
            count += 1
