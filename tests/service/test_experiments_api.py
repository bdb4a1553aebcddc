"""Experiment jobs through the API (POST /v1/experiments, .../result, .../artifacts/{name}), and their
artifacts in the job store on SQLite and PostgreSQL.

The files are read back independently: CSV with the csv module (columns, one row per trial), PNG
by its header (signature, IHDR width and height), recordings by rerun's own verifier. Cancelling is
checked by order of events, not by durations.
"""

from __future__ import annotations

import csv
import io
import struct
import time

import pytest

from service.store import Artifact
from tests.service.server import API_KEY, Server, submit, verify_rrd, wait_for

EXPERIMENT_TIMEOUT_S = 120.0
POLL_S = 0.02
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# A figure a reviewer can read, and no runaway canvas: pixels on each side.
SANE_PNG_PIXELS = (300, 5000)

VELOCITY_TRIAL_COLUMNS = ["n_robots", "velocity_sigma_m_s", "trial", "seed", "status", "solver", "min_separation_m"]
NOISE_TRIAL_COLUMNS = ["sigma_m", "trial", "seed", "status", "rotation_rate_rad_s", "koz_radius_m", "rotation_rate_ci95_low",
                       "rotation_rate_ci95_high", "koz_radius_ci95_low", "koz_radius_ci95_high", "rotation_rate_crb_sd_rad_s",
                       "koz_radius_crb_sd_m", "reconstruction_error_m2", "fit_rms_m", "iterations"]
SMALL_VELOCITY = {"kind": "velocity", "robot_counts": [2, 3], "velocity_sigmas_m_s": [0.0, 0.5], "trials_per_level": 3, "seed": 7}
# Many quick trials (6 robots, 15 couples): long enough to be cancelled while it runs.
LONG_VELOCITY = {"kind": "velocity", "robot_counts": [6], "velocity_sigmas_m_s": [0.1 * i for i in range(11)],
                 "trials_per_level": 150}


def _rows(content: bytes) -> tuple[list[str], list[dict[str, str]]]:
    reader = csv.DictReader(io.StringIO(content.decode()))
    rows = list(reader)
    return list(reader.fieldnames or []), rows


def _png_size(content: bytes) -> tuple[int, int]:
    assert content[:8] == PNG_SIGNATURE, "not a PNG"
    length, chunk = struct.unpack(">I4s", content[8:16])
    assert chunk == b"IHDR" and length == 13, "a PNG starts with its IHDR chunk"
    return struct.unpack(">II", content[16:24])


def _finished(client, body: dict, **kwargs) -> tuple[dict, dict]:
    job = submit(client, "/v1/experiments", body, **kwargs)
    assert job["kind"] == "experiment" and job["links"]["artifacts"] is None, job
    done = wait_for(client, job["id"], timeout=EXPERIMENT_TIMEOUT_S)
    assert done["status"] == "succeeded", f"{done} {client.get(done['links']['result']).text}"
    result = client.get(done["links"]["result"])
    assert result.status_code == 200, result.text
    return done, result.json()


def _artifact(client, job: dict, name: str, media_type: str) -> bytes:
    response = client.get(job["links"]["artifacts"][name])
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].split(";")[0] == media_type, (name, response.headers["content-type"])
    return response.content


def _check_figures(client, job: dict, result: dict) -> None:
    pngs = [a for a in result["artifacts"] if a["name"].endswith(".png")]
    assert pngs, result["artifacts"]
    for listed in pngs:
        content = _artifact(client, job, listed["name"], "image/png")
        assert len(content) == listed["size_bytes"]
        width, height = _png_size(content)
        assert all(SANE_PNG_PIXELS[0] <= side <= SANE_PNG_PIXELS[1] for side in (width, height)), (listed["name"], width, height)


