"""DELETE /v1/jobs/{id}: a queued job is cancelled at once, a running one stops within 1 s."""

from __future__ import annotations

import time

from tests.builders import paper_scenario
from tests.service.scenarios import slow_scenario
from tests.service.server import metric, submit, wait_for

STOP_DEADLINE_S = 1.0


def test_cancel_queued_and_running_jobs(client):
    # Two slow jobs occupy both workers, so a third one stays queued.
    blockers = [submit(client, "/v1/solve", slow_scenario(steps))["id"] for steps in (2000, 1999)]
    for job_id in blockers:
        wait_for(client, job_id, ("running",), timeout=10.0)
    queued = submit(client, "/v1/solve", paper_scenario())["id"]
    assert client.get(f"/v1/jobs/{queued}").json()["status"] == "queued"

    response = client.delete(f"/v1/jobs/{queued}")
    assert response.status_code == 200, response.text
    assert response.json()["status"] == "cancelled" and response.json()["finished_at"]
    assert client.get(f"/v1/jobs/{queued}/result").status_code == 409

    kills_before = metric(client, "keepout_worker_restarts_total", reason="cancel")
    started = time.monotonic()
    response = client.delete(f"/v1/jobs/{blockers[0]}")
    assert response.status_code == 200 and response.json()["status"] == "cancelled", response.text
    while metric(client, "keepout_worker_restarts_total", reason="cancel") < kills_before + 1:
        assert time.monotonic() - started < STOP_DEADLINE_S, "the running job's worker was not stopped within 1 s"
        time.sleep(0.02)

    client.delete(f"/v1/jobs/{blockers[1]}")
    # The replacement workers run new jobs, and the cancelled ones never turn into results.
    after = wait_for(client, submit(client, "/v1/solve", paper_scenario())["id"], timeout=20.0)
    assert after["status"] == "succeeded"
    for job_id in (queued, *blockers):
        assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "cancelled"
        assert client.get(f"/v1/jobs/{job_id}/recording.rrd").status_code == 404


def test_cancel_of_a_finished_job_is_409_and_purge_deletes_it(client):
    job = wait_for(client, submit(client, "/v1/solve", paper_scenario())["id"])
    response = client.delete(f"/v1/jobs/{job['id']}")
    assert response.status_code == 409 and response.json()["type"].endswith("job-already-finished")
    assert client.delete(f"/v1/jobs/{job['id']}", params={"purge": "true"}).status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert client.get(f"/v1/jobs/{job['id']}/recording.rrd").status_code == 404
