"""Experiment jobs: submit one of the paper's studies, and fetch the files it wrote (CSV, PNG, JSON, recordings)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response

from schemas import Job
from service.api.routes.jobs import SUBMIT_RESPONSES, accept_submission
from service.artifacts import artifact_response
from service.deps import LABEL_PARAMETERS, ArtifactDep, ExperimentSubmission, IdempotencyKeyDep, ServicesDep, require_api_key

router = APIRouter(prefix="/v1", tags=["experiments"], dependencies=[Depends(require_api_key)])

# A small velocity sweep: 2 and 3 robots, 3 trials at each of two sigmas (a few seconds).
EXAMPLE_EXPERIMENT = {"kind": "velocity", "setup": "reference", "robot_counts": [2, 3], "velocity_sigmas_m_s": [0.0, 0.5],
                      "trials_per_level": 3, "seed": 0}
_KINDS = {"noise": "NoiseExperiment", "velocity": "VelocityExperiment", "generalize": "GeneralizeExperiment",
          "3d": "ThreeDExperiment"}
# The request body: one of the four studies, told apart by `kind` (schemas.experiment.ExperimentRequest).
EXPERIMENT_BODY_SCHEMA = {
    "oneOf": [{"$ref": f"#/components/schemas/{name}"} for name in _KINDS.values()],
    "discriminator": {"propertyName": "kind", "mapping": {kind: f"#/components/schemas/{name}" for kind, name in _KINDS.items()}},
}
EXPERIMENT_MODELS = tuple(_KINDS.values())

_ARTIFACT_MEDIA_TYPES = ("text/csv", "image/png", "application/json", "application/vnd.rerun.rrd")
_ARTIFACT_RESPONSES: dict[int | str, dict] = {200: {
    "description": "The file, with its media type: CSV tables (text/csv), PNG figures (image/png), summary.json "
                   "(application/json), a plan's Rerun recording (plan.rrd, application/vnd.rerun.rrd).",
    "headers": {"Content-Disposition": {"description": 'attachment; filename="<job id>-<name>"', "schema": {"type": "string"}}},
    "content": {media_type: {"schema": {"type": "string", "format": "binary"}} for media_type in _ARTIFACT_MEDIA_TYPES}}}


_EXPERIMENT_BODY = {"parameters": LABEL_PARAMETERS, "requestBody": {
    "required": True, "description": "One of the paper's studies, by `kind`: noise, velocity, generalize or 3d; the example "
                                     "is a small velocity sweep on the reference set-up.",
    "content": {"application/json": {"schema": EXPERIMENT_BODY_SCHEMA, "example": EXAMPLE_EXPERIMENT}}}}


@router.post("/experiments", status_code=202, response_model=Job, operation_id="submit_experiment",
             summary="Queue one of the paper's experiments (its trials run in the job; progress rises trial by trial)",
             responses=SUBMIT_RESPONSES, openapi_extra=_EXPERIMENT_BODY,
             description="The job's `progress` rises trial by trial; `/result` gives the ExperimentResult (summary, "
                         "artifact list) and `links.artifacts` lists the files once it has finished. A cancelled "
                         "experiment stops after its current trial and keeps the trials done: its result and "
                         "artifacts are served as for a finished one, with `cancelled: true`.")
async def submit_experiment(submission: ExperimentSubmission, services: ServicesDep,
                            idempotency_key: IdempotencyKeyDep = None) -> Response:
    return await accept_submission("experiment", submission, {}, idempotency_key, services)


@router.get("/jobs/{job_id}/artifacts/{name}", operation_id="get_job_artifact", summary="One file of an experiment job",
            response_class=Response, responses=_ARTIFACT_RESPONSES,
            description="409 while the job is queued or running; 404 for a job without that artifact (the 404 names "
                        "it and lists the job's own).")
def get_job_artifact(stored: ArtifactDep) -> Response:
    return artifact_response(stored)
