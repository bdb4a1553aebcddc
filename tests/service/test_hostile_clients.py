"""What a hostile or careless client meets: small bounded answers, cut-off slow bodies, safe defaults."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

from tests.builders import paper_scenario
from tests.service.server import API_KEY, ROOT, free_port

PROBLEM = "application/problem+json"


def test_a_cross_origin_text_plain_post_is_refused_with_415(client):
    response = client.post("/v1/solve", content=json.dumps(paper_scenario()),
                           headers={"content-type": "text/plain", "origin": "http://evil.example"})
    assert response.status_code == 415 and response.headers["content-type"] == PROBLEM
    assert "access-control-allow-origin" not in response.headers, "CORS is off unless configured"


def test_a_body_with_a_huge_number_of_bad_values_gets_a_small_422(client):
    robots = [{"id": f"r{i}", "position_m": ["bad"] * 1000} for i in range(20)]  # ~20,000 errors, ~150 kB
    response = client.post("/v1/solve", json={"dims": 2, "dt_s": 5.0, "steps": 44, "robots": robots})
    assert response.status_code == 422
    body = response.json()
    assert len(response.content) <= 64 * 1024
    assert len(body["errors"]) == 20 and body["error_count"] > 20_000
    assert f"{body['error_count']} invalid field(s) (the first 20 are listed)" in body["detail"]


def test_a_client_that_trickles_its_body_is_cut_off(server):
    with socket.create_connection(("127.0.0.1", server.port), timeout=30) as sock:
        sock.sendall(b"POST /v1/solve HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                     b"Authorization: Bearer " + API_KEY.encode() + b"\r\nContent-Length: 100000\r\n\r\n{\"dims\": 2")
        answer = b""
        while b"\r\n\r\n" not in answer:  # the server answers (and closes) long before the socket's 30 s timeout
            chunk = sock.recv(4096)
            if not chunk:
                break
            answer += chunk
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b"KEEPOUT_BODY_TIMEOUT_S" in answer or b"\r\n\r\n" in answer


def test_a_right_bearer_token_is_not_overridden_by_a_wrong_x_api_key(anonymous):
    response = anonymous.get("/v1/jobs", headers={"Authorization": f"Bearer {API_KEY}", "X-API-Key": "wrong-key-123"})
    assert response.status_code == 200


def test_probes_answer_head(anonymous):
    assert anonymous.head("/livez").status_code == 200
    assert anonymous.head("/readyz").status_code == 200


def test_answers_do_not_echo_long_ids_or_other_jobs(client):
    response = client.get("/v1/jobs/" + "a" * 8000)
    assert response.status_code == 404 and len(response.json()["detail"]) < 200
    first = client.post("/v1/solve", json=paper_scenario(), headers={"Idempotency-Key": "hostile-1"}).json()
    other = dict(paper_scenario(), name="another")
    reused = client.post("/v1/solve", json=other, headers={"Idempotency-Key": "hostile-1"})
    assert reused.status_code == 422 and first["id"] not in reused.text


def test_a_rebound_host_name_is_refused(client):
    assert client.get("/v1/jobs", headers={"Host": "evil.example"}).status_code == 400


def test_a_public_bind_without_an_api_key_is_refused(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    command = [sys.executable, "-m", "service.cli", "serve", "--host", "0.0.0.0", "--port", str(free_port()),
               "--data-dir", str(tmp_path / "data"), "--workers", "0"]
    refused = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "KEEPOUT_API_KEY" in refused.stderr and "KEEPOUT_ALLOW_ANONYMOUS" in refused.stderr
    assert not (tmp_path / "data").exists(), "refused before anything was created"
