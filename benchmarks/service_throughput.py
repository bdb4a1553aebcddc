"""End-to-end throughput of ``keepout serve``: paper-scenario solve jobs with recordings available.

    python benchmarks/service_throughput.py [--runs 5] [--jobs 1000] [--workers 2] [--connections 32]
    python benchmarks/service_throughput.py --setups embedded,celery-1,celery-2,celery-2-batch8 [--runs 3] [--jobs 500]

Starts a real server on a free port with a temporary data directory (recordings on: each is rendered
on its first download), measures a bare ``core.solve`` of the same scenario in this process, then
runs ``--runs`` loads on the same server, one after the other. Each load submits ``--jobs`` jobs
through ``--connections`` keep-alive connections as fast as the server accepts them, and watches
completion on ``/metrics`` (a few times a second: a watcher polling every job, or a 1,000-job list,
would measure itself). The client speaks HTTP/1.1 on raw sockets, so that its own CPU (it shares the
machine's cores with the server) is small next to the server's.

Every time reported comes from the server's own timestamps (``created_at`` -> ``finished_at``):
jobs/s per load (first job accepted to last job finished), p50/p99 submit-to-done; medians with the
min-max spread over the loads. Also: CPU per job of the API process, the workers and this client;
each worker's resident memory after the warm-up and after every load (over 5,000 jobs with the
defaults); and the first download of a few recordings (rendered then).

With ``--setups``, the same loads on several set-ups started side by side, interleaved (one load on
each in turn, ``--runs`` rounds), so every set-up is measured against the others under the same
machine load: ``embedded`` (SQLite and ``--workers`` pool processes), and ``celery-N[-batchB]``: one
API process (``--workers 0``) on a fresh PostgreSQL schema and RabbitMQ vhost, N ``keepout worker``
processes of one pool process each on the small lane, and B small jobs per message. Completion is
watched on ``keepout_jobs`` (read from the store at each scrape), which every set-up serves.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.cluster.cluster import cluster  # noqa: E402  (fresh PostgreSQL schema and RabbitMQ vhost, as the tests)
from tests.service.server import Server  # noqa: E402  (the same real-server harness as the tests)

WATCH_INTERVAL_S = 0.1
LOAD_TIMEOUT_S = 600.0


def bare_solve_ms(scenario: dict, repeats: int) -> float:
    import core
    from schemas import Scenario

    model = Scenario.model_validate(scenario)
    core.solve(model)  # build the template once, as a long-lived worker has
    started = time.perf_counter()
    for _ in range(repeats):
        core.solve(model)
    return (time.perf_counter() - started) / repeats * 1e3


class Connection:
    """One keep-alive HTTP/1.1 connection: a request, then its whole answer (Content-Length framed)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, path: str, body: bytes = b"") -> tuple[int, bytes]:
        try:
            return await self._exchange(method, path, body)
        except (asyncio.IncompleteReadError, ConnectionError):  # closed by the server's keep-alive timeout
            self.close()
            self.writer = None
            return await self._exchange(method, path, body)

    async def _exchange(self, method: str, path: str, body: bytes) -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        if body:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
        self.writer.write(head.encode() + b"\r\n" + body)
        assert self.reader is not None
        header = await self.reader.readuntil(b"\r\n\r\n")
        status = int(header[9:12])
        length = 0
        for line in header.split(b"\r\n")[1:]:
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        payload = await self.reader.readexactly(length)
        return status, payload

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def finished_runs(metrics_text: str) -> dict[str, float]:
    """Solve jobs by status, as the store holds them (the API's own run counters miss Celery workers' runs)."""
    counts: dict[str, float] = {}
    for line in metrics_text.splitlines():
        if line.startswith('keepout_jobs{kind="solve"'):
            status = line.split('status="', 1)[1].split('"', 1)[0]
            counts[status] = float(line.rsplit(" ", 1)[1])
    return counts


