"""Learning through the API, on the paper's noiseless trajectories."""

from __future__ import annotations

import pytest
from rerun.chunk import RrdReader

from tests.service.scenarios import infeasible_scenario, paper_learn_request
from tests.service.server import SOLVE_ENTITIES, submit, verify_rrd, wait_for

# Noiseless data: the paper's (omega, rho) are recovered to this relative error.
RECOVERY_REL_TOL = 1e-3


def test_learn_on_noiseless_paper_data_recovers_the_parameters(client, tmp_path):
    job = submit(client, "/v1/learn", paper_learn_request())
    assert job["kind"] == "learn"
    done = wait_for(client, job["id"], timeout=60.0)
    assert done["status"] == "succeeded", f"{done} {client.get(done['links']['result']).text}"

    result = client.get(done["links"]["result"]).json()
    assert result["status"] in ("converged", "max_iterations"), result["message"]
    (plane,) = result["hyperplanes"]
    assert (plane["ego"], plane["obstacle"]) == ("r1", "r2")
    assert plane["rotation_rate_rad_s"] == pytest.approx(0.015, rel=RECOVERY_REL_TOL)
    assert plane["koz_radius_m"] == pytest.approx(30.0, rel=RECOVERY_REL_TOL)

    path = tmp_path / "learn.rrd"
    path.write_bytes(client.get(done["links"]["recording"]).content)
    verify_rrd(path)
    entities = {chunk.entity_path for chunk in RrdReader(path).stream()}
    assert {"/world/observed/r1", "/world/observed/r2", "/world/learned/r1", "/world/learned/r2", "/plots/loss"} <= entities
    assert SOLVE_ENTITIES <= entities, "a learn recording also shows the learned equilibrium"
    loss_timelines = {name for chunk in RrdReader(path).stream() if chunk.entity_path == "/plots/loss" for name in chunk.timeline_names}
    assert "iteration" in loss_timelines


def test_learn_whose_initial_game_cannot_be_solved_is_a_failed_job_with_its_cause(client):
    request = {"scenario": infeasible_scenario(), "observation": paper_learn_request()["observation"]}
    done = wait_for(client, submit(client, "/v1/learn", request)["id"], timeout=60.0)
    assert done["status"] == "failed", done
    response = client.get(done["links"]["result"])
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["type"].endswith("invalid-model") and body["status"] == response.status_code == 422
    assert "initial guess cannot be solved" in body["detail"]
    assert body["detail"] and body["detail"] == done["message"]
    assert client.get(done["links"]["recording"]).status_code == 404
