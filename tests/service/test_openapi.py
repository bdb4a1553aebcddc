"""The OpenAPI document states what the service does: security, examples it accepts, the constraints it
enforces, and the methods each path allows. And the log says what happened to each job and request."""

from __future__ import annotations

import re

from schemas import LearnRequest, Scenario
from tests.builders import modified, paper_scenario
from tests.service.scenarios import slow_scenario
from tests.service.server import submit, wait_for

PROTECTED = re.compile(r"^/v1/|^/metrics$")


def _operations(document: dict):
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            yield path, method, operation


def test_security_schemes_cover_exactly_the_operations_that_need_the_key(client, anonymous):
    document = client.get("/openapi.json").json()
    schemes = document["components"]["securitySchemes"]
    assert schemes["bearer"] == {**schemes["bearer"], "type": "http", "scheme": "bearer"}
    assert schemes["apiKey"] == {**schemes["apiKey"], "type": "apiKey", "in": "header", "name": "X-API-Key"}
    for path, method, operation in _operations(document):
        if PROTECTED.match(path):
            assert operation["security"] == [{"bearer": []}, {"apiKey": []}], (path, method)
        else:
            assert "security" not in operation, (path, method)
            assert anonymous.request(method.upper(), path).status_code != 401, (path, method)
    # Each scheme alone is enough, as the document's list of alternatives says.
    assert anonymous.get("/v1/jobs", headers={"X-API-Key": "test-key-0123456789"}).status_code == 200


def test_every_request_body_has_an_example_the_service_accepts_and_runs(client):
    document = client.get("/openapi.json").json()
    bodies = {operation["operationId"]: operation["requestBody"]["content"]["application/json"]
              for _, _, operation in _operations(document) if "requestBody" in operation}
    assert set(bodies) == {"submit_solve", "submit_learn", "submit_experiment"}
    solve, learn = bodies["submit_solve"]["example"], bodies["submit_learn"]["example"]
    Scenario.model_validate(solve)
    LearnRequest.model_validate(learn)
    robots = {robot["id"]: (robot["position_m"], robot["goal_m"]) for robot in solve["robots"]}
    assert robots == {"r1": ([0.0, 100.0], [0.0, -100.0]), "r2": ([-100.0, 0.0], [100.0, 0.0])}, "the paper's crossing"
    assert (solve["dt_s"], solve["steps"]) == (5.0, 44)
    for path, body in (("/v1/solve", solve), ("/v1/learn", learn)):
        job = wait_for(client, submit(client, path, body)["id"], timeout=60.0)
        assert job["status"] == "succeeded", job
    (plane,) = client.get(job["links"]["result"]).json()["hyperplanes"]
    assert abs(plane["rotation_rate_rad_s"] - 0.015) < 1e-4 and abs(plane["koz_radius_m"] - 30.0) < 0.1
    experiment = wait_for(client, submit(client, "/v1/experiments", bodies["submit_experiment"]["example"])["id"], timeout=60.0)
    assert experiment["status"] == "succeeded" and "trials.csv" in experiment["links"]["artifacts"], experiment


def test_the_schema_states_the_constraints_the_service_enforces(client):
    document = client.get("/openapi.json").json()
    schemas = document["components"]["schemas"]
    scenario = schemas["Scenario"]["properties"]
    assert (scenario["steps"]["maximum"], scenario["robots"]["maxItems"]) == (2000, 64), "the server's own limits"
    assert client.post("/v1/solve", json=modified(paper_scenario(), steps=2001)).status_code == 422
    position = schemas["RobotSpec"]["properties"]["position_m"]
    assert (position["minItems"], position["maxItems"]) == (2, 3)
    assert {"if": {"properties": {"dims": {"const": 2}}, "required": ["dims"]}}.items() <= schemas["Scenario"]["allOf"][0].items()
    learn = schemas["LearnRequest"]
    scenario_field = learn["properties"]["scenario"]
    assert scenario_field["$ref"] == "#/components/schemas/Scenario" and "anyOf" not in scenario_field, "not nullable"
    assert [branch["required"] for branch in learn["oneOf"]] == [["scenario", "observation"], ["demonstrations"]]
    (cursor,) = [p for p in document["paths"]["/v1/jobs"]["get"]["parameters"] if p["name"] == "cursor"]
    assert cursor["schema"]["type"] == "string" and "anyOf" not in cursor["schema"]
    pattern = re.compile(cursor["schema"]["pattern"])
    # What the schema refuses, the service refuses; what it hands out, the schema admits.
    body = paper_scenario()
    body["robots"][0]["position_m"] = []
    assert client.post("/v1/solve", json=body).status_code == 422
    assert client.post("/v1/learn", json={"scenario": None, "observation": None}).status_code == 422
    assert client.get("/v1/jobs", params={"cursor": ""}).status_code == 422
    for _ in range(2):
        submit(client, "/v1/solve", modified(paper_scenario(), name="for-a-cursor"))
    handed_out = client.get("/v1/jobs", params={"limit": 1}).json()["next_cursor"]
    assert pattern.fullmatch(handed_out) and client.get("/v1/jobs", params={"cursor": handed_out}).status_code == 200


