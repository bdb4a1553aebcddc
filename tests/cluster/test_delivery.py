"""The broker backend end to end: API replicas and Celery workers sharing PostgreSQL and RabbitMQ.

Checked by the store's own records (attempts, statuses, outcomes) and by each worker's task log, not
by durations: every wait is a generous timeout that fails naming what did not happen.
"""

from __future__ import annotations

import os
import re
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime

import pytest
import sqlalchemy as sa

from service.queue.app import TASK_NAME, make_app
from service.settings import Settings
from tests.builders import paper_scenario
from tests.service.server import API_KEY, submit, wait_for
from tests.service.test_durability import assert_finished_with_a_result, long_learn

# Long checks against the real servers: .ci/run's long pass (pytest -m reliability).
pytestmark = pytest.mark.reliability

EVENT_TIMEOUT_S = 90.0


def attempts(cluster, job_id: str) -> int:
    engine = sa.create_engine(cluster.env["KEEPOUT_DATABASE_URL"])
    with engine.connect() as db:
        value = db.execute(sa.text("SELECT attempts FROM jobs WHERE id = :id"), {"id": job_id}).scalar_one()
    engine.dispose()
    return value


def task_results(worker_log: str, job_id: str) -> list[str]:
    """What each run of the job's task returned, from the worker's log."""
    return re.findall(rf"keepout\.run\[{job_id}\] succeeded in [0-9.e-]+s: '([^']*)'", worker_log)


def test_any_replica_answers_for_jobs_run_by_workers_and_a_duplicate_message_runs_nothing(fresh_cluster):
    first, second = fresh_cluster.server(), fresh_cluster.server()
    worker = fresh_cluster.worker()
    with first.client(api_key=API_KEY) as via_first, second.client(api_key=API_KEY) as via_second:
        job = submit(via_first, "/v1/solve?name=routed&tag=cluster", paper_scenario())
        done = wait_for(via_second, job["id"], timeout=EVENT_TIMEOUT_S)
        assert_finished_with_a_result(via_second, done)
        assert (done["name"], done["tags"], done["outcome"]) == ("routed", ["cluster"], "solved")
        # The same message again, as a broker redelivering it or a reconciler repeating it would send it.
        app = make_app(Settings(**{"broker_url": fresh_cluster.env["KEEPOUT_BROKER_URL"],
                                   "database_url": fresh_cluster.env["KEEPOUT_DATABASE_URL"]}))
        app.send_task(TASK_NAME, args=[job["id"]], task_id=job["id"], queue="keepout.small")
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while len(task_results(worker.log(), job["id"])) < 2:
            assert time.monotonic() < deadline, f"the duplicate message was not consumed:\n{worker.log()[-3000:]}"
            time.sleep(0.1)
        assert task_results(worker.log(), job["id"]) == ["succeeded", "skipped: the job is succeeded"]
        assert attempts(fresh_cluster, job["id"]) == 1, "run once"
        assert via_first.get(done["links"]["result"]).json() == via_second.get(done["links"]["result"]).json()


def test_a_cancelled_learn_stops_by_the_flag_in_the_store(fresh_cluster):
    api = fresh_cluster.server()
    worker = fresh_cluster.worker()
    with api.client(api_key=API_KEY) as client:
        learn = long_learn()
        learn["learn"]["max_iterations"] = 100_000  # far longer than the test: only the cancel ends it
        job = submit(client, "/v1/learn", learn)["id"]
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while client.get(f"/v1/jobs/{job}").json()["progress"] <= 0:
            assert time.monotonic() < deadline, "the learn never reported progress"
            time.sleep(0.1)
        pool_processes = worker.children()
        assert client.delete(f"/v1/jobs/{job}").json()["status"] == "cancelled"
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        while task_results(worker.log(), job) != ["cancelled"]:
            assert time.monotonic() < deadline, f"the learn did not stop:\n{worker.log()[-3000:]}"
            time.sleep(0.1)
        assert client.get(f"/v1/jobs/{job}").json()["status"] == "cancelled"
        time.sleep(3)  # past the revoke backstop's delay: it must not have killed anything
        assert worker.children() == pool_processes, "the flag stopped the run: no process was killed"


def test_kill9_of_a_worker_running_a_learn_delivers_it_again_and_it_succeeds(any_broker_cluster):
    fresh_cluster = any_broker_cluster
    api = fresh_cluster.server()
    doomed = fresh_cluster.worker(queues="big")
    with api.client(api_key=API_KEY) as client:
        job = submit(client, "/v1/learn", long_learn())["id"]
        wait_for(client, job, ("running",), timeout=EVENT_TIMEOUT_S)
        assert f"keepout.run[{job}] received" in doomed.log()
        os.killpg(doomed.process.pid, signal.SIGKILL)  # the worker's main process and its pool, at once
        doomed.process.wait(timeout=10)
        killed_at = time.time()
        rescuer = fresh_cluster.worker(queues="big")
        done = wait_for(client, job, timeout=EVENT_TIMEOUT_S)
        assert_finished_with_a_result(client, done)
        # Delivered again (by the broker, and maybe by the reconciler too): run once more, the rest skipped.
        results = task_results(rescuer.log(), job)
        assert results.count("succeeded") == 1 and all(r.startswith("skipped") for r in results if r != "succeeded"), results
        assert attempts(fresh_cluster, job) == 2, "run again once, after the kill"
        assert datetime.fromisoformat(done["started_at"]).timestamp() > killed_at, done


