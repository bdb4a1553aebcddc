"""Every non-2xx answer is an RFC 9457 problem: 422 with field paths, 413, 401, 404, 409."""

from __future__ import annotations

import base64
import json

from tests.builders import modified, paper_scenario
from tests.service.scenarios import slow_scenario
from tests.service.server import submit, wait_for

PROBLEM = "application/problem+json"
JSON = {"content-type": "application/json"}


def problem(response, status: int) -> dict:
    assert response.status_code == status, f"expected {status}, got {response.status_code}: {response.text}"
    assert response.headers["content-type"] == PROBLEM
    body = response.json()
    assert body["status"] == status and body["title"] and body["type"].startswith("urn:keepout:problem:")
    return body


def test_bad_scenario_is_422_naming_each_field_path(client):
    scenario = paper_scenario()
    scenario["robots"][0]["position_m"] = [0.0]
    scenario["hyperplanes"][0]["obstacle"] = "r9"
    scenario["robots"][1]["mass_kg"] = -1.0
    body = problem(client.post("/v1/solve", json=scenario), 422)
    fields = {error["field"]: error for error in body["errors"]}
    assert "robots.1.mass_kg" in fields
    assert fields["robots.1.mass_kg"]["pointer"] == "#/robots/1/mass_kg"
    assert "greater than 0" in fields["robots.1.mass_kg"]["detail"]
    # The cross-field checks run once the fields themselves are valid.
    scenario["robots"][1]["mass_kg"] = 100.0
    fields = {error["field"]: error["detail"] for error in problem(client.post("/v1/solve", json=scenario), 422)["errors"]}
    assert set(fields) == {"robots.0.position_m", "hyperplanes.0.obstacle"}
    assert "expected 2 components" in fields["robots.0.position_m"]
    assert "'r9'" in fields["hyperplanes.0.obstacle"]


def test_too_many_robot_steps_is_422_with_the_configured_limit(client):
    base = paper_scenario()
    third = {**base["robots"][0], "id": "r3", "position_m": [50.0, 50.0]}
    body = problem(client.post("/v1/solve", json=modified(base, robots=[*base["robots"], third], steps=2000, dt_s=0.1)), 422)
    (error,) = [e for e in body["errors"] if e["type"] == "too_large"]
    assert error["field"] == "robots" and "5000" in error["detail"], "the limit comes from KEEPOUT_MAX_ROBOT_STEPS"


def test_invalid_json_unknown_field_and_bad_query_are_422(client):
    assert problem(client.post("/v1/solve", content=b"{not json", headers=JSON), 422)["errors"][0]["type"] == "json_invalid"
    unknown = problem(client.post("/v1/solve", json={**paper_scenario(), "koz_radius": 3}), 422)
    assert unknown["errors"][0]["field"] == "koz_radius"
    assert problem(client.post("/v1/solve?soft=maybe", json=paper_scenario()), 422)["errors"][0]["in"] == "query"
    assert problem(client.get("/v1/jobs", params={"cursor": "!!"}), 422)["errors"][0]["field"] == "cursor"
    learn = problem(client.post("/v1/learn", json={"scenario": paper_scenario()}), 422)
    assert learn["errors"][0]["field"] == "observation"


def test_oversized_body_is_413_with_or_without_content_length(client):
    huge = json.dumps(modified(paper_scenario(), name="x" * 250_000)).encode()
    assert "200000" in problem(client.post("/v1/solve", content=huge, headers=JSON), 413)["detail"]
    chunks = (huge[i:i + 65536] for i in range(0, len(huge), 65536))
    problem(client.post("/v1/solve", content=chunks, headers=JSON), 413)


def test_api_key_is_required(anonymous, client):
    body = problem(anonymous.post("/v1/solve", json=paper_scenario()), 401)
    assert "Authorization: Bearer" in body["detail"]
    for refused in (anonymous.get("/v1/jobs"), anonymous.get("/metrics"),
                    anonymous.get("/v1/jobs", headers={"X-API-Key": "wrong-key-123"})):
        assert problem(refused, 401)["type"] == "urn:keepout:problem:unauthorized"
        assert refused.headers["www-authenticate"].startswith("Bearer")
    assert anonymous.get("/livez").status_code == 200, "probes stay open"
    assert anonymous.get("/readyz").status_code == 200
    assert client.get("/v1/jobs").status_code == 200


