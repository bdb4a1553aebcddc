"""Solve and learn jobs: submit, look up, list, fetch the result or recording, cancel."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import FileResponse

from schemas import Job, JobKind, JobPage, JobStatus, LearnRequest, LearnResult, Scenario, SolveResult
from service.deps import (
    IdempotencyKeyDep,
    JobDep,
    JobIdDep,
    LearnBody,
    MetricsDep,
    OutcomeDep,
    PoolDep,
    RecorderDep,
    RecordingDep,
    ScenarioBody,
    SettingsDep,
    StoreDep,
    Submission,
    found,
    require_api_key,
)
from service.problems import (
    IdempotencyKeyReused,
    JobAlreadyFinished,
    JobCancelled,
    JobFailed,
    JobNotFinished,
    NotFound,
    RecordingUnavailable,
    invalid_parameter,
)
from service.recorder import RecordingFailed, recording_path
from service.store import ACTIVE, IdempotencyMismatch, InvalidCursor

router = APIRouter(prefix="/v1", tags=["jobs"], dependencies=[Depends(require_api_key)])

_ACCEPTED = {202: {"description": "Accepted: the queued job; `Location` points at it."}}


def _body_schema(model: type) -> dict:
    return {"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}}


def _accept(kind: JobKind, submission: Submission, options: dict, key: str | None,
            store: StoreDep, pool: PoolDep, metrics: MetricsDep, response: Response) -> Job:
    try:
        job, created = store.submit(kind, submission.canonical, options, idempotency_key=key,
                                    fingerprint=submission.fingerprint(kind, options))
    except IdempotencyMismatch as mismatch:
        raise IdempotencyKeyReused(
            "this Idempotency-Key was first used with another request body; use a new key for a new request"
        ) from mismatch
    if created:
        metrics.submitted.labels(kind=kind).inc()
        pool.notify()
    else:
        response.headers["Idempotent-Replayed"] = "true"
    response.headers["Location"] = job.links.self
    return job


@router.post("/solve", status_code=202, response_model=Job, operation_id="submit_solve",
             summary="Queue a forward solve of a scenario",
             responses=_ACCEPTED, openapi_extra=_body_schema(Scenario))
def submit_solve(submission: ScenarioBody, store: StoreDep, pool: PoolDep, metrics: MetricsDep, response: Response,
                 idempotency_key: IdempotencyKeyDep = None,
                 soft: Annotated[bool, Query(description="If infeasible, return the least-violating plan.")] = False) -> Job:
    return _accept("solve", submission, {"soft": soft}, idempotency_key, store, pool, metrics, response)


@router.post("/learn", status_code=202, response_model=Job, operation_id="submit_learn",
             summary="Queue learning hyperplane parameters from observed trajectories",
             responses=_ACCEPTED, openapi_extra=_body_schema(LearnRequest))
def submit_learn(submission: LearnBody, store: StoreDep, pool: PoolDep, metrics: MetricsDep, response: Response,
                 idempotency_key: IdempotencyKeyDep = None) -> Job:
    return _accept("learn", submission, {}, idempotency_key, store, pool, metrics, response)


@router.get("/jobs", response_model=JobPage, operation_id="list_jobs", summary="A page of jobs, newest first")
def list_jobs(store: StoreDep, status: JobStatus | None = None, kind: JobKind | None = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 50,
              cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None) -> JobPage:
    try:
        return store.page(status=status, kind=kind, limit=limit, cursor=cursor)
    except InvalidCursor as error:
        raise invalid_parameter("cursor", cursor, error) from error


@router.get("/jobs/{job_id}", response_model=Job, operation_id="get_job", summary="One job")
def get_job(job: JobDep) -> Job:
    return job


@router.get("/jobs/{job_id}/result", operation_id="get_job_result", summary="The result of a finished job",
            response_model=SolveResult | LearnResult)
def get_job_result(outcome: OutcomeDep) -> Response:
    job = outcome.job
    if job.status == "succeeded":
        return Response(outcome.result, media_type="application/json")
    if job.status == "failed":
        raise JobFailed(outcome.problem)
    if job.status == "cancelled":
        raise JobCancelled(f"job {job.id} was cancelled; it has no result")
    raise JobNotFinished(f"job {job.id} is {job.status}; poll {job.links.self} until it has finished")


@router.get("/jobs/{job_id}/recording.rrd", operation_id="get_job_recording", summary="The job's Rerun recording",
            response_class=FileResponse, responses={
                200: {"description": "The Rerun recording (.rrd), rendered on the first download", "content": {
                    "application/octet-stream": {}}},
                503: {"description": "The recording could not be rendered now"}})
async def get_job_recording(stored: RecordingDep, settings: SettingsDep, recorder: RecorderDep) -> FileResponse:
    job = stored.job
    if job.status in ACTIVE:
        raise JobNotFinished(f"job {job.id} is {job.status}; its recording can be rendered once it finishes")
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
    if cancelled.previous == "running" and cancelled.claim is not None:
        pool.stop_run(cancelled.claim)
    if purge:
        store.delete(job_id)
        recording_path(settings.recordings_dir, job_id).unlink(missing_ok=True)
        return Response(status_code=204)
    if cancelled.previous not in ACTIVE:
        raise JobAlreadyFinished(f"job {job_id} is already {cancelled.previous}; DELETE with ?purge=true removes it")
    return cancelled.job
