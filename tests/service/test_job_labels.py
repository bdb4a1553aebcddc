"""Jobs a person can find (issue 12): a name and tags given at submission, shown on the job, and the
listing filtered by them and by the result's outcome, which the job carries once finished."""

from __future__ import annotations

import uuid

from tests.builders import paper_scenario
from tests.service.scenarios import infeasible_scenario
from tests.service.server import submit, wait_for


def _ids(client, **filters) -> set[str]:
    response = client.get("/v1/jobs", params={"limit": 1000, **filters})
    assert response.status_code == 200, response.text
    return {job["id"] for job in response.json()["data"]}


def test_names_tags_and_outcomes_are_shown_and_filter_the_listing(client):
    run = uuid.uuid4().hex[:8]  # the shared server holds other tests' jobs: tags unique to this run
    solved = submit(client, f"/v1/solve?name=dock-{run}&tag=run-{run}&tag=night", paper_scenario())
    infeasible = submit(client, "/v1/solve", infeasible_scenario(), params={"name": f"dock-{run}", "tag": [f"run-{run}"]})
    untagged = submit(client, "/v1/solve", paper_scenario())
    assert (solved["name"], solved["tags"], solved["outcome"]) == (f"dock-{run}", [f"run-{run}", "night"], None)
    done = {job["id"]: wait_for(client, job["id"]) for job in (solved, infeasible, untagged)}
    assert done[solved["id"]]["outcome"] == "solved" and done[infeasible["id"]]["outcome"] == "infeasible"
    assert client.get(done[infeasible["id"]]["links"]["result"]).json()["status"] == "infeasible", \
        "the outcome is what the result says"
    assert _ids(client, tag=f"run-{run}") == {solved["id"], infeasible["id"]}
    assert _ids(client, name=f"dock-{run}", outcome="infeasible") == {infeasible["id"]}
    assert _ids(client, tag=f"run-{run}", outcome="solved") == {solved["id"]}
    assert untagged["id"] in _ids(client, outcome="solved") and untagged["id"] not in _ids(client, tag="night")


def test_labels_that_cannot_be_stored_are_refused_naming_the_parameter(client):
    for query, field in (("tag=has%20space", "tag"), ("name=", "name"), ("name=" + "n" * 201, "name"),
                         ("&".join(f"tag=t{i}" for i in range(17)), "tag")):
        response = client.post(f"/v1/solve?{query}", json=paper_scenario())
        assert response.status_code == 422, (query, response.text)
        assert [error["field"] for error in response.json()["errors"]] == [field], response.text
    listing = client.get("/v1/jobs", params={"outcome": "won"})
    assert listing.status_code == 422 and listing.json()["errors"][0]["field"] == "outcome"


def test_a_retry_with_other_labels_is_another_request(client):
    key = {"Idempotency-Key": f"labels-{uuid.uuid4()}"}
    first = client.post("/v1/solve?name=a", json=paper_scenario(), headers=key)
    assert client.post("/v1/solve?name=a", json=paper_scenario(), headers=key).json()["id"] == first.json()["id"]
    assert client.post("/v1/solve?name=b", json=paper_scenario(), headers=key).status_code == 422
    wait_for(client, first.json()["id"])