def test_a_velocity_experiment_serves_its_tables_and_figures_and_the_same_seed_gives_the_same_trials(client):
    job, result = _finished(client, SMALL_VELOCITY, params={"name": "velocity-small", "tag": "experiments"})
    assert (result["kind"], result["trials_done"], result["trials_total"], result["cancelled"]) == ("velocity", 12, 12, False)
    assert job["name"] == "velocity-small" and job["tags"] == ["experiments"] and job["outcome"] == "solved"
    assert job["progress"] == 1.0 and job["message"] == "12/12 trials"
    listed = {a["name"]: a for a in result["artifacts"]}
    assert set(job["links"]["artifacts"]) == set(listed) >= {"trials.csv", "timings.csv", "summary.csv", "summary.json"}

    columns, rows = _rows(_artifact(client, job, "trials.csv", "text/csv"))
    assert columns == VELOCITY_TRIAL_COLUMNS
    assert len(rows) == 12
    counts = {(row["n_robots"], float(row["velocity_sigma_m_s"])) for row in rows}
    assert counts == {("2", 0.0), ("2", 0.5), ("3", 0.0), ("3", 0.5)}
    assert {row["status"] for row in rows} <= {"solved", "infeasible", "failed"}
    _, summary_rows = _rows(_artifact(client, job, "summary.csv", "text/csv"))
    assert len(summary_rows) == 4 and all(row["trials"] == "3" for row in summary_rows)
    summary = client.get(job["links"]["artifacts"]["summary.json"]).json()
    assert summary == result["summary"] and len(summary["levels"]) == 4
    # The solved fraction in the summary is the trials' own count.
    for level in summary["levels"]:
        mine = [r for r in rows if int(r["n_robots"]) == level["n_robots"] and float(r["velocity_sigma_m_s"]) == level["velocity_sigma_m_s"]]
        assert level["solved_fraction"] == sum(r["status"] == "solved" for r in mine) / len(mine)
    _check_figures(client, job, result)

    again, _ = _finished(client, SMALL_VELOCITY)
    assert again["id"] != job["id"]
    assert client.get(again["links"]["artifacts"]["trials.csv"]).content == client.get(job["links"]["artifacts"]["trials.csv"]).content
    other, _ = _finished(client, {**SMALL_VELOCITY, "seed": 8})
    assert client.get(other["links"]["artifacts"]["trials.csv"]).content != client.get(job["links"]["artifacts"]["trials.csv"]).content


def test_a_noise_experiment_learns_at_each_level_and_draws_its_bands(client):
    body = {"kind": "noise", "noise_levels_m": [0.0, 5.0], "trials_per_level": 2, "seed": 3}
    job, result = _finished(client, body)
    assert (result["trials_done"], result["trials_total"]) == (4, 4)
    columns, rows = _rows(_artifact(client, job, "trials.csv", "text/csv"))
    assert columns == NOISE_TRIAL_COLUMNS and len(rows) == 4
    assert sorted(float(row["sigma_m"]) for row in rows) == [0.0, 0.0, 5.0, 5.0]
    # Noiseless data: Table I's truth is recovered.
    for row in rows:
        if float(row["sigma_m"]) == 0.0:
            assert float(row["rotation_rate_rad_s"]) == pytest.approx(0.015, rel=1e-3)
            assert float(row["koz_radius_m"]) == pytest.approx(30.0, rel=1e-3)
    assert {"bands.png", "reconstruction.png", "omega_error.png"} <= set(job["links"]["artifacts"])
    _check_figures(client, job, result)


def trial_workers(database_url: str, job_id: str) -> dict[str, int]:
    """Trials run by each worker of an experiment job, from the job store's own rows."""
    import sqlalchemy as sa

    engine = sa.create_engine(database_url.replace("postgresql://", "postgresql+psycopg://"))
    try:
        with engine.connect() as db:
            claims = db.execute(sa.text("SELECT claim FROM experiment_trials WHERE job_id = :job AND status = 'done'"),
                                {"job": job_id}).scalars().all()
    finally:
        engine.dispose()
    workers: dict[str, int] = {}
    for claim in claims:
        workers[claim.rsplit(":", 1)[0]] = workers.get(claim.rsplit(":", 1)[0], 0) + 1
    return workers


def test_the_embedded_pool_shares_an_experiments_trials_between_its_workers_and_the_file_is_a_single_process_runs(tmp_path):
    import core
    from service.experiment_jobs import run

    server = Server(data_dir=tmp_path / "data", workers=2, env={"KEEPOUT_API_KEY": API_KEY, "KEEPOUT_LOG_LEVEL": "info"}).start()
    try:
        # Both workers on the Riccati path, as this process below: until its kernels are loaded a worker
        # answers with another path, whose equilibrium is as exact but not the same bits.
        deadline = time.monotonic() + EXPERIMENT_TIMEOUT_S
        while server.log_path.read_text().count("Riccati kernels ready") < 2:
            assert time.monotonic() < deadline, "the workers' kernels were not loaded"
            time.sleep(0.1)
        body = {"kind": "noise", "noise_levels_m": [0.0, 5.0], "trials_per_level": 4, "seed": 5}
        with server.client(api_key=API_KEY) as client:
            job, result = _finished(client, body)
            assert (result["trials_done"], result["trials_total"]) == (8, 8)
            by_worker = trial_workers(f"sqlite:///{server.data_dir / 'jobs.sqlite3'}", job["id"])
            assert len(by_worker) == 2 and sum(by_worker.values()) == 8, by_worker
            shared = _artifact(client, job, "trials.csv", "text/csv")
    finally:
        server.stop()
    core.warm_up()
    alone = run(_velocity_request(body), lambda fraction, message: None, recordings=False, recording_timeout_s=60.0)
    assert shared == {a.name: a for a in alone.artifacts}["trials.csv"].content


