"""A run that raises becomes a failed job whose problem document names the cause (no server needed)."""

from __future__ import annotations

import json

import pytest

import core
from core.errors import InvalidModelError, SolverFaultError
from schemas import ScenarioLimits
from service.store import JobStore
from service.workers import WorkerConfig, run_job
from tests.builders import paper_scenario


@pytest.fixture
def setup(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3", synchronous="NORMAL")
    config = WorkerConfig(database_path=store.path, recordings_dir=tmp_path, limits=ScenarioLimits(),
                          recordings=True, log_level="warning")
    return store, config


@pytest.mark.parametrize("error,slug,status", [
    (SolverFaultError("every solver path failed at k=3"), "solver-fault", 500),
    (InvalidModelError("mass must be finite"), "invalid-model", 422),
    (RuntimeError("segfault-adjacent"), "internal-error", 500),
])
def test_a_raising_solve_fails_the_job_with_its_cause(setup, monkeypatch, error, slug, status):
    store, config = setup
    job, _ = store.submit("solve", json.dumps(paper_scenario()), {"soft": False})

    def explode(*args, **kwargs):
        raise error

    monkeypatch.setattr(core, "solve", explode)
    outcome = run_job(store.claim("w"), store, config)
    assert outcome.status == "failed"
    stored = store.outcome(job.id)
    problem = json.loads(stored.problem)
    assert stored.status == "failed" and problem["type"].endswith(slug) and problem["status"] == status
    assert str(error) in problem["detail"]
    assert store.get(job.id).message == problem["detail"]


def test_a_solved_job_stores_its_result_and_recording(setup):
    store, config = setup
    job, _ = store.submit("solve", json.dumps(paper_scenario()), {"soft": False})
    assert run_job(store.claim("w"), store, config).status == "succeeded"
    assert json.loads(store.outcome(job.id).result)["status"] == "solved"
    stored = store.recording_of(job.id)
    assert stored.job.status == "succeeded" and (config.recordings_dir / stored.recording).stat().st_size > 0
    assert not list(config.recordings_dir.glob("*.partial")), "only whole recordings are left"
