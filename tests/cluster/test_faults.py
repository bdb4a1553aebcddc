"""Faults of the cluster's servers, each against the real thing on this machine: the broker and the
database restarted, an API replica killed mid-load, and a bounded load through two replicas and two
workers (1,000 solve jobs from 20 concurrent clients) in which every job succeeds exactly once.

The broker and PostgreSQL are restarted with their own tools and are always left running.
"""

from __future__ import annotations

import re
import subprocess
import threading
import time
import uuid
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import sqlalchemy as sa

from tests.builders import paper_scenario
from tests.cluster.cluster import cluster
from tests.cluster.conftest import FAST_LEASES
from tests.service.server import API_KEY, submit, wait_for

# Long checks against the real servers: .ci/run's long pass (pytest -m reliability).
pytestmark = pytest.mark.reliability

EVENT_TIMEOUT_S = 120.0
LOAD_JOBS, LOAD_CLIENTS = 1000, 20
LOAD_TIMEOUT_S = 300.0
OUTAGE_S = 4.0


def _jobs_by_status(database_url: str) -> dict[str, int]:
    engine = sa.create_engine(database_url)
    with engine.connect() as db:
        rows = db.execute(sa.text("SELECT status, count(*) FROM jobs GROUP BY status")).all()
    engine.dispose()
    return dict(rows)


def _attempts(database_url: str) -> Counter:
    engine = sa.create_engine(database_url)
    with engine.connect() as db:
        rows = db.execute(sa.text("SELECT attempts FROM jobs")).scalars().all()
    engine.dispose()
    return Counter(rows)


def _wait_all(client: httpx.Client, job_ids: list[str], timeout: float = EVENT_TIMEOUT_S) -> None:
    for job_id in job_ids:
        job = wait_for(client, job_id, timeout=timeout)
        assert job["status"] == "succeeded", job


def _rabbitmq(command: str) -> None:
    subprocess.run(["rabbitmqctl", command], check=True, capture_output=True, timeout=120)


def _postgres(command: str) -> None:
    """pg_ctlcluster on the cluster serving port 5432 (Debian's tools; the version is read, not assumed)."""
    clusters = subprocess.run(["pg_lsclusters", "--no-header"], check=True, capture_output=True, text=True, timeout=30).stdout
    version, name = next(line.split()[:2] for line in clusters.splitlines() if line.split()[2] == "5432")
    subprocess.run(["pg_ctlcluster", version, name, command], check=True, capture_output=True, timeout=120)


def test_broker_restart_with_jobs_queued_and_submitted_meanwhile_completes_them_all(tmp_path):
    with cluster(tmp_path, **FAST_LEASES) as running:
        api = running.server()
        with api.client(api_key=API_KEY) as client:
            before = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(10)]  # queued, no worker yet
            _rabbitmq("stop_app")
            try:
                # The store is the truth: accepted while the broker is down, published once it is back.
                during = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(10)]
                time.sleep(OUTAGE_S)  # longer than a publish retries: their messages are not sent now
            finally:
                _rabbitmq("start_app")
            running.worker()
            _wait_all(client, before + during)
        statuses = _jobs_by_status(running.env["KEEPOUT_DATABASE_URL"])
        assert statuses == {"succeeded": 20}, f"nothing left queued or running: {statuses}"
        log = api.log_path.read_text(errors="replace")
        assert "publishing to the broker failed" in log and "publishing 10 queued job(s) again" in log, log[-3000:]


def test_postgres_restart_gives_503_meanwhile_and_loses_nothing_accepted(tmp_path):
    with cluster(tmp_path, **FAST_LEASES) as running:
        api = running.server()
        running.worker()
        accepted: list[str] = []
        refused: Counter = Counter()
        with api.client(api_key=API_KEY, timeout=30) as client:
            accepted += [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(10)]
            _postgres("stop")
            try:
                stopped_until = time.monotonic() + OUTAGE_S
                while time.monotonic() < stopped_until:
                    for response in (client.post("/v1/solve", json=paper_scenario()), client.get(f"/v1/jobs/{accepted[0]}"),
                                     client.get("/readyz")):
                        refused[response.status_code] += 1
                        if response.status_code == 202:
                            accepted.append(response.json()["id"])
                        else:
                            assert response.headers["content-type"] == "application/problem+json", response.text
                    time.sleep(0.2)
            finally:
                _postgres("start")
            assert set(refused) == {503}, f"while the database was down every answer is 503: {refused}"
            deadline = time.monotonic() + EVENT_TIMEOUT_S
            while client.get("/readyz").status_code != 200:
                assert time.monotonic() < deadline, "not ready again after the database came back"
                time.sleep(0.2)
            accepted += [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(10)]
            _wait_all(client, accepted)
        assert _jobs_by_status(running.env["KEEPOUT_DATABASE_URL"]) == {"succeeded": len(accepted)}


