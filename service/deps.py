"""Typed dependencies of the routes: settings, store, pool, the API key check, job lookup, request bodies.

Dependencies that do not block are ``async``: FastAPI runs every sync dependency in its thread pool,
and a hop per lookup costs more than the lookup itself.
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
from service.store import JobStore
from service.workers import WorkerPool

_Model = TypeVar("_Model", bound=BaseModel)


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


def get_job(job_id: Annotated[str, Path(description="The job id returned by POST /v1/solve or /v1/learn.")], store: StoreDep) -> Job:
    job = store.get(job_id)
    if job is None:
        raise NotFound(f"no job with id {job_id!r}")
    return job


JobDep = Annotated[Job, Depends(get_job)]
IdempotencyKeyDep = Annotated[
    str | None,
    Header(alias="Idempotency-Key", min_length=1, max_length=255,
           description="Retrying with the same key and body returns the same job; another body gets 422."),
]


@dataclass(frozen=True)
class Submission:
    """A validated request body with what idempotency compares: the fingerprint of its canonical JSON."""

    model: Any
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


async def _submission(request: Request, settings: Settings, model: type[_Model]) -> Submission:
    raw = await _read_limited(request, settings.max_body_bytes)
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise invalid_request(ValidationError.from_exception_data(model.__name__, [
            {"type": "json_invalid", "loc": (), "input": "", "ctx": {"error": str(error)}},
        ])) from error
    try:
        # Validated here rather than by FastAPI so that the configured limits reach the model as context.
        validated = model.model_validate(data, context={"limits": settings.limits})
    except ValidationError as error:
        raise invalid_request(error) from error
    return Submission(model=validated, canonical=json.dumps(data, sort_keys=True, separators=(",", ":")))


async def scenario_body(request: Request, settings: SettingsDep) -> Submission:
    return await _submission(request, settings, Scenario)


async def learn_body(request: Request, settings: SettingsDep) -> Submission:
    return await _submission(request, settings, LearnRequest)


ScenarioBody = Annotated[Submission, Depends(scenario_body)]
LearnBody = Annotated[Submission, Depends(learn_body)]
