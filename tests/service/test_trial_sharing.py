"""Experiment trials shared out over workers through the job store (service.trial_sharing), on SQLite and
the real PostgreSQL: the rows are those of a run in one process whoever ran them, a lapsed lease is
taken over, a trial that keeps killing its worker fails the run naming it, a stopped run resumes with
the trials done, and nothing outside core.experiments can be called from what the database holds.

Helpers are threads here (each with a worker name of its own); service tests run them as processes.
Orders are forced by events, not by timing.
"""

from __future__ import annotations

import threading
import time

import pytest
import sqlalchemy as sa
from pydantic import BaseModel

from core.experiments.trials import Trial, run_trials, trials_of
from service.storage.errors import StorageError
from service.storage.tables import experiment_trials, jobs
from service.store import JobStore
from service.trial_sharing import Leases, SharedTrials, TrialFailed, help_with_trials, resolve, work_of
from service.trial_store import TrialStore

HERE = ("core.experiments.", "tests.service.")
LEASES = Leases(heartbeat_s=0.2, lease_s=1.0, max_attempts=2)
EVENT_TIMEOUT_S = 30.0


class Config(BaseModel):
    offset: int = 0
    fail_at: int | None = None


RAN: list[tuple[str, int]] = []  # (thread, trial seed) of every call, across the test's threads
def trial_row(config: Config, trial: Trial) -> dict:
    RAN.append((threading.current_thread().name, trial.seed))
    if config.fail_at == trial.repetition:
        raise ValueError(f"trial {trial.repetition} refuses")
    return {"level": trial.level, "repetition": trial.repetition, "value": trial.seed % 1000 + config.offset}


STARTED: list[str] = []  # the thread of every trial started, in order


def waits_for_a_helper(config: Config, trial: Trial) -> dict:
    """Each side's first trial waits for the other side: the coordinator's (the main thread's) until a helper
    has finished one, a helper's until the coordinator has started one. So both run trials, however the
    threads are scheduled."""
    me = threading.current_thread().name
    first = me not in STARTED
    STARTED.append(me)
    if first:
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while not (any(name == "helper" for name, _ in RAN) if me == "MainThread" else "MainThread" in STARTED):
            assert time.monotonic() < deadline, f"{me} waited in vain for the other side"
            time.sleep(0.01)
    return trial_row(config, trial)


@pytest.fixture(autouse=True)
def _fresh_records():
    RAN.clear()
    STARTED.clear()


def _running_job(store: JobStore, worker: str = "coordinator") -> str:
    job = store.submit("experiment", "{}", {})[0]
    assert store.claim_job(job.id, worker) is not None
    return job.id


def _job_claim(store: JobStore, job_id: str) -> str:
    with store.reading() as db:
        return db.execute(sa.select(jobs.c.claim).where(jobs.c.id == job_id)).scalar_one()


def _coordinator(store: JobStore, job_id: str, announce=lambda count: None, trials: TrialStore | None = None) -> SharedTrials:
    return SharedTrials(trials or TrialStore(store), job_id, _job_claim(store, job_id), LEASES, announce, modules=HERE)


def _helper(store: JobStore, name: str, job_id: str, results: list) -> threading.Thread:
    def work() -> None:
        results.append(help_with_trials(TrialStore(store), name, LEASES, job_id=job_id, modules=HERE))
    return threading.Thread(target=work, name=name)


def _claims(store: JobStore, job_id: str) -> dict[int, tuple[str, int]]:
    with store.reading() as db:
        rows = db.execute(sa.select(experiment_trials.c.trial_index, experiment_trials.c.claim, experiment_trials.c.attempts)
                          .where(experiment_trials.c.job_id == job_id)).all()
    return {index: (claim.rsplit(":", 1)[0] if claim else "", attempts) for index, claim, attempts in rows}