def test_options_and_unknown_methods_name_every_method_of_the_path(client):
    some_job = "/v1/jobs/00000000-0000-0000-0000-000000000000"
    for method in ("OPTIONS", "PUT", "PATCH"):
        response = client.request(method, some_job)
        assert response.status_code == 405, method
        allowed = {name.strip() for name in response.headers["allow"].split(",")}
        assert {"GET", "DELETE"} <= allowed and allowed <= {"GET", "HEAD", "DELETE"}, allowed
    assert {name.strip() for name in client.request("OPTIONS", "/v1/solve").headers["allow"].split(",")} == {"POST"}


def test_one_log_line_per_job_transition_and_per_request(server, client):
    job = wait_for(client, submit(client, "/v1/solve", paper_scenario())["id"])
    cancelled = submit(client, "/v1/solve", slow_scenario(1996))["id"]  # seconds of work: still active when cancelled
    client.delete(f"/v1/jobs/{cancelled}")
    log = server.log_path.read_text()
    events = {event: line for line in log.splitlines() for event in re.findall(r"event=(\w+) job=" + job["id"], line)}
    assert set(events) == {"queued", "running", "succeeded"}, events
    assert "kind=solve" in events["queued"] and "cost=88" in events["queued"]
    assert re.search(r"wait_s=\d", events["running"]) and re.search(r"run_s=\d.* worker=", events["succeeded"])
    assert re.search(r"event=cancelled job=" + cancelled + r" kind=solve was=(queued|running)", log)
    requests = [line for line in log.splitlines() if "INFO keepout.http request " in line and f"job={job['id']}" in line]
    assert any("method=POST path=/v1/solve status=202" in line for line in requests), requests
    assert any(f"method=GET path=/v1/jobs/{job['id']} status=200 duration_ms=" in line for line in requests), requests


def test_the_docs_pages_load_their_scripts_and_styles_from_the_app_itself(anonymous):
    for page, title in (("/docs", "Swagger UI"), ("/redoc", "ReDoc")):
        response = anonymous.get(page)
        assert response.status_code == 200 and f"Keepout - {title}" in response.text
        assert not re.search(r"(?:src|href)\s*=\s*[\"']?(?:https?:)?//", response.text), f"{page} loads from elsewhere"
        assets = re.findall(r"(?:src|href)=\"(/[^\"]+)\"", response.text)
        assert any(asset.endswith(".js") for asset in assets), assets
        for asset in assets:
            loaded = anonymous.get(asset)
            assert loaded.status_code == 200 and len(loaded.content) > 1000, asset
            if asset.endswith(".js"):
                assert "javascript" in loaded.headers["content-type"], asset
            if asset.endswith(".css"):
                assert loaded.headers["content-type"].startswith("text/css"), asset
        assert "'/openapi.json'" in response.text or '"/openapi.json"' in response.text


def test_every_field_of_the_scenario_result_and_learn_models_is_described_with_its_unit(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    models = ("Scenario", "Orbit", "Chief", "CostSpec", "RobotSpec", "HyperplaneSpec", "SolveResult", "RobotTrajectory",
              "HyperplaneReport", "Violation", "Diagnostics", "LearnRequest", "LearnSettings", "Observation",
              "ObservedRobot", "Demonstration", "LearnResult", "LearnedHyperplane", "LearnDiagnostics")
    undescribed = [f"{model}.{name}" for model in models for name, field in schemas[model]["properties"].items()
                   if not field.get("description")]
    assert undescribed == []
    # Quantities name their unit where the name carries one.
    scenario = schemas["Scenario"]["properties"]
    assert " s" in scenario["dt_s"]["description"] and "km" in schemas["Orbit"]["properties"]["altitude_km"]["description"]
    assert "degrees" in schemas["Chief"]["properties"]["raan_deg"]["description"]
    assert "UTC" in scenario["epoch_utc"]["description"]
    for model in models:
        for name, field in schemas[model]["properties"].items():
            for suffix, unit in (("_m", "m"), ("_m_s", "m/s"), ("_n", "N"), ("_rad_s", "rad/s"), ("_km", "km"), ("_ms", "ms")):
                if name.endswith(suffix):
                    assert f" {unit}" in field["description"], f"{model}.{name} does not state {unit}"


def test_the_export_operation_is_documented_with_its_media_types_and_examples(client):
    operation = client.get("/openapi.json").json()["paths"]["/v1/jobs/{job_id}/export"]["get"]
    assert operation["operationId"] == "export_job"
    content = operation["responses"]["200"]["content"]
    assert set(content) == {"application/zip", "text/plain", "application/json", "text/csv"}
    assert "REF_FRAME = RIC" in content["text/plain"]["example"] and content["text/csv"]["example"].startswith("robot_id,t_s")
    (format_parameter,) = [p for p in operation["parameters"] if p["name"] == "format"]
    assert format_parameter["required"] and set(format_parameter["schema"]["enum"]) == {"oem", "oem-inertial", "czml", "csv"}
    assert {"409", "422"} <= set(operation["responses"])
