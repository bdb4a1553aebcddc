"""Solve and learn jobs: submit, look up, list, fetch the result or recording, cancel (experiments: routes/experiments.py)."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import FileResponse

from schemas import Job, JobKind, JobPage, JobStatus, LearnRequest, LearnResult, Scenario, SolveResult
from schemas.experiment import ExperimentResult
from schemas.job import JOB_NAME_MAX_CHARS, TAG_PATTERN, JobOutcome
from service.artifacts import artifact_response
from service.deps import (
    LABEL_PARAMETERS,
    IdempotencyKeyDep,
    JobDep,
    JobIdDep,
    LearnSubmission,
    OutcomeDep,
    PoolDep,
    RecorderDep,
    RecordingDep,
    ServicesDep,
    SettingsDep,
    SolveSubmission,
    StoreDep,
    Submission,
    found,
    require_api_key,
)
from service.examples import PAPER_LEARN_REQUEST, PAPER_SCENARIO
from service.logs import job_event
from service.problems import (
    RETRY_AFTER_S,
    IdempotencyKeyReused,
    JobAlreadyFinished,
    JobCancelled,
    JobFailed,
    JobNotFinished,
    NotFound,
    RecordingUnavailable,
    TooManyJobs,
    documented,
    invalid_parameter,
)
from service.recorder import RecordingFailed, recording_path
from service.store import ACTIVE, CURSOR_PATTERN, IdempotencyMismatch, InvalidCursor, TooManyActiveJobs

router = APIRouter(prefix="/v1", tags=["jobs"], dependencies=[Depends(require_api_key)])

_RETRY_AFTER = {"Retry-After": {"description": "Seconds to wait before retrying.", "schema": {"type": "integer"}}}
# From a submission's 202, where the job can be followed: what clients (and a fuzzer) do next.
_JOB_ID = {"job_id": "$response.body#/id"}
_JOB_LINKS = {
    "GetJob": {"operationId": "get_job", "parameters": _JOB_ID, "description": "Poll the job."},
    "GetJobResult": {"operationId": "get_job_result", "parameters": _JOB_ID, "description": "Its result, once finished."},
    "PurgeJob": {"operationId": "cancel_job", "parameters": {**_JOB_ID, "purge": True},
                 "description": "Cancel the job and delete it with its result."},
}
SUBMIT_RESPONSES = {
    202: {"description": "Accepted: the queued job; `Location` points at it.", "links": _JOB_LINKS},
    **documented(408, 415),
    429: {**documented(429)[429], "headers": _RETRY_AFTER},
    503: {**documented(503)[503], "description": "The job store cannot be written now (e.g. its disk is full); "
          "nothing was stored: retry after `Retry-After` seconds", "headers": _RETRY_AFTER},
}


def _body_schema(model: type, description: str, example: dict) -> dict:
    return {"parameters": LABEL_PARAMETERS,
            "requestBody": {"required": True, "description": description, "content": {"application/json": {
                "schema": {"$ref": f"#/components/schemas/{model.__name__}"}, "example": example}}}}


async def accept_submission(kind: JobKind, submission: Submission, options: dict, key: str | None, services: ServicesDep) -> Response:
    store, metrics = services.store, services.metrics
    try:
        # The group commit's future, awaited: the event loop serves others while the batch commits.
        job, created = await asyncio.wrap_future(store.submit_future(
            kind, submission.canonical, options, idempotency_key=key, fingerprint=submission.fingerprint(kind, options),
            cost=submission.cost, client=submission.client, max_active=services.settings.max_active_jobs_per_client,
            labels=submission.labels))
    except IdempotencyMismatch as mismatch:
        raise IdempotencyKeyReused(
            "this Idempotency-Key was first used with another request body; use a new key for a new request"
        ) from mismatch
    except TooManyActiveJobs as refusal:
        metrics.rejected.labels(cause="too-many-jobs").inc()
        raise TooManyJobs(
            f"this client already has {refusal.active} queued or running job(s), the limit "
            f"(KEEPOUT_MAX_ACTIVE_JOBS_PER_CLIENT = {refusal.limit}); retry once some have finished",
            headers={"Retry-After": str(RETRY_AFTER_S)}) from refusal
    headers = {"Location": job.links.self}
    if created:
        metrics.submitted.labels(kind=kind).inc()
        services.pool.notify()
        job_event("queued", job.id, kind=kind, cost=submission.cost, client=submission.client)
    else:
        headers["Idempotent-Replayed"] = "true"
    # The store built this Job: serialised as it is, not validated again against the response model.
    return Response(job.model_dump_json(), status_code=202, headers=headers, media_type="application/json")


@router.post("/solve", status_code=202, response_model=Job, operation_id="submit_solve",
             summary="Queue a forward solve of a scenario", responses=SUBMIT_RESPONSES,
             openapi_extra=_body_schema(Scenario, "The scenario; the example is the paper's two-robot crossing.",
                                        PAPER_SCENARIO))
async def submit_solve(submission: SolveSubmission, services: ServicesDep, idempotency_key: IdempotencyKeyDep = None,
                       soft: Annotated[bool, Query(description="If infeasible, return the least-violating plan.")] = False) -> Response:
    return await accept_submission("solve", submission, {"soft": soft}, idempotency_key, services)


@router.post("/learn", status_code=202, response_model=Job, operation_id="submit_learn",
             summary="Queue learning hyperplane parameters from observed trajectories", responses=SUBMIT_RESPONSES,
             openapi_extra=_body_schema(LearnRequest, "Observed trajectories and what to learn; the example learns "
                                        "the paper's (omega, rho) from its observed crossing.", PAPER_LEARN_REQUEST))
async def submit_learn(submission: LearnSubmission, services: ServicesDep,
                       idempotency_key: IdempotencyKeyDep = None) -> Response:
    return await accept_submission("learn", submission, {}, idempotency_key, services)


@router.get("/jobs", response_model=JobPage, operation_id="list_jobs", summary="A page of jobs, newest first")
def list_jobs(store: StoreDep, status: JobStatus | None = None, kind: JobKind | None = None,
              name: Annotated[str | None, Query(min_length=1, max_length=JOB_NAME_MAX_CHARS,
                                                description="Jobs submitted with this name")] = None,
              tag: Annotated[str | None, Query(pattern=TAG_PATTERN, description="Jobs submitted with this tag")] = None,
              outcome: Annotated[JobOutcome | None, Query(description="Finished jobs whose result was this")] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 50,
              cursor: Annotated[str | None, Query(description="next_cursor of the previous page",
                                                  pattern=CURSOR_PATTERN)] = None) -> JobPage:
    try:
        return store.page(status=status, kind=kind, name=name, tag=tag, outcome=outcome, limit=limit, cursor=cursor)
    except InvalidCursor as error:
        raise invalid_parameter("cursor", cursor, error) from error


@router.get("/jobs/{job_id}", response_model=Job, operation_id="get_job", summary="One job")
def get_job(job: JobDep) -> Job:
    return job


@router.get("/jobs/{job_id}/result", operation_id="get_job_result", summary="The result of a finished job",
            response_model=SolveResult | LearnResult | ExperimentResult)
def get_job_result(outcome: OutcomeDep) -> Response:
    job = outcome.job
    # A cancelled experiment keeps the trials it did: its partial result is served (cancelled: true).
    if job.status == "succeeded" or (job.status == "cancelled" and outcome.result is not None):
        return Response(outcome.result, media_type="application/json")
    if job.status == "failed" and outcome.problem is not None:
        raise JobFailed(outcome.problem)
    if job.status == "cancelled":
        raise JobCancelled(f"job {job.id} was cancelled; it has no result")
    raise JobNotFinished(f"job {job.id} is {job.status}; poll {job.links.self} until it has finished")


@router.get("/jobs/{job_id}/recording.rrd", operation_id="get_job_recording", summary="The job's Rerun recording",
            response_class=FileResponse, responses={
                200: {"description": "The Rerun recording (.rrd), rendered on the first download; an experiment's "
                      "(generalize, 3d) is its plan.rrd artifact", "content": {
                    "application/octet-stream": {}, "application/vnd.rerun.rrd": {}}},
                503: {"description": "The recording could not be rendered now"}})
async def get_job_recording(stored: RecordingDep, settings: SettingsDep, recorder: RecorderDep, store: StoreDep) -> Response:
    job = stored.job
    if job.status in ACTIVE:
        raise JobNotFinished(f"job {job.id} is {job.status}; its recording can be rendered once it finishes")
    if job.kind == "experiment":  # rendered with the run (generalize, 3d), kept among its artifacts
        return artifact_response(found(store.artifact(job.id, "plan.rrd"), job.id))
    if not settings.recordings:
        raise NotFound("recordings are turned off on this server (KEEPOUT_RECORDINGS=false)")
    if job.status != "succeeded" or stored.result is None:
        raise NotFound(f"job {job.id} ({job.status}) has no recording")
    try:
        path = await recorder.ensure(job.id, job.kind, stored.request, stored.result)
    except RecordingFailed as error:
        raise RecordingUnavailable(f"the recording of job {job.id} could not be rendered ({error}); try again later",
                                   headers={"Retry-After": "10"}) from error
    return FileResponse(path, media_type="application/octet-stream", filename=f"{job.id}.rrd")


@router.delete("/jobs/{job_id}", response_model=Job, operation_id="cancel_job",
               summary="Cancel a job (a running one stops within 1 s); with purge=true also delete it",
               responses={204: {"description": "Purged: the job, its result and recording are deleted."}})
def cancel_job(job_id: JobIdDep, store: StoreDep, pool: PoolDep, settings: SettingsDep,
               purge: Annotated[bool, Query(description="Delete the job, its result and recording.")] = False) -> Job | Response:
    cancelled = found(store.cancel(job_id), job_id)  # the lookup is the cancel's own transaction
    if cancelled.previous in ACTIVE:
        job_event("cancelled", job_id, kind=cancelled.job.kind, was=cancelled.previous)
    if cancelled.previous == "running" and cancelled.claim is not None:
        pool.stop_run(cancelled.claim)
    if purge:
        store.delete(job_id)
        recording_path(settings.recordings_dir, job_id).unlink(missing_ok=True)
        return Response(status_code=204)
    if cancelled.previous not in ACTIVE:
        raise JobAlreadyFinished(f"job {job_id} is already {cancelled.previous}; DELETE with ?purge=true removes it")
    return cancelled.job
