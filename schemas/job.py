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
    self: str
    result: str
    recording: str
    artifacts: dict[str, str] | None = Field(None, description=(
        "An experiment job's files, name -> URL (GET /v1/jobs/{id}/artifacts/{name}), once it has finished or was "
        "cancelled with trials done; null otherwise, and for solve and learn jobs."))


class Job(BaseModel):
    id: str
    kind: JobKind
    status: JobStatus
    progress: float = Field(ge=0.0, le=1.0)
    message: str = ""
    cost: int = Field(0, ge=0, description=(
        "Estimated cost in robot-couple-steps (robots x couples x steps, times the expected forward solves "
        "of a learn job, summed over an experiment's trials): big jobs run in their own lane, and the run's timeout grows with it."))
    name: str | None = Field(None, max_length=JOB_NAME_MAX_CHARS, description="The name given at submission (?name=).")
    tags: list[str] = Field(default_factory=list, max_length=MAX_TAGS, description="The tags given at submission (?tag=, repeated).")
    outcome: JobOutcome | None = Field(None, description=(
        "Once finished: 'solved' or 'infeasible' as the solve's result says ('solved' for a learn that produced "
        "values and for an experiment that ran its trials), 'failed' for a failed job; null while queued or running, "
        "and for a cancelled job."))
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    links: JobLinks


class JobPage(BaseModel):
    data: list[Job]
    next_cursor: str | None = None


class Problem(BaseModel):
    """RFC 9457 problem details; ``errors`` lists field paths for validation problems."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[dict[str, Any]] | None = Field(None, description="For validation problems: the first field errors.")
    error_count: int | None = Field(None, description="For validation problems: how many field errors there were in all.")
