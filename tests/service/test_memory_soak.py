"""Memory soak: 1,000 solve jobs through one worker with recordings on; its resident memory stays flat.

RSS is read from /proc after every batch once a warm-up has filled the caches, and a least-squares
line through those samples must rise less than 0.05 MB per job (the leak this replaces was ~1.2 MB
per job). A few recordings are downloaded on the way: rendering happens in processes of its own,
so the worker's memory must not move with it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.builders import paper_scenario
from tests.service.server import Server, submit, wait_for

# A long check: .ci/run runs it after the everyday suite (pytest -m reliability).
pytestmark = pytest.mark.reliability

JOBS = 1000
WARM_UP_JOBS = 200
BATCH = 50  # in flight at once, below the per-client limit
MAX_SLOPE_MB_PER_JOB = 0.05
JOB_TIMEOUT_S = 120.0


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


def test_a_workers_memory_stays_flat_over_1000_jobs(tmp_path):
    server = Server(data_dir=tmp_path / "data", workers=1, env={"KEEPOUT_RECORDINGS": "true"}).start()
    try:
        with server.client(timeout=60.0) as client:
            (worker,) = server.worker_pids()
            done, samples = 0, []  # (jobs done, RSS MB)
            while done < JOBS:
                ids = [submit(client, "/v1/solve", paper_scenario())["id"] for _ in range(BATCH)]
                for job_id in ids:
                    job = wait_for(client, job_id, timeout=JOB_TIMEOUT_S)
                    assert job["status"] == "succeeded", job
                done += BATCH
                if done % 250 == 0:
                    assert client.get(f"/v1/jobs/{ids[-1]}/recording.rrd").status_code == 200
                if done >= WARM_UP_JOBS:
                    samples.append((done, rss_mb(worker)))
            assert server.worker_pids() == [worker], "the same worker ran every job (none recycled or crashed)"
    finally:
        server.stop()
    jobs, rss = np.array(samples).T
    slope_mb_per_job = np.polyfit(jobs, rss, 1)[0]
    assert slope_mb_per_job < MAX_SLOPE_MB_PER_JOB, (
        f"worker RSS grows {slope_mb_per_job:.4f} MB/job over jobs {WARM_UP_JOBS}..{JOBS}: "
        + ", ".join(f"{int(n)}: {mb:.0f} MB" for n, mb in samples))