@pytest.mark.parametrize(("body", "figure", "columns"), [
    ({"kind": "generalize", "robots": 3}, "trajectories.png", ["robot_id", "step", "t_s", "x_m", "y_m", "fx_n", "fy_n"]),
    ({"kind": "3d"}, "trajectories_3d.png", ["robot_id", "step", "t_s", "x_m", "y_m", "z_m", "fx_n", "fy_n", "fz_n"]),
])
def test_generalize_and_3d_serve_the_plan_its_figure_and_its_recording(client, tmp_path, body, figure, columns):
    job, result = _finished(client, body)
    assert {"plan.csv", figure, "plan.rrd", "summary.json"} <= set(job["links"]["artifacts"]), job["links"]
    plan_columns, rows = _rows(_artifact(client, job, "plan.csv", "text/csv"))
    assert plan_columns == columns
    robots = {row["robot_id"] for row in rows}
    steps = 44  # Table I's horizon, which both plans keep
    assert len(robots) == (body.get("robots", 2)) and len(rows) == len(robots) * (steps + 1)
    _check_figures(client, job, result)
    recording = _artifact(client, job, "plan.rrd", "application/vnd.rerun.rrd")
    path = tmp_path / "plan.rrd"
    path.write_bytes(recording)
    verify_rrd(path)
    # The job's recording link serves the same file.
    assert client.get(job["links"]["recording"]).content == recording


def test_cancelling_a_running_experiment_keeps_the_trials_done(client):
    cancel_keeps_the_trials_done(client, client)


def cancel_keeps_the_trials_done(client, other) -> None:
    """Submit a long experiment through ``client``, cancel it once trials are done, read what was kept through ``other``."""
    job = submit(client, "/v1/experiments", LONG_VELOCITY)
    total = len(LONG_VELOCITY["velocity_sigmas_m_s"]) * LONG_VELOCITY["trials_per_level"]
    seen = []
    deadline = time.monotonic() + EXPERIMENT_TIMEOUT_S
    while len(set(seen)) < 2 or seen[-1] == 0.0:  # progress reported twice, rising: trials are being done
        state = client.get(f"/v1/jobs/{job['id']}").json()
        assert state["status"] in ("queued", "running"), f"the experiment ended before it could be cancelled: {state}"
        seen.append(state["progress"])
        assert time.monotonic() < deadline, f"no progress within {EXPERIMENT_TIMEOUT_S} s: {seen[-5:]}"
        time.sleep(POLL_S)
    assert seen == sorted(seen), "progress never goes back"
    # While it runs, its artifacts are not there yet: 409, not 404.
    running = client.get(f"/v1/jobs/{job['id']}/artifacts/trials.csv")
    assert running.status_code == 409 and running.headers["content-type"] == "application/problem+json", running.text
    assert client.get(f"/v1/jobs/{job['id']}/result").status_code == 409

    cancelled = client.delete(f"/v1/jobs/{job['id']}")
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled", cancelled.text
    deadline = time.monotonic() + EXPERIMENT_TIMEOUT_S
    while (answer := other.get(f"/v1/jobs/{job['id']}/result")).status_code != 200:
        assert answer.status_code == 409, answer.text
        assert time.monotonic() < deadline, f"the cancelled run kept nothing within {EXPERIMENT_TIMEOUT_S} s: {answer.text}"
        time.sleep(POLL_S)
    result = answer.json()
    assert result["cancelled"] is True and result["trials_total"] == total
    assert 1 <= result["trials_done"] < total, result["trials_done"]
    state = other.get(f"/v1/jobs/{job['id']}").json()
    assert state["status"] == "cancelled" and f"{result['trials_done']}/{total} trials kept" in state["message"], state
    _, rows = _rows(other.get(state["links"]["artifacts"]["trials.csv"]).content)
    assert len(rows) == result["trials_done"]
    # The trials kept are the first ones, in order: the run stopped, it did not skip.
    assert [int(row["trial"]) for row in rows] == [i % LONG_VELOCITY["trials_per_level"] for i in range(len(rows))]

    # Purged, the job takes its artifacts with it.
    assert client.delete(f"/v1/jobs/{job['id']}", params={"purge": "true"}).status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/trials.csv").status_code == 404


