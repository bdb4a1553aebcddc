"""Fairness: big jobs run in their own lane, a small job never waits behind them, and one client's
queue is bounded (429 with Retry-After beyond KEEPOUT_MAX_ACTIVE_JOBS_PER_CLIENT).

Checked by the order of events, not by durations: every wait is a generous timeout.
"""

from __future__ import annotations

import math
import time

import pytest

from tests.builders import paper_scenario
from tests.service.server import Server, submit, wait_for

EVENT_TIMEOUT_S = 120.0
POLL_S = 0.05


def maximal_scenario(name: str) -> dict:
    """The largest game the default limits admit: 64 robots x 2,000 steps (~2 GB while a worker builds it)."""
    robots = []
    for index in range(64):
        angle = 2 * math.pi * index / 64
        start = [1000.0 * math.cos(angle), 1000.0 * math.sin(angle)]
        robots.append({"id": f"r{index}", "position_m": start, "velocity_m_s": [0.0, 0.0], "goal_m": [-start[0], -start[1]]})
    plane = {"ego": "r0", "obstacle": "r1", "rotation_rate_rad_s": 0.001, "koz_radius_m": 10.0}
    return {"name": name, "dims": 2, "dt_s": 0.5, "steps": 2000, "robots": robots, "hyperplanes": [plane]}


@pytest.mark.reliability
def test_a_small_job_finishes_while_two_maximal_jobs_run_and_a_third_waits_for_the_big_lane(tmp_path):
    # Three workers: the big lane holds two of them, the third stays free for small jobs.
    server = Server(data_dir=tmp_path / "data", workers=3, env={"KEEPOUT_RECORDINGS": "false"}).start()
    try:
        with server.client() as client:
            big = [submit(client, "/v1/solve", maximal_scenario(f"maximal-{n}")) for n in range(3)]
            assert all(job["cost"] >= 64 * 2000 for job in big), "a maximal job is a big one"
            for job in big[:2]:
                wait_for(client, job["id"], ("running",), timeout=EVENT_TIMEOUT_S)
            small = submit(client, "/v1/solve", paper_scenario())
            done = wait_for(client, small["id"], timeout=EVENT_TIMEOUT_S)
            assert done["status"] == "succeeded", done
            # Read after the small job had finished: the maximal ones were still running, and the third
            # had not been given the free worker although it was queued before the small job.
            states = [client.get(f"/v1/jobs/{job['id']}").json()["status"] for job in big]
            assert states == ["running", "running", "queued"], states
            for job in big:
                assert client.delete(f"/v1/jobs/{job['id']}").status_code == 200
    finally:
        server.stop()


def test_a_client_beyond_its_active_jobs_limit_gets_429_until_one_finishes(tmp_path):
    # No workers: accepted jobs stay queued, so the count is exact.
    server = Server(data_dir=tmp_path / "data", workers=0, env={"KEEPOUT_MAX_ACTIVE_JOBS_PER_CLIENT": "3"}).start()
    try:
        with server.client() as client:
            accepted = [submit(client, "/v1/solve", paper_scenario(), headers={"Idempotency-Key": f"k{n}"}) for n in range(3)]
            refused = client.post("/v1/solve", json=paper_scenario())
            assert refused.status_code == 429 and refused.headers["content-type"] == "application/problem+json"
            assert int(refused.headers["retry-after"]) > 0
            assert refused.json()["type"].endswith("too-many-jobs") and "3" in refused.json()["detail"]
            # A retry of an accepted job is answered, not refused: it is not a new job.
            again = client.post("/v1/solve", json=paper_scenario(), headers={"Idempotency-Key": "k0"})
            assert again.status_code == 202 and again.json()["id"] == accepted[0]["id"]
            assert client.delete(f"/v1/jobs/{accepted[0]['id']}").status_code == 200  # cancelled: no longer active
            submit(client, "/v1/solve", paper_scenario())
            assert client.post("/v1/learn", json={"scenario": paper_scenario()}).status_code == 422, "invalid is still 422"
            assert client.post("/v1/solve", json=paper_scenario()).status_code == 429
    finally:
        server.stop()


def test_workers_are_recycled_after_worker_max_jobs_without_a_crash_or_a_gap_in_readiness(tmp_path):
    server = Server(data_dir=tmp_path / "data", workers=1, env={"KEEPOUT_WORKER_MAX_JOBS": "4", "KEEPOUT_RECORDINGS": "false"})
    server.start()
    try:
        with server.client() as client:
            pids = set()
            for _ in range(10):
                pids.update(server.worker_pids())
                job = wait_for(client, submit(client, "/v1/solve", paper_scenario())["id"], timeout=EVENT_TIMEOUT_S)
                assert job["status"] == "succeeded", job
                assert client.get("/readyz").status_code == 200, "a retiring worker's successor keeps the pool ready"
            metrics = client.get("/metrics").text
        assert 'keepout_worker_restarts_total{reason="recycle"} 2.0' in metrics, metrics
        assert 'reason="crash"' not in metrics
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while len(pids | set(server.worker_pids())) < 3:  # 10 jobs, 4 per worker: the third worker ran the last two
            assert time.monotonic() < deadline, f"worker pids seen: {pids}"
            time.sleep(POLL_S)
        assert "exited with code" not in server.log()
    finally:
        server.stop()