def test_a_helper_and_the_coordinator_share_the_trials_and_the_rows_are_a_single_process_run(store):
    job_id = _running_job(store)
    trials = trials_of(11, 3, 4)
    helpers: list[threading.Thread] = []
    results: list = []

    def announce(count: int) -> None:
        assert count == len(trials) - 1
        helpers.append(_helper(store, "helper", job_id, results))
        helpers[-1].start()

    rows, stopped = _coordinator(store, job_id, announce)(waits_for_a_helper, Config(offset=5), trials)
    for helper in helpers:
        helper.join(EVENT_TIMEOUT_S)
    expected, _ = run_trials(trial_row, Config(offset=5), trials)
    assert (rows, stopped) == (expected, False)
    # Each trial ran once, some on each side, and the store says who ran which.
    assert sorted(seed for _, seed in RAN[:len(trials)]) == sorted(t.seed for t in trials) and len(RAN) == 2 * len(trials)
    ran_by = {name for name, _ in RAN[:len(trials)]}
    assert ran_by == {"MainThread", "helper"}
    assert {worker for worker, _ in _claims(store, job_id).values()} == {"coordinator", "helper"}
    assert results and results[0][0] == sum(name == "helper" for name, _ in RAN[:len(trials)])


def test_progress_rises_to_the_total_and_a_second_run_of_the_same_work_runs_nothing_again(store):
    job_id = _running_job(store)
    trials = trials_of(3, 2, 3)
    seen: list[tuple[int, int]] = []
    rows, stopped = _coordinator(store, job_id)(trial_row, Config(), trials, progress=lambda done, total: seen.append((done, total)))
    assert not stopped and len(rows) == 6
    assert seen[0] == (0, 6) and seen[-1] == (6, 6) and [d for d, _ in seen] == sorted(d for d, _ in seen)
    RAN.clear()
    again, _ = _coordinator(store, job_id)(trial_row, Config(), trials)
    assert again == rows and RAN == []  # resumed with every trial done: nothing re-run
    RAN.clear()
    other, _ = _coordinator(store, job_id)(trial_row, Config(offset=1), trials)
    assert len(RAN) == 6 and [r["value"] for r in other] == [r["value"] + 1 for r in rows]  # other work: run afresh


def test_a_stopped_run_keeps_a_prefix_and_its_next_run_resumes_with_those_trials_done(store):
    job_id = _running_job(store)
    trials = trials_of(5, 1, 8)
    calls = []
    rows, stopped = _coordinator(store, job_id)(trial_row, Config(), trials,
                                                progress=lambda done, total: calls.append(done), should_stop=lambda: len(calls) > 3)
    assert stopped and [r["repetition"] for r in rows] == [0, 1, 2]
    RAN.clear()
    rest, stopped = _coordinator(store, job_id)(trial_row, Config(), trials)
    assert not stopped and [r["repetition"] for r in rest] == list(range(8))
    assert sorted(seed for _, seed in RAN) == sorted(t.seed for t in trials[3:])  # only the dropped ones ran


def test_a_trial_whose_lease_lapsed_is_taken_over_and_stored_once(store):
    job_id = _running_job(store)
    trials = trials_of(9, 1, 3)
    shared_store = TrialStore(store)
    shared_store.open(job_id, work_of(trial_row, Config(), HERE), trials)
    vanished = shared_store.claim("vanished", stale_before=0.0, max_attempts=2, job_id=job_id)
    assert vanished is not None and vanished.index == 0
    rows, _ = _coordinator(store, job_id)(trial_row, Config(), trials)  # waits out the 1 s lease, then takes it over
    assert [r["repetition"] for r in rows] == [0, 1, 2]
    assert _claims(store, job_id)[0] == ("coordinator", 2)
    # The vanished worker's late answer is fenced off: the row stays the coordinator's.
    assert shared_store.finish(vanished, '{"late": true}') is False
    assert shared_store.rows(job_id)[0] != '{"late": true}'


