"""Jobs as the HTTP API shows them, and RFC 9457 problem documents."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

JobKind = Literal["solve", "learn", "experiment"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
# What a finished job's result says: a solve's own status; a learn that produced values, or an
# experiment that ran its trials, is "solved".
JobOutcome = Literal["solved", "infeasible", "failed"]
# A job's name and tags are free text a person chooses, bounded so that listings stay small.
JOB_NAME_MAX_CHARS = 200
TAG_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:/-]{0,63}$"
MAX_TAGS = 16


class JobLinks(BaseModel):
    self: str = Field(description="This job (GET): poll it until its status is succeeded, failed or cancelled.")
    result: str = Field(description="Its result once finished (GET): a SolveResult, LearnResult or ExperimentResult.")
    recording: str = Field(description="Its Rerun recording (.rrd), rendered on the first download (GET); an experiment's is its plan (generalize, 3d).")
    artifacts: dict[str, str] | None = Field(None, description=(
        "An experiment job's files, name -> URL (GET /v1/jobs/{id}/artifacts/{name}), once it has finished or was "
        "cancelled with trials done; null otherwise, and for solve and learn jobs."))


class Job(BaseModel):
    id: str = Field(description="The job's id, as in its URLs.")
    kind: JobKind = Field(description="solve (a scenario), learn (a learn request) or experiment (one of the paper's studies).")
    status: JobStatus = Field(description=(
        "queued, running, then succeeded (the result is an answer: solved, infeasible or learned), failed (no answer; "
        "the result is a problem document) or cancelled."))
    progress: float = Field(ge=0.0, le=1.0, description="Fraction done, 0 to 1 (a learn's iterations, an experiment's trials).")
    message: str = Field("", description="One line on where the job is or how it ended.")
    cost: int = Field(0, ge=0, description=(
        "Estimated cost in robot-couple-steps (robots x couples x steps, times the expected forward solves "
        "of a learn job, summed over an experiment's trials): big jobs run in their own lane, and the run's timeout grows with it."))
    name: str | None = Field(None, max_length=JOB_NAME_MAX_CHARS, description="The name given at submission (?name=).")
    tags: list[str] = Field(default_factory=list, max_length=MAX_TAGS, description="The tags given at submission (?tag=, repeated).")
    outcome: JobOutcome | None = Field(None, description=(
        "Once finished: 'solved' or 'infeasible' as the solve's result says ('solved' for a learn that produced "
        "values and for an experiment that ran its trials), 'failed' for a failed job; null while queued or running, "
        "and for a cancelled job."))
    created_at: datetime = Field(description="When it was accepted (UTC).")
    started_at: datetime | None = Field(None, description="When a worker started it (UTC); null while queued.")
    finished_at: datetime | None = Field(None, description="When it ended (UTC); null while queued or running.")
    links: JobLinks


class JobPage(BaseModel):
    data: list[Job] = Field(description="Jobs, newest first.")
    next_cursor: str | None = Field(None, description="Pass as ?cursor= for the next page; null on the last page.")


class Problem(BaseModel):
    """RFC 9457 problem details; ``errors`` lists field paths for validation problems."""

    type: str = Field("about:blank", description="A URI naming the kind of problem.")
    title: str = Field(description="A short summary of the kind of problem.")
    status: int = Field(description="The HTTP status code.")
    detail: str | None = Field(None, description="What went wrong in this case, in words (which robot, field or constraint).")
    instance: str | None = Field(None, description="The request path the problem occurred at.")
    errors: list[dict[str, Any]] | None = Field(None, description="For validation problems: the first field errors.")
    error_count: int | None = Field(None, description="For validation problems: how many field errors there were in all.")
