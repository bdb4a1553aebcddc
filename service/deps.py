"""Typed dependencies of the routes: settings, store, pool, the API key check, job lookup, request bodies.

Dependencies that do not block are ``async``: FastAPI runs every sync dependency in its thread pool,
and a hop per lookup costs more than the lookup itself. Validating a body is CPU work, so it is a
sync dependency: it runs in the thread pool, not on the event loop.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import secrets
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Header, Path, Request
from pydantic import BaseModel, ValidationError

from schemas import Job, LearnRequest, Scenario
from service.cost import estimate
from service.metrics import Metrics
from service.recorder import Recorder
from service.problems import BodyTimeout, NotFound, PayloadTooLarge, Unauthorized, UnsupportedMediaType, invalid_request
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


async def get_recorder(request: Request) -> Recorder:
    return request.app.state.recorder


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
PoolDep = Annotated[WorkerPool, Depends(get_pool)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
RecorderDep = Annotated[Recorder, Depends(get_recorder)]


async def require_api_key(
    settings: SettingsDep,
    authorization: Annotated[str | None, Header(include_in_schema=False)] = None,
    x_api_key: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> None:
    """With ``KEEPOUT_API_KEY`` set, accept ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``."""
    if settings.api_key is None:
        return
    expected = settings.api_key.get_secret_value().encode()
    offered = [x_api_key] if x_api_key is not None else []
    if authorization and authorization.lower().startswith("bearer "):
        offered.append(authorization[7:].strip())
    # Either header carrying the right key is enough: a stale X-API-Key must not override a good token.
    if not any(secrets.compare_digest(key.encode(), expected) for key in offered):
        raise Unauthorized("send the API key as 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
                           headers={"WWW-Authenticate": 'Bearer realm="keepout"'})


async def client_identity(request: Request, settings: SettingsDep) -> str:
    """Who a job counts against for max_active_jobs_per_client: the API key (by digest), else the address.

    With one configured key every holder of it is one client, so the limit bounds the whole service.
    """
    if settings.api_key is not None:
        digest = hashlib.sha256(settings.api_key.get_secret_value().encode()).hexdigest()[:16]
        return f"key:{digest}"
    return f"addr:{request.client.host if request.client else 'unknown'}"


ClientDep = Annotated[str, Depends(client_identity)]


JobIdDep = Annotated[str, Path(description="The job id returned by POST /v1/solve or /v1/learn.")]


def found(value: _Found | None, job_id: str) -> _Found:
    """The one 404 for a job: ``value`` is what a store lookup of ``job_id`` returned."""
    if value is None:
        shown = job_id if len(job_id) <= 64 else job_id[:64] + "…"
        raise NotFound(f"no job with id {shown!r}")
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
    """A validated request body: its canonical JSON (what is stored, and what idempotency compares)
    and its cost estimate (service.cost)."""

    canonical: str
    cost: int

    def fingerprint(self, kind: str, options: dict[str, Any]) -> str:
        text = f"{kind}\n{json.dumps(options, sort_keys=True)}\n{self.canonical}"
        return hashlib.sha256(text.encode()).hexdigest()


def _is_json(content_type: str | None) -> bool:
    media_type = (content_type or "").split(";", 1)[0].strip().lower()
    return media_type == "application/json" or (media_type.startswith("application/") and media_type.endswith("+json"))


async def _read_limited(request: Request, limit: int, timeout_s: float) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"the body has {declared} bytes; the limit is {limit} (KEEPOUT_MAX_BODY_BYTES)")
    body = bytearray()
    try:
        async with asyncio.timeout(timeout_s):  # a client trickling its body must not hold a connection forever
            async for chunk in request.stream():
                body += chunk
                if len(body) > limit:
                    raise PayloadTooLarge(f"the body exceeds the limit of {limit} bytes (KEEPOUT_MAX_BODY_BYTES)")
    except TimeoutError:
        raise BodyTimeout(f"the body was not received within {timeout_s:g} s (KEEPOUT_BODY_TIMEOUT_S)",
                          headers={"Connection": "close"}) from None
    return bytes(body)


async def raw_body(request: Request, settings: SettingsDep) -> bytes:
    # JSON only: a text/plain POST is a "simple" cross-origin request that any web page can send.
    if not _is_json(request.headers.get("content-type")):
        raise UnsupportedMediaType("send the body with 'Content-Type: application/json'")
    return await _read_limited(request, settings.max_body_bytes, settings.body_timeout_s)


RawBodyDep = Annotated[bytes, Depends(raw_body)]


def _submission(raw: bytes, settings: Settings, model: type[_Model]) -> Submission:
    try:
        # Validated here rather than by FastAPI so that the configured limits reach the model as context.
        # From the bytes: pydantic's parser refuses invalid JSON and deep nesting as a ValidationError.
        validated = model.model_validate_json(raw, context={"limits": settings.limits})
    except ValidationError as error:
        raise invalid_request(error) from error
    # Without nulls: a learn request's sources may be left out but not sent as null.
    return Submission(canonical=validated.model_dump_json(exclude_none=True), cost=estimate(validated))


def scenario_body(raw: RawBodyDep, settings: SettingsDep) -> Submission:
    return _submission(raw, settings, Scenario)


def learn_body(raw: RawBodyDep, settings: SettingsDep) -> Submission:
    return _submission(raw, settings, LearnRequest)


ScenarioBody = Annotated[Submission, Depends(scenario_body)]
LearnBody = Annotated[Submission, Depends(learn_body)]
