"""``keepout worker``: a Celery worker with the project's app, consuming the lanes' queues."""

from __future__ import annotations

import os
import sys

from service.queue.app import LANES, make_app, queue_name
from service.settings import get_settings
from service.workers import KERNELS_LOCK

# Learns and other big jobs run for seconds to minutes: a worker holding one in reserve would keep it
# from an idle worker. Small solves take milliseconds: a few in reserve save the round trips.
_SMALL_PREFETCH = 4


def run(*, queues: list[str] | None = None, concurrency: int | None = None) -> int:
    settings = get_settings()
    if settings.broker_url is None:
        print("error: keepout worker needs KEEPOUT_BROKER_URL (and a shared KEEPOUT_DATABASE_URL)", file=sys.stderr)
        return 2
    lanes = queues or list(LANES)
    unknown = sorted(set(lanes) - set(LANES))
    if unknown:
        print(f"error: unknown queue(s) {', '.join(unknown)}; the queues are {', '.join(LANES)}", file=sys.stderr)
        return 2
    # The kernels are loaded (or, on a fresh install, compiled) here, before the pool forks: its processes
    # inherit them. Compiling inside a pool process would starve its heartbeat for the length of a compile.
    import core

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    core.warm_up(lock_path=settings.data_dir / KERNELS_LOCK)
    app = make_app(settings)
    prefetch = 1 if "big" in lanes else _SMALL_PREFETCH
    argv = ["worker", "--loglevel", settings.log_level.upper(), "-Q", ",".join(queue_name(lane) for lane in lanes),
            "--prefetch-multiplier", str(prefetch), "-O", "fair", "--without-gossip", "--without-mingle",
            # One node name per worker process on a host: two with the same name cannot share the broker.
            "-n", f"keepout-{'-'.join(lanes)}-{os.getpid()}@%h"]
    if concurrency is not None:
        argv += ["--concurrency", str(concurrency)]
    app.worker_main(argv)
    return 0