def test_batched_small_solves_each_run_once_and_carry_their_own_outcome(tmp_path):
    from tests.cluster.cluster import cluster
    from tests.cluster.conftest import FAST_LEASES
    from tests.service.scenarios import infeasible_scenario

    with cluster(tmp_path, KEEPOUT_BATCH_SIZE="4", **FAST_LEASES) as running:
        api = running.server()
        with api.client(api_key=API_KEY) as client:
            # Submitted at once: the group commit stores them together, and they are published together.
            bodies = [infeasible_scenario() if n % 5 == 0 else paper_scenario() for n in range(12)]
            with ThreadPoolExecutor(len(bodies)) as pool:
                ids = list(pool.map(lambda body: submit(client, "/v1/solve", body)["id"], bodies))
            worker = running.worker(queues="small")
            done = [wait_for(client, job_id, timeout=EVENT_TIMEOUT_S) for job_id in ids]
        assert [job["outcome"] for job in done] == ["infeasible" if n % 5 == 0 else "solved" for n in range(12)]
        assert "keepout.run_batch[" in worker.log(), "the jobs travelled several per message"
        assert all(attempts(running, job_id) == 1 for job_id in ids)


def _trial_claims(cluster, job_id: str) -> list[tuple[int, str, str, int]]:
    """(index, status, worker, attempts) of each of the job's shared trials."""
    engine = sa.create_engine(cluster.env["KEEPOUT_DATABASE_URL"])
    with engine.connect() as db:
        rows = db.execute(sa.text("SELECT trial_index, status, claim, attempts FROM experiment_trials WHERE job_id = :id "
                                  "ORDER BY trial_index"), {"id": job_id}).all()
    engine.dispose()
    return [(index, status, (claim or "").rsplit(":", 1)[0], attempts) for index, status, claim, attempts in rows]


def _coordinator(cluster, job_id: str) -> str:
    engine = sa.create_engine(cluster.env["KEEPOUT_DATABASE_URL"])
    with engine.connect() as db:
        claim = db.execute(sa.text("SELECT claim FROM jobs WHERE id = :id"), {"id": job_id}).scalar_one()
    engine.dispose()
    return claim.rsplit(":", 1)[0]


def test_an_experiment_fans_out_over_two_workers_trial_by_trial_and_a_helper_killed_mid_trial_loses_nothing(tmp_path):
    from tests.cluster.cluster import cluster

    # A short lease, so the killed helper's trial is taken over within the test's patience.
    with cluster(tmp_path, KEEPOUT_LEASE_S="6", KEEPOUT_HEARTBEAT_S="1") as running:
        api = running.server()
        running.worker(queues="big")
        running.worker(queues="big")
        with api.client(api_key=API_KEY) as client:
            # Enough trials that the coordinator is still running them when the killed helper's worker has
            # started its next pool process and asked for more: noisy ones (~0.1 s each on a fast machine,
            # where 40 with a noiseless half ran out before the helper came back).
            body = {"kind": "noise", "noise_levels_m": [5.0, 10.0], "trials_per_level": 40, "seed": 11}
            job = submit(client, "/v1/experiments", body)["id"]
            progress: list[float] = []
            deadline = time.monotonic() + EVENT_TIMEOUT_S
            helper_trial = None
            while helper_trial is None:  # wait until a worker other than the job's own runs one of its trials
                state = client.get(f"/v1/jobs/{job}").json()
                assert state["status"] in ("queued", "running"), f"the experiment ended before a helper ran a trial: {state}"
                progress.append(state["progress"])
                if state["status"] == "running":
                    coordinator = _coordinator(running, job)
                    helper_trial = next((t for t in _trial_claims(running, job) if t[1] == "running" and t[2] != coordinator), None)
                assert time.monotonic() < deadline, f"no helper took a trial:\n{running.workers[1].log()[-3000:]}"
                time.sleep(0.05)
            os.kill(int(helper_trial[2].rsplit(".", 1)[1]), signal.SIGKILL)  # the helper's pool process, mid-trial
            while (state := client.get(f"/v1/jobs/{job}").json())["status"] in ("queued", "running"):
                progress.append(state["progress"])
                assert time.monotonic() < deadline + EVENT_TIMEOUT_S, f"the experiment did not finish: {state}"
                time.sleep(0.05)
            assert state["status"] == "succeeded", state
            result = client.get(state["links"]["result"]).json()
            assert (result["trials_done"], result["trials_total"]) == (80, 80)
            assert progress == sorted(progress) and len(set(progress)) >= 3, progress
            claims = _trial_claims(running, job)
            assert [t[1] for t in claims] == ["done"] * 80
            assert len({t[2] for t in claims}) >= 2, claims  # run by more than the job's own worker
            taken_over = claims[helper_trial[0]]
            assert taken_over[3] == 2 and taken_over[2] != helper_trial[2], (helper_trial, taken_over)
            assert attempts(running, job) == 1, "the experiment itself ran once: only the killed trial ran again"