@pytest.mark.parametrize(("body", "field"), [
    ({"kind": "velocity", "trials_per_level": 0}, "trials_per_level"),
    ({"kind": "noise", "noise_levels_m": [-1.0]}, "noise_levels_m"),
    ({"kind": "velocity", "robot_counts": [2, 3, 4, 5, 6], "trials_per_level": 200}, "velocity"),
    ({"kind": "bogus"}, "kind"),
    ({"trials_per_level": 3}, "kind"),
    ({"kind": "3d", "unknown": 1}, "unknown"),
    ({"kind": "noise", "learn_initial_state": 0}, "learn_initial_state"),
])
def test_a_bad_experiment_is_refused_naming_the_field(client, body, field):
    response = client.post("/v1/experiments", json=body)
    assert response.status_code == 422, response.text
    assert response.headers["content-type"] == "application/problem+json"
    assert any(field in error["field"] for error in response.json()["errors"]), response.json()


def test_artifacts_that_are_not_there_are_404_naming_them(client):
    job, _ = _finished(client, {**SMALL_VELOCITY, "robot_counts": [2], "velocity_sigmas_m_s": [0.0]})
    missing = client.get(f"/v1/jobs/{job['id']}/artifacts/plan.rrd")
    assert missing.status_code == 404 and "'plan.rrd'" in missing.json()["detail"] and "trials.csv" in missing.json()["detail"]
    assert client.get(job["links"]["recording"]).status_code == 404, "a velocity sweep has no plan to record"
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/..%2Fjobs.sqlite3").status_code in (404, 422)
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/.hidden").status_code == 422
    assert client.get(f"/v1/jobs/{job['id']}/export", params={"format": "csv"}).status_code == 422
    solve = wait_for(client, submit(client, "/v1/solve", _paper())["id"])
    not_experiment = client.get(f"/v1/jobs/{solve['id']}/artifacts/trials.csv")
    assert not_experiment.status_code == 404 and "only experiment jobs" in not_experiment.json()["detail"]
    assert solve["links"]["artifacts"] is None
    assert client.get("/v1/jobs/no-such-job/artifacts/trials.csv").status_code == 404


def test_a_retried_submission_with_its_idempotency_key_is_the_same_job(client):
    headers = {"Idempotency-Key": f"experiment-{time.time_ns()}"}
    first = client.post("/v1/experiments", json=SMALL_VELOCITY, headers=headers)
    again = client.post("/v1/experiments", json=SMALL_VELOCITY, headers=headers)
    assert first.status_code == again.status_code == 202 and first.json()["id"] == again.json()["id"]
    assert again.headers["idempotent-replayed"] == "true" and first.headers["location"] == first.json()["links"]["self"]
    assert client.post("/v1/experiments", json={**SMALL_VELOCITY, "seed": 9}, headers=headers).status_code == 422
    # Finished before the next test, which shares the server's workers.
    assert wait_for(client, first.json()["id"], timeout=EXPERIMENT_TIMEOUT_S)["status"] == "succeeded"


@pytest.mark.reliability
def test_on_the_celery_backend_any_replica_serves_the_artifacts_and_a_cancel_keeps_the_trials(tmp_path):
    from tests.cluster.cluster import cluster

    with cluster(tmp_path) as running:
        first, second = running.server(), running.server()
        running.worker()
        with first.client(api_key=API_KEY) as via_first, second.client(api_key=API_KEY) as via_second:
            job = submit(via_first, "/v1/experiments", SMALL_VELOCITY)
            done = wait_for(via_second, job["id"], timeout=EXPERIMENT_TIMEOUT_S)
            assert done["status"] == "succeeded", done
            _, rows = _rows(_artifact(via_second, done, "trials.csv", "text/csv"))
            assert len(rows) == 12
            cancel_keeps_the_trials_done(via_first, via_second)


def _paper() -> dict:
    from tests.builders import paper_scenario

    return paper_scenario()


# --- the worker's side, in this process --------------------------------------------------------------


