"""RFC 9457 problem documents: every error the service answers, mapped in one place.

``problem_for`` turns any exception into a ``Problem``; the single exception handler serves it as
``application/problem+json``, and workers use the same mapping for the cause of a failed job.
"""

from __future__ import annotations

import errno
import logging
import re
from collections.abc import Iterable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from core.errors import ForwardSolveError, InvalidModelError, KeepoutError, SolverFaultError
from schemas import Problem
from service.storage.errors import StorageError

PROBLEM_MEDIA_TYPE = "application/problem+json"
_TYPE_BASE = "urn:keepout:problem:"
_log = logging.getLogger("keepout.service")


def problem_type(slug: str) -> str:
    return _TYPE_BASE + slug


class ServiceError(Exception):
    """An answer other than success, with its HTTP status, problem type and title."""

    status = 500
    slug = "internal-error"
    title = "Internal error"

    def __init__(self, detail: str, *, headers: dict[str, str] | None = None, errors: list[dict[str, Any]] | None = None) -> None:
        super().__init__(detail)
        self.detail, self.headers, self.errors = detail, headers, errors


class NotFound(ServiceError):
    status, slug, title = 404, "not-found", "Not found"


class JobNotFinished(ServiceError):
    status, slug, title = 409, "job-not-finished", "The job has not finished"


class JobCancelled(ServiceError):
    status, slug, title = 409, "job-cancelled", "The job was cancelled"


class JobAlreadyFinished(ServiceError):
    status, slug, title = 409, "job-already-finished", "The job has already finished"


class PayloadTooLarge(ServiceError):
    status, slug, title = 413, "payload-too-large", "Request body too large"


class UnsupportedMediaType(ServiceError):
    status, slug, title = 415, "unsupported-media-type", "The body must be application/json"


class BodyTimeout(ServiceError):
    status, slug, title = 408, "body-timeout", "The request body did not arrive in time"


class Unauthorized(ServiceError):
    status, slug, title = 401, "unauthorized", "API key required"


class IdempotencyKeyReused(ServiceError):
    status, slug, title = 422, "idempotency-key-reused", "Idempotency-Key reused with a different request"


class RecordingUnavailable(ServiceError):
    status, slug, title = 503, "recording-unavailable", "The recording could not be rendered"


class NotReady(ServiceError):
    status, slug, title = 503, "not-ready", "Service not ready"


class TooManyJobs(ServiceError):
    status, slug, title = 429, "too-many-jobs", "Too many queued and running jobs"


class StorageUnavailable(ServiceError):
    status, slug, title = 503, "storage-unavailable", "The job store cannot be written now"


class StorageFull(StorageUnavailable):
    slug, title = "storage-full", "The job store is full"


# How long a client told to come back (429, 503) is asked to wait.
RETRY_AFTER_S = 5


def is_storage_full(exc: BaseException) -> bool:
    """The store's database is full (SQLite's SQLITE_FULL, PostgreSQL's disk_full), or an ENOSPC from the file system."""
    if isinstance(exc, StorageError):
        return exc.full
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def storage_error(exc: BaseException) -> StorageUnavailable | None:
    """The 503 for a store that cannot be written (disk full, locked, I/O error); None for other exceptions.

    The text of the database's error stays in the log: it may name files or hosts.
    """
    if not isinstance(exc, StorageError) and not is_storage_full(exc):
        return None
    headers = {"Retry-After": str(RETRY_AFTER_S)}
    if is_storage_full(exc):
        return StorageFull("no space is left for the job store; nothing was stored: retry later", headers=headers)
    return StorageUnavailable("the job store cannot be written now; nothing was stored: retry later", headers=headers)


# --- the causes a job fails with, stored with the job (``failure``) and served by ``JobFailed`` -------


class JobTimedOut(ServiceError):
    status, slug, title = 504, "job-timeout", "Job timed out"


class WorkerCrashed(ServiceError):
    status, slug, title = 500, "worker-crashed", "Worker crashed"


