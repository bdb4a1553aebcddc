"""The service's log lines: one per job transition and one per request, both logfmt (``key=value``).

    event=queued job=<id> kind=solve cost=88 client=key:1f2e...
    event=running job=<id> kind=solve cost=88 wait_s=0.0031 worker=ab12cd34.0.0
    event=succeeded job=<id> kind=solve solve_s=0.0012 run_s=0.0019 worker=ab12cd34.0.0
    request method=POST path=/v1/solve status=202 duration_ms=1.84 job=<id>
"""

from __future__ import annotations

import logging
import re
import sys
import time
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

_jobs_log = logging.getLogger("keepout.jobs")
_http_log = logging.getLogger("keepout.http")
# Job ids are UUIDs: anything else in a path is not logged as a job.
_JOB_PATH = re.compile(r"^/v1/jobs/([0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12})(?:/|$)")
_MAX_LOGGED_PATH = 200


def configure(level: str) -> None:
    """The API process's ``keepout.*`` loggers on standard error (uvicorn configures only its own)."""
    logger = logging.getLogger("keepout")
    if not any(getattr(handler, "_keepout", False) for handler in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
        handler._keepout = True  # type: ignore[attr-defined]
        logger.addHandler(handler)
    logger.setLevel(level.upper())
    logger.propagate = False


def _logfmt(fields: dict[str, Any]) -> str:
    return " ".join(f"{name}={value:.4f}" if isinstance(value, float) else f"{name}={value}"
                    for name, value in fields.items() if value is not None)


def job_event(event: str, job_id: str, **fields: Any) -> None:
    """One line per job transition: queued, running, succeeded, failed or cancelled, with durations."""
    if _jobs_log.isEnabledFor(logging.INFO):
        _jobs_log.info(_logfmt({"event": event, "job": job_id, **fields}))


class RequestLog:
    """ASGI middleware: one info line per request, with the job id when the request names or creates one."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not _http_log.isEnabledFor(logging.INFO):
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        answer: dict[str, Any] = {"status": None, "location": None}

        async def record(message: Message) -> None:
            if message["type"] == "http.response.start":
                answer["status"] = message["status"]
                for name, value in message.get("headers", ()):
                    if name == b"location":
                        answer["location"] = value.decode("latin-1")
            await send(message)

        try:
            await self.app(scope, receive, record)
        finally:
            # The path as sent (still percent-encoded): a decoded one could carry spaces or line breaks into the log.
            raw = scope.get("raw_path")
            path = raw.decode("latin-1") if raw else scope.get("path", "").encode("unicode_escape").decode()
            found = _JOB_PATH.match(answer["location"] or path)
            shown = path if len(path) <= _MAX_LOGGED_PATH else path[:_MAX_LOGGED_PATH] + "…"
            _http_log.info("request " + _logfmt({
                "method": scope.get("method"), "path": shown, "status": answer["status"] or 500,
                "duration_ms": 1e3 * (time.perf_counter() - started), "job": found.group(1) if found else None}))