def _velocity_request(body: dict):
    from pydantic import TypeAdapter

    from schemas.experiment import ExperimentRequest

    return TypeAdapter(ExperimentRequest).validate_python(body)


def test_a_refused_progress_report_stops_the_run_after_that_trial_and_keeps_the_trials_done():
    from service.experiment_jobs import run
    from service.workers import RunStopped

    reports = []

    def report(fraction: float, message: str) -> None:
        reports.append(message)
        if len(reports) == 3:  # the store refuses the third report: the job was cancelled meanwhile
            raise RunStopped("cancelled")

    outcome = run(_velocity_request(SMALL_VELOCITY), report, recordings=False, recording_timeout_s=60.0)
    assert outcome.cancelled and not outcome.out_of_time and reports == ["1/12 trials", "2/12 trials", "3/12 trials"]
    trials = {a.name: a for a in outcome.artifacts}["trials.csv"]
    assert len(_rows(trials.content)[1]) == 3 and outcome.message == "3/12 trials"


def test_an_experiment_past_its_time_budget_starts_no_further_trial_and_says_so(tmp_path):
    from service.experiment_jobs import run
    from service.settings import Settings
    from service.workers import WorkerConfig

    outcome = run(_velocity_request(SMALL_VELOCITY), lambda fraction, message: None, recordings=False, recording_timeout_s=60.0,
                  deadline=time.perf_counter())
    assert outcome.cancelled and outcome.out_of_time and outcome.message.startswith("0/12 trials (stopped before its run's timeout")
    columns, rows = _rows({a.name: a for a in outcome.artifacts}["trials.csv"].content)
    assert columns == VELOCITY_TRIAL_COLUMNS and rows == []
    # The budget leaves a tenth of the timeout (at least 10 s) for figures and storing.
    config = WorkerConfig.of(Settings(data_dir=tmp_path, job_timeout_min_s=60.0, job_timeout_ms_per_cost=10.0, job_timeout_s=900.0))
    assert config.experiment_budget_s(0) == 50.0 and config.experiment_budget_s(10**9) == 810.0


# --- the store, on both databases ----------------------------------------------------------------------


FILES = [Artifact("trials.csv", "text/csv", b"a,b\n1,2\n"), Artifact("bands.png", "image/png", PNG_SIGNATURE + bytes(range(256)))]


def test_artifacts_are_stored_with_the_outcome_and_deleted_with_their_job(store):
    job, _ = store.submit("experiment", "{}", {})
    claimed = store.claim("w1")
    assert claimed is not None and claimed.id == job.id
    assert store.finish(claimed.claim, "succeeded", "2/2 trials", result="{}", outcome="solved", artifacts=FILES)
    stored = store.artifact(job.id, "bands.png")
    assert stored is not None and stored.artifact == FILES[1], "binary content comes back byte for byte"
    assert stored.job.links.artifacts == {f.name: f"/v1/jobs/{job.id}/artifacts/{f.name}" for f in FILES}
    assert store.artifact(job.id, "absent.csv").artifact is None
    assert store.artifact("no-such-job", "trials.csv") is None
    assert store.delete(job.id)
    with store.engine.connect() as db:
        from service.storage.tables import artifacts

        assert db.execute(artifacts.select()).all() == [], "deleted with their job"


def test_a_cancelled_run_keeps_its_trials_once_and_only_on_its_own_cancelled_job(store):
    job, _ = store.submit("experiment", "{}", {})
    claimed = store.claim("w1")
    assert claimed is not None
    assert not store.keep_cancelled_run(claimed.claim, "kept", result="{}", artifacts=FILES), "still running: finish, not keep"
    store.cancel(job.id)
    assert not store.finish(claimed.claim, "succeeded", "done", result="{}", artifacts=FILES), "cancelled: fenced"
    assert store.keep_cancelled_run(claimed.claim, "cancelled by request; 1/2 trials kept", result='{"partial": 1}', artifacts=FILES)
    assert not store.keep_cancelled_run(claimed.claim, "again", result="{}", artifacts=FILES), "kept once"
    outcome = store.outcome(job.id)
    assert outcome is not None and outcome.status == "cancelled" and outcome.result == '{"partial": 1}'
    assert outcome.job.message == "cancelled by request; 1/2 trials kept" and set(outcome.job.links.artifacts or {}) == {"trials.csv", "bands.png"}
    # A finished job past retention is purged with its artifacts.
    assert store.purge_finished_before(time.time() + 1) == [job.id]
    assert store.artifact(job.id, "trials.csv") is None
