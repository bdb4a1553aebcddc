"""A run that raises becomes a failed job whose problem document names the cause (no server needed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import core
from schemas import ScenarioLimits
from service.store import JobStore, StorageError
from service.workers import WorkerConfig, retirement_reason, rss_bytes, run_job
from tests.builders import paper_scenario
from tests.service.scenarios import paper_learn_request


@pytest.fixture
def setup(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3", synchronous="NORMAL")
    config = WorkerConfig(database_url=store.url, data_dir=tmp_path, limits=ScenarioLimits(), log_level="warning")
    return store, config


def _stored_problem(store, job_id):
    stored = store.outcome(job_id)
    assert stored.status == "failed"
    return json.loads(stored.problem)


def test_a_solve_no_path_can_answer_fails_the_job_as_a_solver_fault(setup, monkeypatch):
    from core.forward.solvers import shape_solvers
    from tests.builders import stopping_at_max_iterations

    for name in ("solve_riccati", "solve_piqp", "solve_ipopt"):  # core then answers 'failed'
        monkeypatch.setattr(shape_solvers.Solvers, name, stopping_at_max_iterations(getattr(shape_solvers.Solvers, name)))
    store, config = setup
    scenario = paper_scenario()
    for robot in scenario["robots"]:
        robot["control_weight"] = 1e-8  # so the message also names the badly conditioned weights
    job, _ = store.submit("solve", json.dumps(scenario), {"soft": False})
    assert run_job(store.claim("w"), store, config).status == "failed"
    problem = _stored_problem(store, job.id)
    assert problem["type"].endswith("solver-fault") and problem["status"] == 500
    assert "badly conditioned" in problem["detail"] and store.get(job.id).message == problem["detail"]


def test_a_learn_whose_initial_game_is_infeasible_fails_the_job_as_invalid(setup):
    store, config = setup
    request = paper_learn_request()
    request["scenario"]["hyperplanes"][0]["koz_radius_m"] = 500.0  # wider than the robots' whole trip
    job, _ = store.submit("learn", json.dumps(request), {})
    assert run_job(store.claim("w"), store, config).status == "failed"
    problem = _stored_problem(store, job.id)
    assert problem["type"].endswith("invalid-model") and problem["status"] == 422
    assert "initial guess cannot be solved" in problem["detail"]


def test_an_unexpected_exception_fails_the_job_without_leaking_its_text(setup, monkeypatch):
    store, config = setup
    job, _ = store.submit("solve", json.dumps(paper_scenario()), {"soft": False})

    def explode(*args, **kwargs):
        raise RuntimeError("/srv/secret/path.py exploded")

    monkeypatch.setattr(core, "solve", explode)
    assert run_job(store.claim("w"), store, config).status == "failed"
    problem = _stored_problem(store, job.id)
    assert problem["type"].endswith("internal-error") and problem["status"] == 500
    assert "secret" not in problem["detail"] and "RuntimeError" not in problem["detail"]
    assert job.id in problem["detail"] and store.get(job.id).message == problem["detail"]


def test_a_solved_job_stores_its_result_and_writes_no_recording(setup, tmp_path):
    store, config = setup
    job, _ = store.submit("solve", json.dumps(paper_scenario()), {"soft": False})
    assert run_job(store.claim("w"), store, config).status == "succeeded"
    assert json.loads(store.outcome(job.id).result)["status"] == "solved"
    # Recordings are rendered on download in a process of their own, never in the long-lived worker.
    assert not list(tmp_path.rglob("*.rrd*"))


def test_a_result_the_store_cannot_take_is_kept_and_stored_once_it_can(setup, monkeypatch):
    store, config = setup
    job, _ = store.submit("solve", json.dumps(paper_scenario()), {"soft": False})
    real_finish, attempts, stalls = store.finish, [], []

    def full_twice(*args, **kwargs):
        attempts.append(1)
        if len(attempts) <= 2:
            raise StorageError("database or disk is full", full=True)
        return real_finish(*args, **kwargs)

    monkeypatch.setattr(store, "finish", full_twice)
    monkeypatch.setattr("service.workers._STORAGE_RETRY_FIRST_S", 0.001)
    outcome = run_job(store.claim("w"), store, config, on_stall=lambda: stalls.append(1))
    assert outcome.status == "succeeded" and len(attempts) == 3
    assert stalls == [1], "the supervisor is told once that the run waits for the store"
    assert json.loads(store.outcome(job.id).result)["status"] == "solved"


def test_a_learn_request_stored_with_explicit_nulls_still_runs(setup):
    store, config = setup
    request = {**paper_learn_request(), "demonstrations": None}
    request["learn"] = {"method": "adam", "max_iterations": 2}
    job, _ = store.submit("learn", json.dumps(request), {})
    assert run_job(store.claim("w"), store, config).status == "succeeded", store.get(job.id).message


def test_a_worker_retires_after_its_job_count_or_memory_ceiling():
    config = WorkerConfig(database_url="sqlite:///unused", data_dir=Path("unused"), limits=ScenarioLimits(), log_level="warning",
                          max_jobs=3, max_rss_mb=100.0)
    assert retirement_reason(config, 2, 50 * 2**20) is None
    assert "worker_max_jobs = 3" in retirement_reason(config, 3, 50 * 2**20)
    assert "worker_max_rss_mb = 100" in retirement_reason(config, 1, 101 * 2**20)
    unlimited = WorkerConfig(database_url="sqlite:///unused", data_dir=Path("unused"), limits=ScenarioLimits(), log_level="warning")
    assert retirement_reason(unlimited, 10**9, 10**12) is None
    assert rss_bytes() > 10 * 2**20, "this process's own resident memory, from /proc"