def test_unknown_job_is_404_and_unfinished_result_is_409(client):
    assert problem(client.get("/v1/jobs/no-such-job"), 404)["detail"] == "no job with id 'no-such-job'"
    problem(client.get("/v1/jobs/no-such-job/result"), 404)
    problem(client.delete("/v1/jobs/no-such-job"), 404)
    problem(client.get("/v1/nowhere"), 404)
    job = submit(client, "/v1/solve", slow_scenario(1998))
    body = problem(client.get(job["links"]["result"]), 409)
    assert body["type"].endswith("job-not-finished")
    problem(client.get(job["links"]["recording"]), 409)
    client.delete(job["links"]["self"])
    wait_for(client, job["id"])


def test_openapi_has_stable_operation_ids_and_documented_problems(client):
    document = client.get("/openapi.json").json()
    operations = {op["operationId"]: (path, method, op) for path, ops in document["paths"].items() for method, op in ops.items()}
    assert {"submit_solve", "submit_learn", "get_job", "list_jobs", "get_job_result", "get_job_recording", "cancel_job",
            "livez", "readyz", "metrics"} <= set(operations)
    for name, (_, _, operation) in operations.items():  # issue 4: the same problem responses everywhere
        assert {"401", "404", "409", "413", "422"} <= set(operation["responses"]), name
        assert operation["responses"]["422"]["content"][PROBLEM]["schema"]["$ref"].endswith("/Problem"), name
    for name in ("submit_solve", "submit_learn"):
        assert "202" in operations[name][2]["responses"]
    assert "HTTPValidationError" not in document["components"]["schemas"]
    body = operations["submit_solve"][2]["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/Scenario"} and "Scenario" in document["components"]["schemas"]
    assert operations["get_job"][2]["responses"]["404"]["content"][PROBLEM]["schema"]["$ref"].endswith("/Problem")


def test_a_deeply_nested_body_is_422_not_a_crash(client):
    nested = b"[" * 50_000 + b"]" * 50_000  # under the 200000-byte limit
    body = problem(client.post("/v1/solve", content=nested, headers=JSON), 422)
    assert body["errors"][0]["type"] == "json_invalid" and "recursion" in body["errors"][0]["detail"]


def test_cursors_the_api_did_not_hand_out_are_422(client):
    for cursor in (f"{2**70:x}", f"{2**63:016x}", "", "MTA", base64.urlsafe_b64encode(b"5").decode()):
        (error,) = problem(client.get("/v1/jobs", params={"cursor": cursor}), 422)["errors"]
        assert error["field"] == "cursor" and error["in"] == "query", cursor


def test_bodies_are_taken_with_their_json_types_only(client):
    """Strict types, as for experiment bodies: a string is not a number, 0 is not false; an integer is a number."""
    base = paper_scenario()
    steps = problem(client.post("/v1/solve", json=modified(base, steps="44")), 422)["errors"]
    assert [(e["field"], e["type"]) for e in steps] == [("steps", "int_type")]
    mass = {**base["robots"][0], "mass_kg": "100"}
    refused = problem(client.post("/v1/solve", json=modified(base, robots=[mass, base["robots"][1]])), 422)["errors"]
    assert [(e["field"], e["type"]) for e in refused] == [("robots.0.mass_kg", "float_type")]
    from tests.service.scenarios import paper_learn_request

    learn = paper_learn_request()
    learn["learn"] = {"shared": 0}
    shared = problem(client.post("/v1/learn", json=learn), 422)["errors"]
    assert [(e["field"], e["type"]) for e in shared] == [("learn.shared", "bool_type")]
    # Integers for floats, ISO 8601 instants, and pairs as JSON arrays are the documented types.
    whole = modified(base, dt_s=5, epoch_utc="2026-03-01T12:00:00Z")
    assert submit(client, "/v1/solve", whole)["status"] in ("queued", "running", "succeeded")
    learn["learn"] = {"couples": [["r1", "r2"]]}
    assert submit(client, "/v1/learn", learn)["kind"] == "learn"
