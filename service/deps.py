"""Typed dependencies of the routes: settings, store, pool, the API key check, job lookup, request bodies.

Dependencies that do not block are ``async``: FastAPI runs every sync dependency in its thread pool,
and a hop per lookup costs more than the lookup itself. Validating a body is CPU work, so it is a
sync dependency: it runs in the thread pool, not on the event loop.
"""

from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Header, Path, Request
from pydantic import BaseModel, ValidationError

from schemas import Job, LearnRequest, Scenario
from service.metrics import Metrics
from service.problems import NotFound, PayloadTooLarge, Unauthorized, invalid_request
from service.settings import Settings
from service.store import JobStore, StoredOutcome, StoredRecording
from service.workers import WorkerPool

_Model = TypeVar("_Model", bound=BaseModel)
_Found = TypeVar("_Found")


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> JobStore:
    return request.app.state.store


async def get_pool(request: Request) -> WorkerPool:
    return request.app.state.pool


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
PoolDep = Annotated[WorkerPool, Depends(get_pool)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


async def require_api_key(
    settings: SettingsDep,
    authorization: Annotated[str | None, Header(include_in_schema=False)] = None,
    x_api_key: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> None:
    """With ``KEEPOUT_API_KEY`` set, accept ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``."""
    if settings.api_key is None:
        return
    expected = settings.api_key.get_secret_value().encode()
    offered = x_api_key
    if offered is None and authorization and authorization.lower().startswith("bearer "):
        offered = authorization[7:].strip()
    if offered is None or not secrets.compare_digest(offered.encode(), expected):
        raise Unauthorized("send the API key as 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
                           headers={"WWW-Authenticate": 'Bearer realm="keepout"'})


JobIdDep = Annotated[str, Path(description="The job id returned by POST /v1/solve or /v1/learn.")]


def found(value: _Found | None, job_id: str) -> _Found:
    """The one 404 for a job: ``value`` is what a store lookup of ``job_id`` returned."""
    if value is None:
        raise NotFound(f"no job with id {job_id!r}")
    return value


# Each of these is the request's only lookup of the job: one query, with what the route needs.
def get_job(job_id: JobIdDep, store: StoreDep) -> Job:
    return found(store.get(job_id), job_id)


def get_outcome(job_id: JobIdDep, store: StoreDep) -> StoredOutcome:
    return found(store.outcome(job_id), job_id)


def get_recording(job_id: JobIdDep, store: StoreDep) -> StoredRecording:
    return found(store.recording_of(job_id), job_id)


JobDep = Annotated[Job, Depends(get_job)]
OutcomeDep = Annotated[StoredOutcome, Depends(get_outcome)]
RecordingDep = Annotated[StoredRecording, Depends(get_recording)]
IdempotencyKeyDep = Annotated[
    str | None,
    Header(alias="Idempotency-Key", min_length=1, max_length=255,
           description="Retrying with the same key and body returns the same job; another body gets 422."),
]


@dataclass(frozen=True)
class Submission:
    """A validated request body: its canonical JSON (what is stored, and what idempotency compares)."""

    canonical: str

    def fingerprint(self, kind: str, options: dict[str, Any]) -> str:
        text = f"{kind}\n{json.dumps(options, sort_keys=True)}\n{self.canonical}"
        return hashlib.sha256(text.encode()).hexdigest()


async def _read_limited(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"the body has {declared} bytes; the limit is {limit} (KEEPOUT_MAX_BODY_BYTES)")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise PayloadTooLarge(f"the body exceeds the limit of {limit} bytes (KEEPOUT_MAX_BODY_BYTES)")
    return bytes(body)


async def raw_body(request: Request, settings: SettingsDep) -> bytes:
    return await _read_limited(request, settings.max_body_bytes)


RawBodyDep = Annotated[bytes, Depends(raw_body)]


def _submission(raw: bytes, settings: Settings, model: type[_Model]) -> Submission:
    try:
        # Validated here rather than by FastAPI so that the configured limits reach the model as context.
        # From the bytes: pydantic's parser refuses invalid JSON and deep nesting as a ValidationError.
        validated = model.model_validate_json(raw, context={"limits": settings.limits})
    except ValidationError as error:
        raise invalid_request(error) from error
    return Submission(canonical=validated.model_dump_json())


def scenario_body(raw: RawBodyDep, settings: SettingsDep) -> Submission:
    return _submission(raw, settings, Scenario)


def learn_body(raw: RawBodyDep, settings: SettingsDep) -> Submission:
    return _submission(raw, settings, LearnRequest)


ScenarioBody = Annotated[Submission, Depends(scenario_body)]
LearnBody = Annotated[Submission, Depends(learn_body)]
