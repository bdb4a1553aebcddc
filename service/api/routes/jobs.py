"""Solve and learn jobs: submit, look up, list, fetch the result or recording, cancel."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import FileResponse
from pydantic import ValidationError

from schemas import Job, JobKind, JobPage, JobStatus, LearnRequest, LearnResult, Problem, Scenario, SolveResult
from service.deps import (
    IdempotencyKeyDep,
    JobDep,
    LearnBody,
    MetricsDep,
    PoolDep,
    ScenarioBody,
    SettingsDep,
    StoreDep,
    Submission,
    require_api_key,
)
from service.problems import (
    IdempotencyKeyReused,
    JobAlreadyFinished,
    JobCancelled,
    JobNotFinished,
    NotFound,
    documented,
    invalid_request,
    problem_response,
)
from service.store import IdempotencyMismatch, decode_cursor

router = APIRouter(prefix="/v1", tags=["jobs"], dependencies=[Depends(require_api_key)])

_ACCEPTED = {202: {"description": "Accepted: the queued job; `Location` points at it."}}


def _body_schema(model: type) -> dict:
    return {"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}}


def _accept(kind: JobKind, submission: Submission, options: dict, key: str | None,
            store: StoreDep, pool: PoolDep, metrics: MetricsDep, response: Response) -> Job:
    try:
        job, created = store.submit(kind, submission.model.model_dump_json(), options, idempotency_key=key,
                                    fingerprint=submission.fingerprint(kind, options))
    except IdempotencyMismatch as mismatch:
        raise IdempotencyKeyReused(
            f"Idempotency-Key {mismatch.key!r} was first used for job {mismatch.job_id} with another request body"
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
             responses={**_ACCEPTED, **documented(401, 413, 422)}, openapi_extra=_body_schema(Scenario))
def submit_solve(submission: ScenarioBody, store: StoreDep, pool: PoolDep, metrics: MetricsDep, response: Response,
                 idempotency_key: IdempotencyKeyDep = None,
                 soft: Annotated[bool, Query(description="If infeasible, return the least-violating plan.")] = False) -> Job:
    return _accept("solve", submission, {"soft": soft}, idempotency_key, store, pool, metrics, response)


@router.post("/learn", status_code=202, response_model=Job, operation_id="submit_learn",
             summary="Queue learning hyperplane parameters from observed trajectories",
             responses={**_ACCEPTED, **documented(401, 413, 422)}, openapi_extra=_body_schema(LearnRequest))
def submit_learn(submission: LearnBody, store: StoreDep, pool: PoolDep, metrics: MetricsDep, response: Response,
                 idempotency_key: IdempotencyKeyDep = None) -> Job:
    return _accept("learn", submission, {}, idempotency_key, store, pool, metrics, response)


@router.get("/jobs", response_model=JobPage, operation_id="list_jobs", summary="A page of jobs, newest first",
            responses=documented(401, 422))
def list_jobs(store: StoreDep, status: JobStatus | None = None, kind: JobKind | None = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 50,
              cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None) -> JobPage:
    if cursor is not None:
        try:
            decode_cursor(cursor)
        except ValueError as error:
            raise invalid_request(ValidationError.from_exception_data("cursor", [
                {"type": "value_error", "loc": ("cursor",), "input": cursor, "ctx": {"error": str(error)}}]), where="query") from error
    return store.page(status=status, kind=kind, limit=limit, cursor=cursor)


@router.get("/jobs/{job_id}", response_model=Job, operation_id="get_job", summary="One job",
            responses=documented(401, 404))
def get_job(job: JobDep) -> Job:
    return job


@router.get("/jobs/{job_id}/result", operation_id="get_job_result", summary="The result of a finished job",
            response_model=SolveResult | LearnResult, responses=documented(401, 404, 409))
def get_job_result(job: JobDep, store: StoreDep) -> Response:
    outcome = store.outcome(job.id)
    if outcome is None:
        raise NotFound(f"no job with id {job.id!r}")
    if outcome.status == "succeeded":
        return Response(outcome.result, media_type="application/json")
    if outcome.status == "failed":
        problem = Problem.model_validate(json.loads(outcome.problem))
        # A job's fault is an answer about that job, not a failure of this request: it is served as a
        # 409 (the job has no result), keeping the cause's type, title and detail. Never a 5xx.
        if problem.status >= 500:
            problem.status = 409
        return problem_response(problem)
    if outcome.status == "cancelled":
        raise JobCancelled(f"job {job.id} was cancelled; it has no result")
    raise JobNotFinished(f"job {job.id} is {outcome.status}; poll {job.links.self} until it has finished")


@router.get("/jobs/{job_id}/recording.rrd", operation_id="get_job_recording", summary="The job's Rerun recording",
            response_class=FileResponse, responses={
                200: {"description": "The Rerun recording (.rrd)", "content": {"application/octet-stream": {}}},
                **documented(401, 404, 409)})
def get_job_recording(job: JobDep, store: StoreDep, settings: SettingsDep) -> FileResponse:
    found = store.recording_of(job.id)
    if found is None:
        raise NotFound(f"no job with id {job.id!r}")
    status, name = found
    if status in ("queued", "running"):
        raise JobNotFinished(f"job {job.id} is {status}; its recording is written when it finishes")
    path = settings.recordings_dir / name if name else None
    if path is None or not path.is_file():
        raise NotFound(f"job {job.id} ({status}) has no recording")
    return FileResponse(path, media_type="application/octet-stream", filename=f"{job.id}.rrd")


@router.delete("/jobs/{job_id}", response_model=Job, operation_id="cancel_job",
               summary="Cancel a job (a running one stops within 1 s); with purge=true also delete it",
               responses={204: {"description": "Purged: the job, its result and recording are deleted."},
                          **documented(401, 404, 409)})
def cancel_job(job: JobDep, store: StoreDep, pool: PoolDep, settings: SettingsDep,
               purge: Annotated[bool, Query(description="Delete the job, its result and recording.")] = False) -> Job | Response:
    cancelled = store.cancel(job.id)
    if cancelled is None:
        raise NotFound(f"no job with id {job.id!r}")
    if cancelled.previous == "running" and cancelled.claim is not None:
        pool.stop_run(cancelled.claim)
    if purge:
        recording = store.delete(job.id)
        if recording:
            (settings.recordings_dir / recording).unlink(missing_ok=True)
        return Response(status_code=204)
    if cancelled.previous not in ("queued", "running"):
        raise JobAlreadyFinished(f"job {job.id} is already {cancelled.previous}; DELETE with ?purge=true removes it")
    return cancelled.job
