"""DELETE /v1/jobs/{id}: a queued job is cancelled at once and never runs; a running one has its worker killed.

Checked by the order of events, not by durations: the waits below are timeouts only (generous, so a
loaded machine cannot fail them), and each fails with a message naming the event that did not come.
"""

from __future__ import annotations

import time
from datetime import datetime

from tests.builders import paper_scenario
from tests.service.scenarios import slow_scenario
from tests.service.server import metric, submit, wait_for

EVENT_TIMEOUT_S = 60.0
POLL_S = 0.02


def _when(stamp: str | None) -> datetime | None:
    return None if stamp is None else datetime.fromisoformat(stamp)


def test_cancel_queued_and_running_jobs(client):
    # Two slow twins occupy both workers, so a third job stays queued.
    twins = [submit(client, "/v1/solve", slow_scenario(steps))["id"] for steps in (2000, 1999)]
    for job_id in twins:
        wait_for(client, job_id, ("running",), timeout=EVENT_TIMEOUT_S)
    queued = submit(client, "/v1/solve", paper_scenario())["id"]
    assert client.get(f"/v1/jobs/{queued}").json()["status"] == "queued"

    # A queued job: the DELETE itself answers 'cancelled', final at once.
    response = client.delete(f"/v1/jobs/{queued}")
    assert response.status_code == 200, response.text
    assert response.json()["status"] == "cancelled" and response.json()["finished_at"]
    assert client.get(f"/v1/jobs/{queued}/result").status_code == 409

    # A running job: cancelled in the answer, and its worker killed before the job could have ended
    # by itself. Its twin started with it on the same-sized game, so if the cancel had let it run
    # on, the twin would finish first. Poll both events and require the kill to come first.
    kills_before = metric(client, "keepout_worker_restarts_total", reason="cancel")
    response = client.delete(f"/v1/jobs/{twins[0]}")
    assert response.status_code == 200 and response.json()["status"] == "cancelled", response.text
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while metric(client, "keepout_worker_restarts_total", reason="cancel") < kills_before + 1:
        twin = client.get(f"/v1/jobs/{twins[1]}").json()
        assert twin["status"] == "running", f"the cancelled job's worker still ran when its twin ended: {twin}"
        assert time.monotonic() < deadline, f"no cancel kill counted within {EVENT_TIMEOUT_S} s"
        time.sleep(POLL_S)
    assert client.get(f"/v1/jobs/{twins[1]}").json()["status"] == "running", "the kill came first"

    client.delete(f"/v1/jobs/{twins[1]}")
    # The replacement workers run a job submitted after the cancels; the cancelled queued job, whose
    # place in the queue came first, was never started, and no cancelled job turns into a result.
    later = submit(client, "/v1/solve", paper_scenario())
    after = wait_for(client, later["id"], timeout=EVENT_TIMEOUT_S)
    assert after["status"] == "succeeded", after
    for job_id in (queued, *twins):
        job = client.get(f"/v1/jobs/{job_id}").json()
        assert job["status"] == "cancelled", job
        assert _when(job["finished_at"]) <= _when(after["created_at"]), "final when the DELETE answered, not later"
        assert client.get(f"/v1/jobs/{job_id}/result").status_code == 409
        assert client.get(f"/v1/jobs/{job_id}/recording.rrd").status_code == 404
    assert client.get(f"/v1/jobs/{queued}").json()["started_at"] is None, "a cancelled queued job is never claimed"


def test_cancel_of_a_finished_job_is_409_and_purge_deletes_it(client):
    job = wait_for(client, submit(client, "/v1/solve", paper_scenario())["id"], timeout=EVENT_TIMEOUT_S)
    response = client.delete(f"/v1/jobs/{job['id']}")
    assert response.status_code == 409 and response.json()["type"].endswith("job-already-finished")
    assert client.delete(f"/v1/jobs/{job['id']}", params={"purge": "true"}).status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert client.get(f"/v1/jobs/{job['id']}/recording.rrd").status_code == 404
