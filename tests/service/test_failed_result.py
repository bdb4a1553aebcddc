"""A job's fault is reported as a problem about that job, never as a 5xx answer."""

from fastapi.testclient import TestClient

from service.main import create_app
from service.problems import problem_type
from service.settings import Settings


def test_a_failed_jobs_result_is_a_409_problem_keeping_its_cause(tmp_path):
    app = create_app(Settings(data_dir=tmp_path, workers=0, recordings=False))
    store = app.state.store
    job, _ = store.submit("solve", "{}", {"soft": False})
    claimed = store.claim("test-worker")
    fault = {"type": problem_type("solver-fault"), "title": "Solver fault", "status": 500,
             "detail": "every solver path failed"}
    assert store.finish(claimed.claim, "failed", fault["detail"], problem=fault)
    client = TestClient(app, base_url="http://127.0.0.1")  # no lifespan: no workers are started, the store is used as is
    response = client.get(f"/v1/jobs/{job.id}/result")
    assert response.status_code == 409
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["status"] == 409 and body["type"] == problem_type("solver-fault") and body["title"] == "Solver fault"
    assert body["detail"] == "every solver path failed" and body["instance"] == f"/v1/jobs/{job.id}/result"
    assert client.get(f"/v1/jobs/{job.id}").json()["status"] == "failed"