def test_a_trial_that_kills_its_worker_every_time_fails_the_run_naming_it(store):
    job_id = _running_job(store)
    trials = trials_of(9, 1, 2)
    shared_store = TrialStore(store)
    shared_store.open(job_id, work_of(trial_row, Config(), HERE), trials)
    for worker in ("first", "second"):  # two claims, both vanished (max_attempts = 2)
        assert shared_store.claim(worker, stale_before=time.time() + 10, max_attempts=2, job_id=job_id).index == 0
    time.sleep(LEASES.lease_s + 0.1)
    with pytest.raises(TrialFailed, match="trial 0 lost its worker 2 times"):
        _coordinator(store, job_id)(trial_row, Config(), trials)


def test_a_trial_that_raises_on_a_helper_fails_the_run_with_what_it_raised(store):
    job_id = _running_job(store)
    trials = trials_of(2, 1, 3)
    shared_store = TrialStore(store)
    shared_store.open(job_id, work_of(trial_row, Config(fail_at=1), HERE), trials)
    assert help_with_trials(shared_store, "helper", LEASES, job_id=job_id, modules=HERE) == (3, False)
    with pytest.raises(TrialFailed, match="trial 1 raised ValueError: trial 1 refuses"):
        _coordinator(store, job_id)(trial_row, Config(fail_at=1), trials)


def test_a_cancelled_or_finished_job_lends_no_trials_to_helpers(store):
    job_id = _running_job(store)
    trials = trials_of(2, 1, 3)
    shared_store = TrialStore(store)
    shared_store.open(job_id, work_of(trial_row, Config(), HERE), trials)
    assert shared_store.has_open()
    store.cancel(job_id)
    assert not shared_store.has_open()
    assert help_with_trials(shared_store, "helper", LEASES, modules=HERE) == (0, False) and RAN == []


def test_a_helper_gives_its_worker_back_when_other_work_waits_after_at_least_one_trial(store):
    job_id = _running_job(store)
    shared_store = TrialStore(store)
    shared_store.open(job_id, work_of(trial_row, Config(), HERE), trials_of(2, 1, 5))
    assert help_with_trials(shared_store, "helper", LEASES, should_yield=lambda: True, modules=HERE) == (1, False)
    assert help_with_trials(shared_store, "helper", LEASES, slice_s=0.0, modules=HERE) == (1, True)
    assert len(RAN) == 2


def test_only_module_level_functions_of_the_allowed_modules_and_pydantic_configs_are_shared():
    with pytest.raises(TypeError, match="cannot be shared"):
        work_of(trial_row, Config())  # tests.service is not core.experiments
    with pytest.raises(TypeError, match="cannot be shared"):
        work_of(lambda config, trial: {}, Config(), HERE)
    with pytest.raises(TypeError, match="pydantic model"):
        work_of(trial_row, {"offset": 1}, HERE)
    for name in ("os:system", "builtins:eval", "core.experimentsX.evil:run", "core.experiments.trials",
                 # what a module of core.experiments imports, or reaches through an attribute, is not its own
                 "core.experiments.run:import_module", "core.experiments.artifacts:Path.write_text",
                 "core.experiments.trials:np.load", "core.experiments.trials:no_such_function"):
        with pytest.raises(TrialFailed, match="is not something a shared trial may call"):
            resolve(name)
    assert resolve("core.experiments.trials:trials_of") is trials_of
    # A config type is a pydantic model defined in its module, and nothing else is.
    assert resolve("tests.service.test_trial_sharing:Config", HERE, model=True) is Config
    for name in ("tests.service.test_trial_sharing:trial_row", "tests.service.test_trial_sharing:BaseModel",
                 "tests.service.test_trial_sharing:Leases"):
        with pytest.raises(TrialFailed):
            resolve(name, HERE, model=True)


class _Reporter:
    """A run's progress to the store, unthrottled: a refused report (the job is no longer this claim's)
    asks the run to stop, as the workers' reporter does."""

    def __init__(self, store: JobStore, claim: str) -> None:
        self.store, self.claim, self.refused = store, claim, False

    def __call__(self, done: int, total: int) -> None:
        self.refused = self.refused or not self.store.report_progress(self.claim, done / total, f"{done}/{total}")