class JobFailed(ServiceError):
    """GET .../result of a failed job: the stored cause, served by ``problem_for`` as ``served_failure``."""

    status, slug, title = 409, "job-failed", "The job failed"

    def __init__(self, stored: str) -> None:
        self.stored = Problem.model_validate_json(stored)
        super().__init__(self.stored.detail or self.stored.title)


def failure(exc: BaseException, *, job_id: str | None = None) -> dict[str, Any]:
    """The problem document a failed job is stored with; an unexpected exception's text stays in the log."""
    problem = problem_for(exc)
    if job_id is not None and problem.type == problem_type("internal-error"):
        problem.detail = f"unexpected error while running job {job_id}; see the server log"
    return problem.model_dump(exclude_none=True)


def failure_message(problem: dict[str, Any]) -> str:
    """The one-line ``message`` of a job that failed with ``problem``."""
    return problem.get("detail") or problem["title"]


def served_failure(stored: Problem, *, instance: str | None = None) -> Problem:
    """A failed job's cause as GET .../result answers it.

    A job's fault is an answer about that job, not a failure of this request: a 5xx cause is served as
    409 (the job has no result), keeping its type, title and detail. A 4xx cause (the request could not
    be learned from) keeps its status. Never a 5xx.
    """
    status = 409 if stored.status >= 500 else stored.status
    return stored.model_copy(update={"status": status, "instance": instance})


def field_path(loc: Iterable[Any], *, root: str = "(root)") -> str:
    """A validation error's location as a dotted field path: ``robots.0.position_m``."""
    return ".".join(str(part) for part in loc) or root


# A 422 lists at most this many field errors (each clipped), and says how many there were in all.
MAX_LISTED_ERRORS = 20
_MAX_ERROR_TEXT = 300


def _clip(text: str, limit: int = _MAX_ERROR_TEXT) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


