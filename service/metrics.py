"""Prometheus metrics of one app: its own registry, so several apps (tests) never share counters."""

from __future__ import annotations

from collections.abc import Iterator
from typing import get_args

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

from schemas import JobKind, JobStatus
from service.store import JobStore

_SECONDS_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0)


class _JobsByState(Collector):
    """Jobs by kind and status, read from the store at scrape time (the store is the truth, not a counter)."""

    def __init__(self, store: JobStore) -> None:
        self.store = store

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily("keepout_jobs", "Jobs in the store by kind and status.", labels=["kind", "status"])
        counts = self.store.counts()
        for kind in get_args(JobKind):
            for status in get_args(JobStatus):
                family.add_metric([kind, status], counts.get((kind, status), 0))
        yield family


class Metrics:
    def __init__(self, store: JobStore) -> None:
        self.registry = CollectorRegistry()
        self.registry.register(_JobsByState(store))
        self.submitted = Counter("keepout_jobs_submitted_total", "Jobs accepted with 202.", ["kind"], registry=self.registry)
        self.finished = Counter("keepout_jobs_finished_total", "Runs that ended, by outcome.", ["kind", "status"], registry=self.registry)
        self.solve_seconds = Histogram("keepout_solve_seconds", "Time inside core.solve / core.learn per run.", ["kind"],
                                       buckets=_SECONDS_BUCKETS, registry=self.registry)
        self.run_seconds = Histogram("keepout_job_run_seconds", "Worker time per run, solve plus storing the result.",
                                     ["kind"], buckets=_SECONDS_BUCKETS, registry=self.registry)
        self.worker_restarts = Counter("keepout_worker_restarts_total", "Worker processes replaced, by reason.", ["reason"],
                                       registry=self.registry)
        self.workers_alive = Gauge("keepout_workers_alive", "Worker processes alive.", registry=self.registry)
        self.worker_rss_bytes = Gauge("keepout_worker_rss_bytes", "Resident memory of each worker slot's process after its last job.",
                                      ["slot"], registry=self.registry)
        self.rejected = Counter("keepout_submissions_rejected_total", "Submissions refused before queueing, by cause.",
                                ["cause"], registry=self.registry)
