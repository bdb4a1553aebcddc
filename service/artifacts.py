"""An experiment job's artifact as an HTTP answer: the file with its media type, or why there is none."""

from __future__ import annotations

from fastapi import Response

from service.problems import JobNotFinished, NotFound
from service.store import ACTIVE, StoredArtifact


def artifact_response(stored: StoredArtifact) -> Response:
    """The artifact as a download, or the problem that says why there is none."""
    job, artifact = stored.job, stored.artifact
    if job.status in ACTIVE:
        raise JobNotFinished(f"job {job.id} is {job.status}; its artifacts are listed in links.artifacts once it has finished")
    if artifact is None:
        raise NotFound(_missing(stored))
    return Response(artifact.content, media_type=artifact.media_type,
                    headers={"Content-Disposition": f'attachment; filename="{job.id}-{artifact.name}"'})


def _missing(stored: StoredArtifact) -> str:
    job = stored.job
    if job.kind != "experiment":
        return f"job {job.id} is a {job.kind} job; only experiment jobs have artifacts"
    names = sorted(job.links.artifacts or {})
    if not names:
        return f"job {job.id} ({job.status}) has no artifacts"
    return f"job {job.id} has no artifact {stored.name!r}; it has: {', '.join(names)}"
