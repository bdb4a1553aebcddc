"""A full disk: the data directory on a small tmpfs, filled up while a job runs and others are queued.

Submissions get 503 with Retry-After (never 500), the worker that cannot store its result keeps it
and retries (no crash loop: the same process throughout), the API and its probes answer, and once
space returns everything resumes by itself: every job that was accepted, before or during the full
disk, succeeds. Checked by events, with generous timeouts.
"""

from __future__ import annotations

import errno
import os
import subprocess
import time
from pathlib import Path

import pytest

from tests.builders import paper_scenario
from tests.service.scenarios import slow_scenario
from tests.service.server import Server, metric, submit, wait_for

# A long check: .ci/run runs it after the everyday suite (pytest -m reliability).
pytestmark = pytest.mark.reliability

VOLUME_SIZE = "12m"
EVENT_TIMEOUT_S = 120.0
MAX_SUBMITS_WHILE_FULL = 300


@pytest.fixture
def small_volume(tmp_path):
    volume = tmp_path / "volume"
    volume.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={VOLUME_SIZE}", "tmpfs", str(volume)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN): {mounted.stderr.strip()}")
    try:
        yield volume
    finally:
        subprocess.run(["umount", "-l", str(volume)], check=False)


def fill(volume: Path) -> Path:
    """Write a file until the volume has no space left; returns it."""
    filler = volume / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for size in (1 << 20, 1 << 16, 1 << 12, 1 << 9):
            chunk = b"\0" * size
            try:
                while os.write(fd, chunk) == size:
                    pass
            except OSError as error:
                assert error.errno == errno.ENOSPC, error
    finally:
        os.close(fd)
    return filler


def test_a_full_disk_gives_503_and_everything_resumes_when_space_returns(small_volume):
    server = Server(data_dir=small_volume / "data", workers=1, env={})
    server.log_path = small_volume.parent / "server.log"  # the log is not on the full volume
    server.start()
    filler = None
    try:
        with server.client(timeout=30.0) as client:
            (worker,) = server.worker_pids()
            before = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(5)]
            for job_id in before:
                assert wait_for(client, job_id, timeout=EVENT_TIMEOUT_S)["status"] == "succeeded"
            # A slow job holds the one worker; jobs queued behind it are accepted while there is space.
            slow = submit(client, "/v1/solve", slow_scenario(1997))["id"]
            wait_for(client, slow, ("running",), timeout=EVENT_TIMEOUT_S)
            queued = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(5)]
            filler = fill(small_volume)

            accepted_while_full, refused = [], []
            for _ in range(MAX_SUBMITS_WHILE_FULL):
                response = client.post("/v1/solve", json=paper_scenario())
                assert response.status_code in (202, 503), f"{response.status_code}: {response.text}"
                if response.status_code == 202:
                    accepted_while_full.append(response.json()["id"])
                    continue
                refused.append(response)
                if len(refused) == 3:
                    break
            assert refused, f"no submission was refused in {MAX_SUBMITS_WHILE_FULL} on a full disk"
            for response in refused:
                body = response.json()
                assert response.headers["content-type"] == "application/problem+json"
                assert body["type"].endswith("storage-full") and int(response.headers["retry-after"]) > 0, body
                assert str(small_volume) not in response.text, "no path in the answer"
            assert client.get("/livez").status_code == 200
            # The slow job's result could not be stored: the worker keeps it and retries; the job is
            # still running, not failed, and its worker was not replaced.
            deadline = time.monotonic() + EVENT_TIMEOUT_S
            while "storing the outcome of job " + slow not in server.log_path.read_text():
                assert time.monotonic() < deadline, f"the worker never reported waiting to store:\n{server.log()}"
                time.sleep(0.1)
            assert client.get(f"/v1/jobs/{slow}").json()["status"] == "running"
            assert server.worker_pids() == [worker], "no crash loop: the same worker waits for the store"

            filler.unlink()  # space returns
            filler = None
            for job_id in [slow, *queued, *accepted_while_full]:
                job = wait_for(client, job_id, timeout=EVENT_TIMEOUT_S)
                assert job["status"] == "succeeded", job
            assert client.get(f"/v1/jobs/{slow}/result").json()["status"] == "solved"
            later = submit(client, "/v1/solve", paper_scenario())["id"]
            assert wait_for(client, later, timeout=EVENT_TIMEOUT_S)["status"] == "succeeded"
            assert client.get(f"/v1/jobs/{later}/recording.rrd").status_code == 200
            assert server.worker_pids() == [worker]
            assert metric(client, "keepout_worker_restarts_total", reason="crash") == 0
            assert metric(client, "keepout_jobs_submitted_total", kind="solve") == 12 + len(accepted_while_full)
        log = server.log_path.read_text()
        assert "supervisor tick failed" not in log and "Traceback" not in log, log[-4000:]
    finally:
        if filler is not None:
            filler.unlink(missing_ok=True)
        server.stop()
        os.sync()
