"""End-to-end throughput of ``keepout serve``: 200 paper-scenario solve jobs submitted concurrently.

    python benchmarks/service_throughput.py [--jobs 200] [--workers 2] [--concurrency 64] [--no-recordings]

Starts a real server on a free port with a temporary data directory, measures a bare ``core.solve``
of the same scenario in this process, then submits every job at once (HTTP/1.1, ``--concurrency``
connections) and watches completion through ``GET /v1/jobs`` (one client polling the list, as a
dashboard would; per-job polling by 200 clients would measure the poller, not the service).

Every time reported comes from the server's own timestamps (``created_at`` -> ``finished_at``), so the
list poll's granularity (``LIST_POLL_S``) is in none of them: jobs/s end to end (first job accepted to
last job finished), p50/p99 submit-to-done, and the service's overhead per job over the bare solve.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.service.server import Server  # noqa: E402  (the same real-server harness as the tests)

LIST_POLL_S = 0.05


def bare_solve_ms(scenario: dict, repeats: int) -> float:
    import core
    from schemas import Scenario

    model = Scenario.model_validate(scenario)
    core.solve(model)  # build the template once, as a long-lived worker has
    started = time.perf_counter()
    for _ in range(repeats):
        core.solve(model)
    return (time.perf_counter() - started) / repeats * 1e3


async def run_load(base_url: str, scenario: dict, jobs: int, concurrency: int) -> tuple[list[float], float]:
    """Submit ``jobs`` at once; returns each job's submit-to-done seconds and the seconds from the first
    job accepted to the last finished, all on the server's clock."""
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=base_url, limits=limits, timeout=60.0) as client:
        submitted: set[str] = set()
        done: set[str] = set()
        body = json.dumps(scenario).encode()
        headers = {"content-type": "application/json"}
        earlier = {job["id"] for job in (await client.get("/v1/jobs", params={"limit": 1000})).json()["data"]}
        start = time.perf_counter()

        async def submit_one() -> None:
            response = await client.post("/v1/solve", content=body, headers=headers)
            response.raise_for_status()
            submitted.add(response.json()["id"])

        async def watch() -> None:  # only to know when every job is done; no time is taken here
            while len(done) < jobs:
                page = (await client.get("/v1/jobs", params={"kind": "solve", "limit": 1000})).json()
                for job in page["data"]:
                    if job["status"] in ("succeeded", "failed", "cancelled") and job["id"] not in done and job["id"] not in earlier:
                        if job["status"] != "succeeded":
                            raise SystemExit(f"job {job['id']} ended {job['status']}: {job['message']}")
                        done.add(job["id"])
                await asyncio.sleep(LIST_POLL_S)

        watcher = asyncio.create_task(watch())
        await asyncio.gather(*(submit_one() for _ in range(jobs)))
        submit_s = time.perf_counter() - start
        await asyncio.wait_for(watcher, timeout=300)
        page = (await client.get("/v1/jobs", params={"kind": "solve", "limit": 1000})).json()
        ours = [job for job in page["data"] if job["id"] in submitted]
        created = [datetime.fromisoformat(job["created_at"]) for job in ours]
        finished = [datetime.fromisoformat(job["finished_at"]) for job in ours]
        latencies_s = [(end - begin).total_seconds() for begin, end in zip(created, finished)]
        elapsed = (max(finished) - min(created)).total_seconds()
    print(f"submitted {jobs} jobs in {submit_s:.2f} s ({jobs / submit_s:.0f} submissions/s)")
    return latencies_s, elapsed


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of one process, all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentile(values: list[float], fraction: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(fraction * (len(ordered) - 1))))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--concurrency", type=int, default=64)
    parser.add_argument("--no-recordings", action="store_true", help="measure without writing Rerun recordings")
    args = parser.parse_args()

    cores = len(os.sched_getaffinity(0))  # what this process (and the server it starts) may run on
    scenario = json.loads((ROOT / "examples" / "paper_2robot.json").read_text())
    bare_ms = bare_solve_ms(scenario, repeats=100)
    with tempfile.TemporaryDirectory(prefix="keepout-bench-") as tmp:
        env = {"KEEPOUT_RECORDINGS": "false" if args.no_recordings else "true", "KEEPOUT_API_KEY": ""}
        server = Server(data_dir=Path(tmp) / "data", workers=args.workers, env=env).start()
        try:
            # One warm-up job per worker so every template is built before the clock starts.
            asyncio.run(run_load(server.base_url, scenario, args.workers * 2, args.concurrency))
            workers = server.worker_pids()
            before = {pid: cpu_seconds(pid) for pid in (server.process.pid, os.getpid(), *workers)}
            latencies_s, elapsed = asyncio.run(run_load(server.base_url, scenario, args.jobs, args.concurrency))
            used = {pid: cpu_seconds(pid) - start for pid, start in before.items()}
        finally:
            server.stop()

    latency_ms = [1e3 * v for v in latencies_s]
    rate = args.jobs / elapsed
    busy = min(args.workers, cores)  # processes that can run at once
    per_job_ms = 1e3 * elapsed * busy / args.jobs  # worker-time each job cost, end to end
    rows = [
        ("jobs", f"{args.jobs}"),
        ("workers (processes)", f"{args.workers}"),
        ("cores available", f"{cores}"),
        ("recordings", "off" if args.no_recordings else "on"),
        ("throughput, end to end", f"{rate:.1f} jobs/s"),
        ("submit-to-done p50 / p99 (server clock)", f"{percentile(latency_ms, 0.5):.0f} / {percentile(latency_ms, 0.99):.0f} ms"),
        ("bare core.solve (warm, this process)", f"{bare_ms:.2f} ms/job -> {busy * 1e3 / bare_ms:.0f} jobs/s on {busy} core(s)"),
        (f"service cost per job (elapsed x {busy} / jobs)", f"{per_job_ms:.2f} ms"),
        ("overhead over bare core.solve", f"{per_job_ms - bare_ms:.2f} ms/job ({per_job_ms / bare_ms:.1f}x)"),
        ("CPU per job: API process", f"{1e3 * used[server.process.pid] / args.jobs:.2f} ms"),
        ("CPU per job: workers", f"{1e3 * sum(used[pid] for pid in workers) / args.jobs:.2f} ms"),
        ("CPU per job: this client", f"{1e3 * used[os.getpid()] / args.jobs:.2f} ms"),
    ]
    width = max(len(name) for name, _ in rows)
    print()
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
