"""The Celery app of the broker backend: its queues (one per lane), delivery settings and its tasks.

Delivery: ``acks_late`` with ``reject_on_worker_lost``, so a worker killed mid-task has its message
delivered again (the store's lease then decides whether the job runs again); persistent messages on
durable queues; results are not kept by Celery (the job store has them). A Redis broker gets a
visibility timeout above the longest run, or it would deliver a running job's message a second time.
"""

from __future__ import annotations

from typing import Any

from celery import Celery
from kombu import Queue

from service.settings import Settings

TASK_NAME = "keepout.run"
# Several small jobs in one message (KEEPOUT_BATCH_SIZE): each is still claimed, run and stored on its own.
BATCH_TASK_NAME = "keepout.run_batch"
# An experiment's trials shared with other workers (service.trial_sharing): one message per helper asked for.
TRIALS_TASK_NAME = "keepout.trials"
# Queues by lane (service.store.Lanes): big jobs (learns, long horizons) apart, so small solves never wait behind them.
LANES = ("small", "big")
QUEUE_PREFIX = "keepout."
# A Redis visibility timeout this much above the longest run (KEEPOUT_JOB_TIMEOUT_S).
_VISIBILITY_MARGIN = 2.0


def queue_name(lane: str) -> str:
    return QUEUE_PREFIX + lane


def lane_of(cost: int, settings: Settings) -> str:
    return "big" if cost >= settings.big_job_cost else "small"


def make_app(settings: Settings) -> Celery:
    assert settings.broker_url is not None
    app = Celery("keepout", broker=settings.broker_url, set_as_current=False)
    options: dict[str, Any] = {}
    if settings.broker_url.startswith(("redis://", "rediss://")):
        options["visibility_timeout"] = int(_VISIBILITY_MARGIN * settings.job_timeout_s)
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,  # a task that raised or hit its hard limit is not redelivered
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        task_default_delivery_mode="persistent",
        task_queues=[Queue(queue_name(lane), durable=True) for lane in LANES],
        task_default_queue=queue_name("small"),
        worker_max_tasks_per_child=settings.worker_max_jobs or None,
        # Celery counts this in KiB of resident memory, checked after each task.
        worker_max_memory_per_child=int(settings.worker_max_rss_mb * 1024) or None,
        worker_hijack_root_logger=False,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=5,
        # Publishing gives up soon: the job is stored, and the reconciler publishes it once the broker is back.
        task_publish_retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 1},
        broker_transport_options=options,
        worker_cancel_long_running_tasks_on_connection_loss=False,
    )
    from service.queue import task

    app.task(name=TASK_NAME, bind=True, acks_late=True, reject_on_worker_lost=True)(task.run)
    app.task(name=BATCH_TASK_NAME, bind=True, acks_late=True, reject_on_worker_lost=True)(task.run_batch)
    app.task(name=TRIALS_TASK_NAME, bind=True, acks_late=True, reject_on_worker_lost=True)(task.help_trials)
    return app