def validation_errors(errors: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each error as its field path (``robots.0.position_m``), a JSON pointer into the body, and what is wrong."""
    listed = []
    for error in errors:
        loc = [part if isinstance(part, int) else str(part) for part in error.get("loc", ())]
        where, path = (loc[0], loc[1:]) if loc and loc[0] in ("body", "query", "header", "path") else ("body", loc)
        entry = {
            "field": _clip(field_path(path)),
            "in": where,
            "detail": _clip(error.get("msg", "")),
            "type": error.get("type", ""),
        }
        if where == "body":
            entry["pointer"] = _clip("#" + "".join("/" + str(part).replace("~", "~0").replace("/", "~1") for part in path))
        listed.append(entry)
    return listed


def invalid_request(error: ValidationError, where: str = "body") -> RequestValidationError:
    """Input validated by hand (e.g. to pass limits as context) is refused like FastAPI's own validation."""
    items = error.errors(include_url=False, include_context=False, include_input=False)
    return RequestValidationError([{**item, "loc": (where, *item["loc"])} for item in items])


def invalid_parameter(name: str, value: Any, error: Exception, where: str = "query") -> RequestValidationError:
    """A parameter refused after FastAPI's own validation, reported like FastAPI's own refusals."""
    return invalid_request(ValidationError.from_exception_data(name, [
        {"type": "value_error", "loc": (name,), "input": value, "ctx": {"error": str(error)}}]), where=where)


def problem_for(exc: BaseException, *, instance: str | None = None) -> Problem:
    """The problem document of any exception: the service's own, validation, HTTP, core errors, or a fault."""
    exc = storage_error(exc) or exc
    if isinstance(exc, JobFailed):
        return served_failure(exc.stored, instance=instance)
    if isinstance(exc, ServiceError):
        return Problem(type=problem_type(exc.slug), title=exc.title, status=exc.status, detail=exc.detail,
                       instance=instance, errors=exc.errors)
    if isinstance(exc, (RequestValidationError, ValidationError)):
        # A hostile body can hold hundreds of thousands of bad values: list the first few, count them all.
        every: list[dict[str, Any]] = list(exc.errors())  # type: ignore[arg-type]  # ErrorDetails are dicts
        errors = validation_errors(every[:MAX_LISTED_ERRORS])
        shown = "; ".join(f"{e['field']}: {_clip(e['detail'])}" for e in errors[:5])
        more = f" (the first {len(errors)} are listed)" if len(every) > len(errors) else ""
        return Problem(type=problem_type("validation-error"), title="Invalid request", status=422,
                       detail=f"{len(every)} invalid field(s){more}: {shown}", instance=instance, errors=errors,
                       error_count=len(every))
    if isinstance(exc, StarletteHTTPException):
        slug = {404: "not-found", 405: "method-not-allowed"}.get(exc.status_code, f"http-{exc.status_code}")
        return Problem(type=problem_type(slug), title=str(exc.detail) if exc.status_code != 404 else "Not found",
                       status=exc.status_code, detail=str(exc.detail), instance=instance)
    if isinstance(exc, InvalidModelError):
        return Problem(type=problem_type("invalid-model"), title="The request cannot be solved", status=422,
                       detail=str(exc), instance=instance)
    if isinstance(exc, ForwardSolveError):
        return Problem(type=problem_type("forward-solve-failed"), title="A forward solve inside learning failed",
                       status=500, detail=str(exc), instance=instance)
    if isinstance(exc, SolverFaultError):
        return Problem(type=problem_type("solver-fault"), title="Solver fault", status=500, detail=str(exc),
                       instance=instance)
    if isinstance(exc, KeepoutError):
        return Problem(type=problem_type("keepout-error"), title=type(exc).__name__, status=500, detail=str(exc), instance=instance)
    # Anything else is a defect: its text may hold paths or reprs, so it goes to the log, not to the client.
    return Problem(type=problem_type("internal-error"), title="Internal error", status=500,
                   detail="unexpected error; see the server log", instance=instance)


def problem_response(problem: Problem, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(problem.model_dump(exclude_none=True), status_code=problem.status,
                        media_type=PROBLEM_MEDIA_TYPE, headers=headers)


async def handle(request: Request, exc: Exception) -> JSONResponse:
    """The one exception handler of the app."""
    storage = storage_error(exc)
    if storage is not None:
        _log.warning("%s %s: storage error: %s", request.method, request.url.path, exc)
        exc = storage
    problem = problem_for(exc, instance=request.url.path)
    if problem.status >= 500 and not isinstance(exc, ServiceError):
        _log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
        # Do not leak internals to clients; the log has the traceback.
        problem.detail = "unexpected error; see the server log"
    headers = getattr(exc, "headers", None)
    if isinstance(exc, StarletteHTTPException) and exc.status_code == 405 and (allowed := _allowed_methods(request)):
        headers = {**(headers or {}), "Allow": allowed}
    return problem_response(problem, headers)


def _allowed_methods(request: Request) -> str:
    """The methods the OpenAPI document gives this path: the router's own 405 names only its first match's."""
    table = getattr(request.app.state, "allowed_methods", None)
    if table is None:
        table = request.app.state.allowed_methods = [
            (re.compile("^" + re.sub(r"\\{[^/]+\\}", "[^/]+", re.escape(path)) + "$"), sorted(m.upper() for m in methods))
            for path, methods in request.app.openapi()["paths"].items()]
    for pattern, methods in table:
        if pattern.match(request.url.path):
            return ", ".join(methods)
    return ""


def install(app: FastAPI) -> None:
    # StorageError has a handler of its own: the catch-all Exception handler answers, then re-raises.
    for kind in (ServiceError, RequestValidationError, ValidationError, StarletteHTTPException, KeepoutError,
                 StorageError, Exception):
        app.add_exception_handler(kind, handle)


# The API's contract: every operation documents these problem responses (clients can rely on one shape).
EVERY_OPERATION = (401, 404, 409, 413, 422)


def documented(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for problem statuses."""
    descriptions = {
        401: "API key missing or wrong",
        404: "No such job (or path)",
        409: "The job is not in a state that allows this",
        408: "The request body did not arrive within KEEPOUT_BODY_TIMEOUT_S",
        413: "Request body larger than the configured limit",
        415: "The body is not application/json",
        422: "Invalid request: each field path and what is wrong with it",
        429: "This client already has its limit of queued and running jobs; retry after `Retry-After` seconds",
        503: "Storage or workers are down",
    }
    return {
        status: {
            "description": descriptions[status],
            "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for status in statuses
    }

