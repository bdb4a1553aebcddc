"""kill -9 with jobs queued and running: after a restart on the same data directory every job finishes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx

from tests.builders import paper_scenario
from tests.service.scenarios import slow_scenario
from tests.service.server import API_KEY, ROOT, Server, free_port, metric, pid_alive, submit, wait_for

WORKER_EXIT_DEADLINE_S = 5.0


def test_kill9_with_queued_and_running_jobs_then_restart_finishes_them_all(tmp_path):
    server = Server(data_dir=tmp_path / "data", workers=1, env={"KEEPOUT_API_KEY": API_KEY}).start()
    try:
        with server.client(api_key=API_KEY) as client:
            running = submit(client, "/v1/solve", slow_scenario(1500))["id"]
            wait_for(client, running, ("running",), timeout=10.0)
            queued = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(8)]
            assert {client.get(f"/v1/jobs/{job_id}").json()["status"] for job_id in queued} == {"queued"}
        workers = server.kill9()
        assert workers, "the server had worker processes"
        deadline = time.monotonic() + WORKER_EXIT_DEADLINE_S
        while any(pid_alive(pid) for pid in workers):
            assert time.monotonic() < deadline, "worker processes outlived the killed server"
            time.sleep(0.05)

        server.start()
        with server.client(api_key=API_KEY) as client:
            for job_id in (running, *queued):
                job = wait_for(client, job_id, timeout=30.0)
                assert job["status"] == "succeeded", job
                assert client.get(job["links"]["result"]).json()["status"] == "solved"
                assert client.get(job["links"]["recording"]).status_code == 200
    finally:
        server.stop()


def test_crashed_workers_are_replaced_and_their_job_runs_again(server, client):
    job = submit(client, "/v1/solve", slow_scenario(1997))["id"]
    wait_for(client, job, ("running",), timeout=10.0)
    crashes = metric(client, "keepout_worker_restarts_total", reason="crash")
    workers = server.worker_pids()
    assert len(workers) == 2
    for pid in workers:  # kill -9 stands in for a segfault inside a solver
        os.kill(pid, signal.SIGKILL)
    assert client.get("/livez").status_code == 200, "the API outlives its workers"
    done = wait_for(client, job, timeout=30.0)
    assert done["status"] == "succeeded", done
    assert metric(client, "keepout_worker_restarts_total", reason="crash") == crashes + 2


def test_a_second_server_on_the_same_data_directory_refuses_to_start(tmp_path):
    data = tmp_path / "data"
    first = Server(data_dir=data, workers=0, env={}).start()
    try:
        second = subprocess.run(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(free_port()), "--data-dir", str(data), "--workers", "0"],
            cwd=ROOT, capture_output=True, text=True, timeout=20, env={**os.environ, "KEEPOUT_LOG_LEVEL": "warning"},
        )
        assert second.returncode != 0
        assert str(data) in second.stderr and "another keepout serve" in second.stderr, second.stderr
        assert first.process.poll() is None and httpx.get(f"{first.base_url}/readyz").status_code == 200
    finally:
        first.stop()
