"""Idempotency-Key: a retried POST returns the same job; the same key with another body is refused."""

from __future__ import annotations

import uuid

from tests.builders import modified, paper_scenario
from tests.service.server import wait_for


def test_retry_with_the_same_key_returns_the_same_job(client):
    key = {"Idempotency-Key": f"retry-{uuid.uuid4()}"}
    first = client.post("/v1/solve", json=paper_scenario(), headers=key)
    again = client.post("/v1/solve", json=paper_scenario(), headers=key)
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true" and "idempotent-replayed" not in first.headers
    wait_for(client, first.json()["id"])
    after = client.post("/v1/solve", json=paper_scenario(), headers=key)
    assert after.json()["id"] == first.json()["id"] and after.json()["status"] == "succeeded"
    other = client.post("/v1/solve", json=paper_scenario(), headers={"Idempotency-Key": f"other-{uuid.uuid4()}"})
    assert other.json()["id"] != first.json()["id"]


def test_same_key_with_another_body_is_422(client):
    key = {"Idempotency-Key": f"reuse-{uuid.uuid4()}"}
    first = client.post("/v1/solve", json=paper_scenario(), headers=key)
    assert first.status_code == 202
    changed = client.post("/v1/solve", json=modified(paper_scenario(), steps=40), headers=key)
    assert changed.status_code == 422 and changed.headers["content-type"] == "application/problem+json"
    assert changed.json()["type"].endswith("idempotency-key-reused")
    assert first.json()["id"] not in changed.text, "a reused key must not reveal the job it was first used for"
    soft = client.post("/v1/solve?soft=true", json=paper_scenario(), headers=key)
    assert soft.status_code == 422, "the query is part of the request"
    wait_for(client, first.json()["id"])
