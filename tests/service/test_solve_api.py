"""Submit, poll and fetch solves through a real server; recordings verified by rerun itself."""

from __future__ import annotations

import numpy as np
from rerun.chunk import RrdReader

from tests.builders import paper_scenario
from tests.service.scenarios import infeasible_scenario
from tests.service.server import SOLVE_ENTITIES, entity_paths, submit, verify_rrd, wait_for

# Hyperplane rows hold to the solver's tolerance; a planar distance below rho by more is a collision.
SEPARATION_TOLERANCE_M = 1e-6


def test_paper_scenario_solves_collision_free_with_a_verified_recording(client, tmp_path):
    scenario = paper_scenario()
    response = client.post("/v1/solve", json=scenario)
    assert response.status_code == 202, response.text
    job = response.json()
    assert response.headers["location"] == f"/v1/jobs/{job['id']}" == job["links"]["self"]
    assert job["kind"] == "solve" and job["status"] in ("queued", "running", "succeeded")

    done = wait_for(client, job["id"])
    assert done["status"] == "succeeded", done
    assert done["progress"] == 1.0 and done["started_at"] and done["finished_at"]

    result = client.get(done["links"]["result"])
    assert result.status_code == 200 and result.headers["content-type"] == "application/json"
    body = result.json()
    assert body["status"] == "solved", body["message"]
    robots = {robot["id"]: np.array(robot["positions_m"]) for robot in body["robots"]}
    assert all(len(p) == scenario["steps"] + 1 for p in robots.values())
    radius = scenario["hyperplanes"][0]["koz_radius_m"]
    distances = np.linalg.norm(robots["r1"][1:] - robots["r2"][1:], axis=1)
    assert distances.min() >= radius - SEPARATION_TOLERANCE_M, f"robots come {distances.min():.3f} m apart, KOZ {radius} m"
    assert body["hyperplanes"][0]["min_margin_m"] >= -SEPARATION_TOLERANCE_M

    recording = client.get(done["links"]["recording"])
    assert recording.status_code == 200
    assert recording.headers["content-type"] == "application/octet-stream"
    path = tmp_path / "paper.rrd"
    path.write_bytes(recording.content)
    verify_rrd(path)
    reader = RrdReader(path)
    assert [store.recording_id for store in reader.recordings()] == [job["id"]]
    assert len(reader.blueprints()) == 1, "a default blueprint is part of the file"
    assert SOLVE_ENTITIES <= entity_paths(path)


def test_infeasible_scenario_is_a_succeeded_job_carrying_the_reasons(client):
    job = wait_for(client, submit(client, "/v1/solve", infeasible_scenario())["id"])
    assert job["status"] == "succeeded", job
    body = client.get(job["links"]["result"]).json()
    assert body["status"] == "infeasible"
    assert "inside koz_radius_m" in body["message"] and body["violations"]


def test_soft_query_returns_the_least_violating_plan(client):
    job = wait_for(client, submit(client, "/v1/solve?soft=true", infeasible_scenario())["id"])
    body = client.get(job["links"]["result"]).json()
    assert body["status"] == "infeasible" and len(body["robots"]) == 2, "soft mode returns a plan with the violations"


def test_jobs_list_newest_first_with_filters_and_cursor(client):
    ids = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(3)]
    first = client.get("/v1/jobs", params={"kind": "solve", "limit": 2}).json()
    assert [job["id"] for job in first["data"]] == ids[::-1][:2]
    second = client.get("/v1/jobs", params={"kind": "solve", "limit": 1, "cursor": first["next_cursor"]}).json()
    assert second["data"][0]["id"] == ids[0]
    assert client.get("/v1/jobs", params={"kind": "learn", "status": "running"}).json()["data"] == []
    for job_id in ids:
        wait_for(client, job_id)
