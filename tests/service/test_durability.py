"""kill -9 with jobs queued and running: after a restart on the same data directory every job finishes.

Checked by events and their order (the server's own timestamps against the moment of the kill), not
by durations: every wait is a generous timeout that fails naming the event that did not come.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from datetime import datetime

import httpx
import pytest

from tests.builders import paper_scenario
from tests.service.databases import postgres_schema
from tests.service.scenarios import paper_learn_request
from tests.service.server import API_KEY, ROOT, Server, free_port, metric, pid_alive, submit, wait_for

EVENT_TIMEOUT_S = 60.0
# The running job these tests interrupt: the paper's Adam for a fixed number of steps (an unreachable
# gradient tolerance), a few seconds of small forward solves. Its length depends neither on how the
# forward solve handles very long horizons nor on the compiled kernels being loaded yet.
INTERRUPTED_ADAM_STEPS = 400


def _epoch(stamp: str) -> float:
    return datetime.fromisoformat(stamp).timestamp()


def long_learn() -> dict:
    request = paper_learn_request()
    request["learn"] = {"method": "adam", "max_iterations": INTERRUPTED_ADAM_STEPS, "tolerance": 1e-12}
    return request


def assert_finished_with_a_result(client, job: dict) -> None:
    assert job["status"] == "succeeded", job
    result = client.get(job["links"]["result"]).json()
    expected = ("solved",) if job["kind"] == "solve" else ("max_iterations", "converged")
    assert result["status"] in expected, result
    assert client.get(job["links"]["recording"]).status_code == 200


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.reliability)])
def store_env(request) -> dict[str, str]:
    """The server's job store: the embedded SQLite (everyday suite), or a fresh schema of the real
    PostgreSQL (the long pass)."""
    if request.param == "sqlite":
        yield {}
    else:
        with postgres_schema() as url:
            yield {"KEEPOUT_DATABASE_URL": url}


def test_kill9_with_queued_and_running_jobs_then_restart_finishes_them_all(tmp_path, store_env):
    server = Server(data_dir=tmp_path / "data", workers=1, env={"KEEPOUT_API_KEY": API_KEY, **store_env}).start()
    try:
        with server.client(api_key=API_KEY) as client:
            running = submit(client, "/v1/learn", long_learn())["id"]
            wait_for(client, running, ("running",), timeout=EVENT_TIMEOUT_S)
            queued = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(8)]  # each answered 202
            assert {client.get(f"/v1/jobs/{job_id}").json()["status"] for job_id in queued} == {"queued"}
        accepted = [running, *queued]
        workers = server.kill9()
        killed_at = time.time()
        assert workers, "the server had worker processes"
        # The workers die with the server (they must not go on writing into the data directory):
        # all of them are gone before the restart.
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while any(pid_alive(pid) for pid in workers):
            assert time.monotonic() < deadline, f"worker processes outlived the killed server: {[p for p in workers if pid_alive(p)]}"
            time.sleep(0.05)

        server.start()
        with server.client(api_key=API_KEY) as client:
            for job_id in accepted:
                job = wait_for(client, job_id, timeout=EVENT_TIMEOUT_S)
                assert_finished_with_a_result(client, job)
                # Run after the restart: none had finished before the kill (the running one was
                # interrupted and started again, the queued ones had not started).
                assert _epoch(job["started_at"]) > killed_at and _epoch(job["finished_at"]) > killed_at, job
            # Nothing lost, nothing run twice into a second job: the store holds exactly the accepted jobs.
            listed = client.get("/v1/jobs", params={"limit": 100}).json()
            assert sorted(j["id"] for j in listed["data"]) == sorted(accepted) and listed["next_cursor"] is None
    finally:
        server.stop()


def test_crashed_workers_are_replaced_and_their_job_runs_again(server, client):
    job = submit(client, "/v1/learn", long_learn())["id"]
    wait_for(client, job, ("running",), timeout=EVENT_TIMEOUT_S)
    crashes = metric(client, "keepout_worker_restarts_total", reason="crash")
    workers = server.worker_pids()
    assert len(workers) == 2
    for pid in workers:  # kill -9 stands in for a segfault inside a solver
        os.kill(pid, signal.SIGKILL)
    killed_at = time.time()
    assert client.get("/livez").status_code == 200, "the API outlives its workers"
    done = wait_for(client, job, timeout=EVENT_TIMEOUT_S)
    assert_finished_with_a_result(client, done)
    assert _epoch(done["started_at"]) > killed_at, f"the job was not run again after the crash: {done}"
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


@pytest.mark.reliability
def test_on_postgresql_any_replica_answers_for_any_job_and_a_second_pool_is_refused(tmp_path):
    with postgres_schema() as url:
        env = {"KEEPOUT_API_KEY": API_KEY, "KEEPOUT_DATABASE_URL": url}
        pool = Server(data_dir=tmp_path / "a", workers=1, env=env).start()
        replica = Server(data_dir=tmp_path / "b", workers=0, env=env).start()  # an API replica: no pool of its own
        try:
            with replica.client(api_key=API_KEY) as via_replica, pool.client(api_key=API_KEY) as via_pool:
                job = submit(via_replica, "/v1/solve", paper_scenario())["id"]
                assert_finished_with_a_result(via_replica, wait_for(via_pool, job, timeout=EVENT_TIMEOUT_S))
            second = subprocess.run(
                [sys.executable, "-m", "service.cli", "serve", "--port", str(free_port()), "--data-dir", str(tmp_path / "c"),
                 "--workers", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                env={**os.environ, "KEEPOUT_LOG_LEVEL": "warning", **env})
            assert second.returncode != 0 and "another keepout serve runs a worker pool" in second.stderr, second.stderr[-2000:]
        finally:
            replica.stop()
            pool.stop()


LOAD_JOBS, LOAD_CLIENTS = 1000, 20
LOAD_TIMEOUT_S = 300.0


@pytest.mark.reliability
def test_embedded_load_of_1000_jobs_from_20_clients_with_the_server_killed_midway_loses_nothing(tmp_path):
    """The embedded default's counterpart of the cluster's load and replica faults: one server on SQLite
    and its pool, killed with -9 a third of the way through and started again on the same data directory;
    clients retry with their idempotency keys, as they would against any server that went away."""
    import sqlite3
    import threading
    import uuid
    from concurrent.futures import ThreadPoolExecutor

    data = tmp_path / "data"
    server = Server(data_dir=data, workers=2, env={"KEEPOUT_API_KEY": API_KEY, "KEEPOUT_MAX_ACTIVE_JOBS_PER_CLIENT": "0"}).start()
    accepted: dict[str, str] = {}
    lock = threading.Lock()
    up = threading.Event()
    up.set()
    headers = {"Authorization": f"Bearer {API_KEY}"}

    def client_run(index: int) -> None:
        for n in range(LOAD_JOBS // LOAD_CLIENTS):
            key = f"load-{index}-{n}-{uuid.uuid4().hex[:6]}"
            deadline = time.monotonic() + LOAD_TIMEOUT_S
            while True:
                assert time.monotonic() < deadline, f"{key} was never accepted"
                if not up.wait(timeout=1.0):
                    continue
                try:
                    response = httpx.post(f"{server.base_url}/v1/solve", json=paper_scenario(),
                                          headers={**headers, "Idempotency-Key": key}, timeout=30)
                except httpx.TransportError:  # the server went away mid-request: the same request again
                    time.sleep(0.05)
                    continue
                if response.status_code == 202:
                    with lock:
                        accepted[key] = response.json()["id"]
                    break
                assert response.status_code == 503, response.text
                time.sleep(0.2)

    try:
        started = time.monotonic()
        with ThreadPoolExecutor(LOAD_CLIENTS) as pool:
            futures = [pool.submit(client_run, index) for index in range(LOAD_CLIENTS)]
            while len(accepted) < LOAD_JOBS // 3:
                assert time.monotonic() - started < LOAD_TIMEOUT_S, "the load stalled before the kill"
                time.sleep(0.02)
            up.clear()
            workers = server.kill9()
            killed_at = time.time()
            deadline = time.monotonic() + EVENT_TIMEOUT_S
            while any(pid_alive(pid) for pid in workers):
                assert time.monotonic() < deadline, "worker processes outlived the killed server"
                time.sleep(0.05)
            server.start()
            up.set()
            for future in futures:
                future.result(timeout=LOAD_TIMEOUT_S)
        assert len(accepted) == LOAD_JOBS and len(set(accepted.values())) == LOAD_JOBS
        with server.client(api_key=API_KEY) as client:
            deadline = time.monotonic() + LOAD_TIMEOUT_S
            for job_id in accepted.values():
                job = wait_for(client, job_id, timeout=max(1.0, deadline - time.monotonic()))
                assert job["status"] == "succeeded" and job["outcome"] == "solved", job
        with sqlite3.connect(data / "jobs.sqlite3") as db:
            stored = dict(db.execute("SELECT id, attempts FROM jobs").fetchall())
            restarted = {row[0] for row in db.execute("SELECT id FROM jobs WHERE started_at > ?", (killed_at,))}
        assert set(stored) == set(accepted.values()), "the store holds exactly the accepted jobs: none lost, none doubled"
        # Run once each, but for the (at most two) runs the kill interrupted, which ran again after the restart.
        again = {job_id for job_id, count in stored.items() if count == 2}
        assert set(stored.values()) <= {1, 2} and len(again) <= 2 and again <= restarted, (len(again), sorted(again)[:5])
    finally:
        server.stop()