async def run_load(port: int, body: bytes, jobs: int, connections: int) -> tuple[list[float], float, float]:
    """Submit ``jobs`` and wait until all are done. Returns each job's submit-to-done seconds, the
    seconds from the first job accepted to the last finished (server clock), and the seconds spent submitting."""
    watcher = Connection("127.0.0.1", port)
    _, text = await watcher.request("GET", "/metrics")
    done_before = finished_runs(text.decode()).get("succeeded", 0.0)
    ids: list[str] = []
    remaining = iter(range(jobs))
    started = time.perf_counter()

    async def submitter() -> None:
        connection = Connection("127.0.0.1", port)
        try:
            for _ in remaining:
                status, answer = await connection.request("POST", "/v1/solve", body)
                if status != 202:
                    raise SystemExit(f"submission answered {status}: {answer[:300]!r}")
                ids.append(json.loads(answer)["id"])
        finally:
            connection.close()

    await asyncio.gather(*(submitter() for _ in range(connections)))
    submit_s = time.perf_counter() - started
    deadline = time.monotonic() + LOAD_TIMEOUT_S
    while True:
        _, text = await watcher.request("GET", "/metrics")
        counts = finished_runs(text.decode())
        if counts.get("failed", 0.0) or counts.get("cancelled", 0.0):
            raise SystemExit(f"runs ended other than succeeded: {counts}")
        if counts.get("succeeded", 0.0) - done_before >= jobs:
            break
        if time.monotonic() > deadline:
            raise SystemExit(f"not done within {LOAD_TIMEOUT_S} s: {counts}")
        await asyncio.sleep(WATCH_INTERVAL_S)
    # The server's timestamps of our jobs, page by page (newest first).
    wanted, stamps, cursor = set(ids), {}, None
    while len(stamps) < len(wanted):
        path = "/v1/jobs?kind=solve&limit=1000" + (f"&cursor={cursor}" if cursor else "")
        _, page = await watcher.request("GET", path)
        document = json.loads(page)
        for job in document["data"]:
            if job["id"] in wanted:
                stamps[job["id"]] = (datetime.fromisoformat(job["created_at"]), datetime.fromisoformat(job["finished_at"]))
        cursor = document["next_cursor"]
        if cursor is None:
            break
    watcher.close()
    latencies_s = [(end - begin).total_seconds() for begin, end in stamps.values()]
    elapsed_s = (max(end for _, end in stamps.values()) - min(begin for begin, _ in stamps.values())).total_seconds()
    return latencies_s, elapsed_s, submit_s


async def first_downloads(port: int, job_ids: list[str]) -> list[float]:
    connection = Connection("127.0.0.1", port)
    seconds = []
    for job_id in job_ids:
        began = time.perf_counter()
        status, payload = await connection.request("GET", f"/v1/jobs/{job_id}/recording.rrd")
        if status != 200 or not payload:
            raise SystemExit(f"recording of {job_id}: {status}")
        seconds.append(time.perf_counter() - began)
    connection.close()
    return seconds


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of one process, all its threads."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def percentile(values: list[float], fraction: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(fraction * (len(ordered) - 1))))]


def spread(values: list[float], digits: int = 0) -> str:
    return f"{statistics.median(values):.{digits}f} (min {min(values):.{digits}f}, max {max(values):.{digits}f})"


@contextmanager
def started(setup: str, root: Path, workers: int, env: dict[str, str]) -> Iterator[Server]:
    """A running set-up (see the module's docstring), stopped afterwards; yields its API server."""
    if setup == "embedded":
        server = Server(data_dir=root / setup, workers=workers, env=env).start()
        try:
            yield server
        finally:
            server.stop()
        return
    match = re.fullmatch(r"celery-(\d+)(?:-batch(\d+))?", setup)
    if match is None:
        raise SystemExit(f"unknown set-up {setup!r}: embedded, or celery-N[-batchB]")
    with cluster(root / setup, **env, KEEPOUT_BATCH_SIZE=match.group(2) or "1") as running:
        server = running.server()
        for _ in range(int(match.group(1))):
            running.worker(queues="small", concurrency=1)
        yield server


