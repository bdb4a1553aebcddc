"""Typed dependencies of the routes: settings, store, pool, the API key check, job lookup, request bodies.

Dependencies that do not block are ``async``: FastAPI runs every sync dependency in its thread pool,
and a hop per lookup costs more than the lookup itself. Resolving a dependency has a cost of its own
(~20-40 us each), which the submissions, the hot path, feel: a submission is one dependency
(``SolveSubmission``/``LearnSubmission``: media type, body, validation, cost, client) plus ``Services``.
Validating a body is CPU work: a small one (the usual scenario) on the event loop, where it costs less
than the hop to a thread; a large one in the thread pool, so that it cannot stall the probes.
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import json
import re
import secrets
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Header, Path, Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, TypeAdapter, ValidationError
from starlette.concurrency import run_in_threadpool

from schemas import Job, LearnRequest, Scenario
from schemas.experiment import ExperimentRequest
from schemas.job import JOB_NAME_MAX_CHARS, MAX_TAGS, TAG_PATTERN
from service.cost import estimate
from service.metrics import Metrics
from service.problems import (
    BodyTimeout,
    NotFound,
    PayloadTooLarge,
    Unauthorized,
    UnsupportedMediaType,
    invalid_parameter,
    invalid_request,
)
from service.recorder import Recorder
from service.settings import Settings
from service.store import JobStore, Labels, StoredArtifact, StoredOutcome, StoredRecording
from service.workers import JobRunner

_Model = TypeVar("_Model", bound=BaseModel)
_Found = TypeVar("_Found")


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> JobStore:
    return request.app.state.store


async def get_pool(request: Request) -> JobRunner:
    return request.app.state.pool


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def get_recorder(request: Request) -> Recorder:
    return request.app.state.recorder


@dataclass(frozen=True)
class Services:
    """Everything of the app a route may use, in one dependency."""

    settings: Settings
    store: JobStore
    pool: JobRunner
    metrics: Metrics


async def get_services(request: Request) -> Services:
    state = request.app.state
    services = getattr(state, "services", None)
    if services is None:
        services = state.services = Services(state.settings, state.store, state.pool, state.metrics)
    return services


ServicesDep = Annotated[Services, Depends(get_services)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
PoolDep = Annotated[JobRunner, Depends(get_pool)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
RecorderDep = Annotated[Recorder, Depends(get_recorder)]


async def require_api_key(request: Request) -> None:
    """With ``KEEPOUT_API_KEY`` set, accept ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``.

    The headers are read from the request, not declared: the OpenAPI document states them as
    securitySchemes, and each declared parameter costs every request its resolution.
    """
    settings: Settings = request.app.state.settings
    if settings.api_key is None:
        return
    expected = settings.api_key.get_secret_value().encode()
    authorization = request.headers.get("authorization")
    x_api_key = request.headers.get("x-api-key")
    offered = [x_api_key] if x_api_key is not None else []
    if authorization and authorization.lower().startswith("bearer "):
        offered.append(authorization[7:].strip())
    # Either header carrying the right key is enough: a stale X-API-Key must not override a good token.
    if not any(secrets.compare_digest(key.encode(), expected) for key in offered):
        raise Unauthorized("send the API key as 'Authorization: Bearer <key>' or 'X-API-Key: <key>'",
                           headers={"WWW-Authenticate": 'Bearer realm="keepout"'})


def client_identity(request: Request, settings: Settings) -> str:
    """Who a job counts against for max_active_jobs_per_client: the API key (by digest), else the address.

    With one configured key every holder of it is one client, so the limit bounds the whole service.
    """
    if settings.api_key is not None:
        return _key_identity(settings.api_key.get_secret_value())
    return f"addr:{request.client.host if request.client else 'unknown'}"


@functools.lru_cache(maxsize=8)
def _key_identity(key: str) -> str:
    return "key:" + hashlib.sha256(key.encode()).hexdigest()[:16]


JobIdDep = Annotated[str, Path(description="The job id returned by POST /v1/solve, /v1/learn or /v1/experiments.")]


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


ArtifactNameDep = Annotated[str, Path(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$",
                                      description="An artifact's file name, as links.artifacts lists it (e.g. trials.csv).")]


def get_artifact(job_id: JobIdDep, name: ArtifactNameDep, store: StoreDep) -> StoredArtifact:
    return found(store.artifact(job_id, name), job_id)


JobDep = Annotated[Job, Depends(get_job)]
OutcomeDep = Annotated[StoredOutcome, Depends(get_outcome)]
RecordingDep = Annotated[StoredRecording, Depends(get_recording)]
ArtifactDep = Annotated[StoredArtifact, Depends(get_artifact)]
IdempotencyKeyDep = Annotated[
    str | None,
    Header(alias="Idempotency-Key", min_length=1, max_length=255,
           description="Retrying with the same key and body returns the same job; another body gets 422."),
]


@dataclass(frozen=True)
class Submission:
    """A validated request body: its canonical JSON (what is stored, and what idempotency compares),
    its cost estimate (service.cost) and the client it counts against."""

    canonical: str
    cost: int
    client: str = "unknown"
    labels: Labels = Labels()

    def fingerprint(self, kind: str, options: dict[str, Any]) -> str:
        # The labels are part of what was asked: a retry naming the job differently is another request.
        labels = {"name": self.labels.name, "tags": list(self.labels.tags)} if self.labels != Labels() else {}
        text = f"{kind}\n{json.dumps({**options, **labels}, sort_keys=True)}\n{self.canonical}"
        return hashlib.sha256(text.encode()).hexdigest()


_TAG = re.compile(TAG_PATTERN)
# The submissions' label parameters, stated for the OpenAPI document (read from the query by ``labels``).
LABEL_PARAMETERS = [
    {"name": "name", "in": "query", "required": False, "description": "A name to find the job by (GET /v1/jobs?name=).",
     "schema": {"type": "string", "minLength": 1, "maxLength": JOB_NAME_MAX_CHARS}},
    {"name": "tag", "in": "query", "required": False, "style": "form", "explode": True,
     "description": f"A tag to find the job by (GET /v1/jobs?tag=); repeat for several, at most {MAX_TAGS}.",
     "schema": {"type": "array", "maxItems": MAX_TAGS, "items": {"type": "string", "pattern": TAG_PATTERN}}},
]


def labels(request: Request) -> Labels:
    """``?name=`` and ``?tag=`` (repeated) of a submission, read from the query rather than declared:
    each declared parameter costs every submission its resolution."""
    query = request.query_params
    name, tags = query.get("name"), query.getlist("tag")
    if name is None and not tags:
        return Labels()
    if name is not None and not 1 <= len(name) <= JOB_NAME_MAX_CHARS:
        raise invalid_parameter("name", name[:64], ValueError(f"a name has 1 to {JOB_NAME_MAX_CHARS} characters, got {len(name)}"))
    if len(tags) > MAX_TAGS:
        raise invalid_parameter("tag", tags[:MAX_TAGS], ValueError(f"at most {MAX_TAGS} tags, got {len(tags)}"))
    for tag in tags:
        if not _TAG.fullmatch(tag):
            raise invalid_parameter("tag", tag[:64], ValueError(
                "a tag is 1 to 64 letters, digits and . _ : / - (starting with a letter or digit)"))
    return Labels(name=name, tags=tuple(tags))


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


async def raw_body(request: Request, settings: Settings) -> bytes:
    # JSON only: a text/plain POST is a "simple" cross-origin request that any web page can send.
    if not _is_json(request.headers.get("content-type")):
        raise UnsupportedMediaType("send the body with 'Content-Type: application/json'")
    return await _read_limited(request, settings.max_body_bytes, settings.body_timeout_s)


# Bodies up to this are validated on the event loop (the paper's scenario is ~700 bytes, ~0.1 ms).
INLINE_VALIDATION_BYTES = 16 * 1024


def _validated(raw: bytes, settings: Settings, model: type[_Model]) -> tuple[str, int]:
    try:
        # Validated here rather than by FastAPI so that the configured limits reach the model as context.
        # From the bytes: pydantic's parser refuses invalid JSON and deep nesting as a ValidationError.
        # Strict: a body is JSON with the documented types (0 is not false, "5" is not 5), as the OpenAPI
        # document states; an integer is still a number.
        validated = model.model_validate_json(raw, strict=True, context={"limits": settings.limits})
    except ValidationError as error:
        raise invalid_request(error) from error
    # Without nulls: a learn request's sources may be left out but not sent as null.
    assert isinstance(validated, (Scenario, LearnRequest))
    return validated.model_dump_json(exclude_none=True), estimate(validated)


async def _submission(request: Request, model: type[_Model]) -> Submission:
    settings: Settings = request.app.state.settings
    raw = await raw_body(request, settings)
    if len(raw) <= INLINE_VALIDATION_BYTES:
        canonical, cost = _validated(raw, settings, model)
    else:
        canonical, cost = await run_in_threadpool(_validated, raw, settings, model)
    return Submission(canonical=canonical, cost=cost, client=client_identity(request, settings), labels=labels(request))


async def solve_submission(request: Request) -> Submission:
    return await _submission(request, Scenario)


async def learn_submission(request: Request) -> Submission:
    return await _submission(request, LearnRequest)


_EXPERIMENT = TypeAdapter(ExperimentRequest)


# pydantic reports a missing or unknown discriminator at the body's root: it is the field `kind` that is wrong.
_KIND_ERRORS = ("union_tag_invalid", "union_tag_not_found")


def _validated_experiment(raw: bytes) -> tuple[str, int]:
    try:
        # Strict: a body is JSON with the documented types (0 is not false), as the OpenAPI document states.
        validated = _EXPERIMENT.validate_json(raw, strict=True)
    except ValidationError as error:
        refused = invalid_request(error)
        raise RequestValidationError([{**item, "loc": ("body", "kind")} if item.get("type") in _KIND_ERRORS else item
                                      for item in refused.errors()]) from error
    # levels_preset is spent once it has set noise_levels_m (the two together are refused).
    return validated.model_dump_json(exclude_none=True, exclude={"levels_preset"}), estimate(validated)


async def experiment_submission(request: Request) -> Submission:
    settings: Settings = request.app.state.settings
    raw = await raw_body(request, settings)
    # In the thread pool: the first experiment's cost estimate imports the set-ups (and numpy).
    canonical, cost = await run_in_threadpool(_validated_experiment, raw)
    return Submission(canonical=canonical, cost=cost, client=client_identity(request, settings), labels=labels(request))


SolveSubmission = Annotated[Submission, Depends(solve_submission)]
LearnSubmission = Annotated[Submission, Depends(learn_submission)]
ExperimentSubmission = Annotated[Submission, Depends(experiment_submission)]
