"""Jobs as the HTTP API shows them, and RFC 9457 problem documents."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

JobKind = Literal["solve", "learn"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class JobLinks(BaseModel):
    self: str
    result: str
    recording: str


class Job(BaseModel):
    id: str
    kind: JobKind
    status: JobStatus
    progress: float = Field(ge=0.0, le=1.0)
    message: str = ""
    cost: int = Field(0, ge=0, description=(
        "Estimated cost in robot-couple-steps (robots x couples x steps, times the expected forward solves "
        "of a learn job): big jobs run in their own lane, and the run's timeout grows with it."))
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