def compare(args: argparse.Namespace, body: bytes, env: dict[str, str]) -> int:
    setups = args.setups.split(",")
    rates: dict[str, list[float]] = {setup: [] for setup in setups}
    p99s: dict[str, list[float]] = {setup: [] for setup in setups}
    with tempfile.TemporaryDirectory(prefix="keepout-bench-") as tmp, ExitStack() as stack:
        servers = {setup: stack.enter_context(started(setup, Path(tmp), args.workers, env)) for setup in setups}
        for server in servers.values():
            asyncio.run(run_load(server.port, body, 100, args.connections))  # warm-up: templates, caches, connections
        for run in range(args.runs):
            for setup, server in servers.items():  # interleaved: each round loads every set-up in turn
                latencies_s, elapsed_s, _ = asyncio.run(run_load(server.port, body, args.jobs, args.connections))
                rates[setup].append(args.jobs / elapsed_s)
                p99s[setup].append(1e3 * percentile(latencies_s, 0.99))
                print(f"round {run + 1} {setup}: {rates[setup][-1]:.0f} jobs/s, p99 {p99s[setup][-1]:.0f} ms", flush=True)
    baseline = statistics.median(rates[setups[0]])
    print(f"\n{args.runs} rounds x {args.jobs} jobs per set-up, {len(os.sched_getaffinity(0))} cores shared by everything")
    print(f"{'set-up':<18}{'jobs/s median (min-max)':<28}{'p99 ms median (min-max)':<28}{'vs ' + setups[0]}")
    for setup in setups:
        print(f"{setup:<18}{spread(rates[setup]):<28}{spread(p99s[setup]):<28}{statistics.median(rates[setup]) / baseline:.2f}x")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="loads, one after the other, on the same server")
    parser.add_argument("--jobs", type=int, default=1000, help="jobs per load")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--connections", type=int, default=32)
    parser.add_argument("--recordings", type=int, default=3, help="recordings downloaded (rendered) after the loads")
    parser.add_argument("--setups", default=None, help="compare set-ups, interleaved: embedded,celery-1,celery-2,celery-2-batch8")
    args = parser.parse_args()

    cores = len(os.sched_getaffinity(0))  # what this process (and the server it starts) may run on
    scenario = json.loads((ROOT / "examples" / "paper_2robot.json").read_text())
    body = json.dumps(scenario).encode()
    # One client submits every job: the per-client limit would refuse most of them.
    env = {"KEEPOUT_RECORDINGS": "true", "KEEPOUT_API_KEY": "", "KEEPOUT_MAX_ACTIVE_JOBS_PER_CLIENT": "0",
           "KEEPOUT_LOG_LEVEL": os.environ.get("KEEPOUT_LOG_LEVEL", "info")}
    if args.setups:
        return compare(args, body, env)
    bare_ms = bare_solve_ms(scenario, repeats=200)
    with tempfile.TemporaryDirectory(prefix="keepout-bench-") as tmp:
        server = Server(data_dir=Path(tmp) / "data", workers=args.workers, env=env).start()
        try:
            asyncio.run(run_load(server.port, body, 50 * args.workers, args.connections))  # warm-up: templates, caches
            workers = server.worker_pids()
            rss = {pid: [rss_mb(pid)] for pid in workers}
            pids = (server.process.pid, os.getpid(), *workers)
            rates, p50s, p99s, submit_rates, cpu = [], [], [], [], {pid: 0.0 for pid in pids}
            for run in range(args.runs):
                before = {pid: cpu_seconds(pid) for pid in pids}
                latencies_s, elapsed_s, submit_s = asyncio.run(run_load(server.port, body, args.jobs, args.connections))
                for pid in pids:
                    cpu[pid] += cpu_seconds(pid) - before[pid]
                for pid in workers:
                    rss[pid].append(rss_mb(pid))
                rates.append(args.jobs / elapsed_s)
                submit_rates.append(args.jobs / submit_s)
                p50s.append(1e3 * percentile(latencies_s, 0.5))
                p99s.append(1e3 * percentile(latencies_s, 0.99))
                print(f"load {run + 1}: {rates[-1]:.0f} jobs/s, submitted at {submit_rates[-1]:.0f}/s, "
                      f"p50 {p50s[-1]:.0f} ms, p99 {p99s[-1]:.0f} ms", flush=True)
            replaced = sorted(set(server.worker_pids()) ^ set(workers))
            from urllib.request import urlopen

            with urlopen(f"{server.base_url}/v1/jobs?kind=solve&limit={args.recordings}") as answer:
                newest = [job["id"] for job in json.loads(answer.read())["data"]]
            renders_s = asyncio.run(first_downloads(server.port, newest))
        finally:
            server.stop()

    total = args.runs * args.jobs
    worker_cpu_ms = 1e3 * sum(cpu[pid] for pid in workers) / total
    rows = [
        ("loads x jobs", f"{args.runs} x {args.jobs} (after {50 * args.workers} warm-up jobs)"),
        ("workers (processes) / cores available", f"{args.workers} / {cores}"),
        ("recordings", "on (rendered on first download)"),
        ("throughput, end to end: median (min, max)", spread(rates) + " jobs/s"),
        ("submissions accepted", spread(submit_rates) + " /s"),
        ("submit-to-done p50", spread(p50s) + " ms"),
        ("submit-to-done p99", spread(p99s) + " ms"),
        ("bare core.solve (warm, this process)", f"{bare_ms:.2f} ms/job -> {cores * 1e3 / bare_ms:.0f} jobs/s on {cores} core(s)"),
        ("CPU per job: API process", f"{1e3 * cpu[server.process.pid] / total:.2f} ms"),
        ("CPU per job: workers (all)", f"{worker_cpu_ms:.2f} ms, of which core.solve ~{bare_ms:.2f} ms"),
        ("CPU per job: this client", f"{1e3 * cpu[os.getpid()] / total:.2f} ms"),
        ("CPU per job, all processes", f"{1e3 * sum(cpu.values()) / total:.2f} ms -> at most "
                                       f"{cores * total / sum(cpu.values()):.0f} jobs/s on {cores} core(s)"),
    ]
    for index, pid in enumerate(workers):
        # Least-squares slope of the RSS read after each load, against the jobs run by then (shared by the workers).
        done = [args.jobs * n / args.workers for n in range(len(rss[pid]))]
        slope = statistics.linear_regression(done, rss[pid]).slope if len(done) > 1 else 0.0
        rows.append((f"worker {index} RSS: after warm-up -> after the loads ({total + 50 * args.workers} jobs in all)",
                     " -> ".join(f"{mb:.0f}" for mb in (rss[pid][0], rss[pid][-1]))
                     + f" MB, slope {1e3 * slope:+.2f} MB per 1,000 of its jobs"))
    rows.append(("workers replaced during the loads", f"{len(replaced) // 2}"))
    rows.append(("first download of a recording (rendered then)", ", ".join(f"{s:.2f}" for s in renders_s) + " s"))
    width = max(len(name) for name, _ in rows)
    print()
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