class _Signalling(TrialStore):
    """A trial store that says when its run has left its pending trials unrun."""

    def __init__(self, store: JobStore) -> None:
        super().__init__(store)
        self.dropped = threading.Event()

    def drop_pending(self, job_id: str, job_claim: str) -> None:
        super().drop_pending(job_id, job_claim)
        self.dropped.set()


TAKEN_OVER = threading.Event()
SUPERSEDED_DROPPED: list[threading.Event] = []


def paused_then_superseded(config: Config, trial: Trial) -> dict:
    """The first run's first trial outlasts its job's lease; the second run's first one lasts until the
    first run has stopped and left what was pending unrun."""
    me = threading.current_thread().name
    if me not in STARTED:
        STARTED.append(me)
        assert (TAKEN_OVER if me == "first" else SUPERSEDED_DROPPED[0]).wait(EVENT_TIMEOUT_S)
    return trial_row(config, trial)


def test_a_run_that_took_a_job_over_finishes_every_trial_whatever_the_superseded_run_does(store):
    """The superseded run (its worker paused past its lease) hears it is no longer the job's, stops and
    leaves its pending trials unrun, in the middle of the new run: the new run still runs all of them."""
    job = store.submit("experiment", "{}", {})[0]
    first = store.claim_job(job.id, "first")
    trials = trials_of(4, 1, 8)
    first_store = _Signalling(store)
    TAKEN_OVER.clear()
    SUPERSEDED_DROPPED[:] = [first_store.dropped]
    outcomes: dict[str, tuple[list[dict], bool]] = {}

    def run(name: str, claim: str, trial_store: TrialStore) -> None:
        reporter = _Reporter(store, claim)
        outcomes[name] = SharedTrials(trial_store, job.id, claim, LEASES, lambda count: None, modules=HERE)(
            paused_then_superseded, Config(), trials, progress=reporter, should_stop=lambda: reporter.refused)

    threads = [threading.Thread(target=run, args=("first", first.claim, first_store), name="first")]
    threads[0].start()
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while "first" not in STARTED:
        assert time.monotonic() < deadline
        time.sleep(0.01)
    second = store.claim_job(job.id, "second", stale_before=time.time() + 1, max_attempts=5)  # the lease lapsed
    assert second is not None
    threads.append(threading.Thread(target=run, args=("second", second.claim, TrialStore(store)), name="second"))
    threads[1].start()
    TAKEN_OVER.set()
    for thread in threads:
        thread.join(EVENT_TIMEOUT_S)
    assert first_store.dropped.is_set() and outcomes["first"][1] is True
    rows, stopped = outcomes["second"]
    expected, _ = run_trials(trial_row, Config(), trials)
    assert (rows, stopped) == (expected, False)


def test_a_stop_whose_first_drop_the_store_refuses_still_ends_with_the_trials_done(store):
    class Refusing(TrialStore):
        attempts = 0

        def drop_pending(self, job_id: str, job_claim: str) -> None:
            self.attempts += 1
            if self.attempts == 1:
                raise StorageError("the database is restarting")
            super().drop_pending(job_id, job_claim)

    job_id = _running_job(store)
    refusing = Refusing(store)
    done: list[int] = []
    rows, stopped = _coordinator(store, job_id, trials=refusing)(
        trial_row, Config(), trials_of(6, 1, 6), progress=lambda count, total: done.append(count), should_stop=lambda: done[-1] >= 2)
    assert stopped and refusing.attempts == 2 and [r["repetition"] for r in rows] == [0, 1]
    with store.reading() as db:
        left = db.execute(sa.select(experiment_trials.c.status, sa.func.count()).where(experiment_trials.c.job_id == job_id)
                          .group_by(experiment_trials.c.status)).all()
    assert dict(left) == {"done": 2, "dropped": 4}
