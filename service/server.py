"""``keepout serve``: uvicorn on 127.0.0.1:8000 by default, with the worker pool of the app."""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from typing import Any

import uvicorn
from pydantic import ValidationError

from service.lock import DataDirectoryInUse, DataDirectoryLock
from service.logs import configure as configure_logging
from service.main import create_app
from service.problems import field_path
from service.settings import Settings


def run(*, host: str | None = None, port: int | None = None, data_dir: str | Path | None = None,
        workers: int | None = None) -> int:
    """Serve until stopped; every argument left None comes from the ``KEEPOUT_*`` settings. Returns an exit code."""
    overrides: dict[str, Any] = {name: value for name, value in (("host", host), ("port", port), ("data_dir", data_dir), ("workers", workers))
                 if value is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as error:
        for item in error.errors():
            print(f"error: invalid setting {field_path(item['loc'], root='settings')}: {item['msg']}", file=sys.stderr)
        return 2
    if not settings.loopback and settings.api_key is None and not settings.allow_anonymous:
        print(f"error: refusing to serve on {settings.host} without KEEPOUT_API_KEY: anyone who can reach it could "
              "submit, list and delete jobs; set KEEPOUT_API_KEY, or KEEPOUT_ALLOW_ANONYMOUS=true to accept that",
              file=sys.stderr)
        return 2
    try:
        lock = DataDirectoryLock(settings.data_dir).acquire()
    except DataDirectoryInUse as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    try:
        return _serve(settings)
    finally:
        lock.release()


def _serve(settings: Settings) -> int:
    configure_logging(settings.log_level)
    app = create_app(settings)
    server = uvicorn.Server(uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=settings.log_level,
        timeout_graceful_shutdown=5, access_log=False,  # service.logs.RequestLog logs each request
        limit_concurrency=settings.max_connections,
    ))
    # uvicorn re-raises the signal that stopped it once it has shut down; with the default handlers that
    # would kill the process before atexit (and our exit code) ran. A stop by signal is a clean stop here.
    previous = {sig: signal.signal(sig, _ignore) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0 if server.started else 1


def _ignore(signum: int, frame: object) -> None:
    pass