def test_load_through_two_replicas_one_killed_midway_every_job_succeeds_exactly_once(tmp_path):
    with cluster(tmp_path, KEEPOUT_MAX_ACTIVE_JOBS_PER_CLIENT="0", KEEPOUT_LOG_LEVEL="warning", **FAST_LEASES) as running:
        replicas = [running.server(), running.server()]
        workers = [running.worker(queues="small"), running.worker(queues="small")]
        killed = threading.Event()
        accepted: dict[str, str] = {}  # idempotency key -> job id
        lock = threading.Lock()

        def client_run(index: int) -> None:
            clients = [replica.client(api_key=API_KEY, timeout=30) for replica in replicas]
            try:
                for n in range(LOAD_JOBS // LOAD_CLIENTS):
                    key = f"load-{index}-{n}-{uuid.uuid4().hex[:6]}"
                    for attempt in range(20):  # a replica that went away: the same request to the other one
                        client = clients[(index + n + attempt) % 2]
                        if killed.is_set() and client is clients[1]:
                            continue
                        try:
                            response = client.post("/v1/solve", json=paper_scenario(), headers={"Idempotency-Key": key})
                        except httpx.TransportError:
                            continue
                        if response.status_code == 202:
                            with lock:
                                accepted[key] = response.json()["id"]
                            break
                        assert response.status_code == 503, response.text
                        time.sleep(0.2)
                    else:
                        raise AssertionError(f"{key} was never accepted")
            finally:
                for client in clients:
                    client.close()

        started = time.monotonic()
        with ThreadPoolExecutor(LOAD_CLIENTS) as pool:
            futures = [pool.submit(client_run, index) for index in range(LOAD_CLIENTS)]
            while len(accepted) < LOAD_JOBS // 3:
                assert time.monotonic() - started < LOAD_TIMEOUT_S, "the load stalled before the replica was killed"
                time.sleep(0.05)
            replicas[1].kill9()  # its accepted jobs are in the store; the other replica publishes what it had not
            killed.set()
            for future in futures:
                future.result(timeout=LOAD_TIMEOUT_S)
        assert len(accepted) == LOAD_JOBS and len(set(accepted.values())) == LOAD_JOBS
        with replicas[0].client(api_key=API_KEY) as client:
            deadline = time.monotonic() + LOAD_TIMEOUT_S
            while True:
                statuses = _jobs_by_status(running.env["KEEPOUT_DATABASE_URL"])
                if sum(statuses.get(status, 0) for status in ("succeeded", "failed", "cancelled")) == LOAD_JOBS:
                    break
                assert time.monotonic() < deadline, f"not all jobs finished: {statuses}"
                time.sleep(0.5)
            failed = client.get("/v1/jobs", params={"status": "failed", "limit": 20}).json()["data"]
            assert not failed, [(job["id"], job["message"]) for job in failed]
            assert client.get("/v1/jobs", params={"outcome": "solved", "limit": 1000}).json()["next_cursor"] is None
        assert statuses == {"succeeded": LOAD_JOBS}, "nothing lost, nothing duplicated (idempotency keys on retries)"
        assert _attempts(running.env["KEEPOUT_DATABASE_URL"]) == Counter({1: LOAD_JOBS}), "each job ran once"
        runs = Counter(re.findall(r"keepout\.run\[([0-9a-f-]{36})\] succeeded in [0-9.e-]+s: 'succeeded'",
                                  "".join(worker.log() for worker in workers)))
        assert set(runs) == set(accepted.values()) and set(runs.values()) == {1}, "each result stored by one run"
        assert all(worker.process.poll() is None for worker in workers)


@pytest.fixture(autouse=True)
def _servers_left_running():
    yield
    # Whatever a test did, the shared servers are running afterwards.
    subprocess.run(["rabbitmqctl", "start_app"], capture_output=True, timeout=120)
    subprocess.run(["service", "postgresql", "start"], capture_output=True, timeout=120)
