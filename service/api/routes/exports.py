"""A finished job's plan as files that mission-planning tools load (OEM, CZML, CSV): service.exports writes them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response

from service.deps import RecordingDep, require_api_key
from service.exports import ExportFormat, ExportUnavailable, export, plan_of_job
from service.problems import JobCancelled, JobNotFinished
from service.store import ACTIVE

router = APIRouter(prefix="/v1", tags=["jobs"], dependencies=[Depends(require_api_key)])

_OEM_EXAMPLE = """CCSDS_OEM_VERS = 2.0
COMMENT REF_FRAME RIC: the Hill frame of the chief ISS (x radial, y along-track, z cross-track ...), defined in Keepout docs/frames.md
CREATION_DATE = 2026-03-01T12:00:00
ORIGINATOR = KEEPOUT

META_START
OBJECT_NAME = r1
OBJECT_ID = r1
CENTER_NAME = ISS
REF_FRAME = RIC
TIME_SYSTEM = UTC
START_TIME = 2026-03-01T12:00:00.000000
STOP_TIME = 2026-03-01T12:03:40.000000
META_STOP

COMMENT Planned thrust, N, RIC axes, held from each epoch to the next (zero-order hold): EPOCH FX FY FZ
COMMENT 2026-03-01T12:00:00.000000 -1.000000000e+00 -6.023332715e-01 0.000000000e+00
2026-03-01T12:00:00.000000 0.00000000000000e+00 1.00000000000000e-01 0.00000000000000e+00 0.00000000000000e+00 ...
"""
_CSV_EXAMPLE = ("robot_id,t_s,epoch_utc,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s,fx_n,fy_n,fz_n\n"
                "r1,0.0,2026-03-01T12:00:00.000000Z,0.0,100.0,0.0,0.0,0.0,0.0,-1.0,-0.6023332714740651,0.0\n")
_RESPONSES: dict[int | str, dict] = {200: {
    "description": "The plan as a file (Content-Disposition names it): format=oem or oem-inertial without `robot`, a zip "
                   "of one OEM per robot (oem-inertial adds the chief's); with `robot`, that robot's OEM (KVN text); "
                   "czml, a CZML document; csv, one row per robot per step.",
    "headers": {"Content-Disposition": {"description": "attachment; filename=\"<job id>-....oem|.zip|.czml|.csv\"",
                                        "schema": {"type": "string"}}},
    "content": {
        "application/zip": {"schema": {"type": "string", "format": "binary"}},
        "text/plain": {"schema": {"type": "string"}, "example": _OEM_EXAMPLE},
        "application/json": {"schema": {"type": "array", "items": {"type": "object"}},
                             "example": [{"id": "document", "version": "1.0"}, {"id": "chief", "name": "ISS"}]},
        "text/csv": {"schema": {"type": "string"}, "example": _CSV_EXAMPLE},
    }}}


@router.get("/jobs/{job_id}/export", operation_id="export_job", summary="A finished job's plan as OEM, CZML or CSV",
            response_class=Response, responses=_RESPONSES,
            description="409 while the job is queued or running (or if it was cancelled); 422 if it failed, has no "
                        "trajectory, or its scenario lacks what the format needs: `epoch_utc` for OEM and CZML, the "
                        "chief's orbit (`chief` with `inclination_deg`, `raan_deg`, `arg_latitude_deg`) for "
                        "oem-inertial and CZML. The frames are defined in docs/frames.md.")
def export_job(stored: RecordingDep,
               format: Annotated[ExportFormat, Query(description="oem (RIC), oem-inertial (EME2000), czml or csv.")],
               robot: Annotated[str | None, Query(min_length=1, max_length=64,
                                                  description="OEM only: this robot's file instead of the zip of all.")] = None,
               ) -> Response:
    job = stored.job
    if job.status in ACTIVE:
        raise JobNotFinished(f"job {job.id} is {job.status}; poll {job.links.self} until it has finished")
    if job.status == "cancelled":
        raise JobCancelled(f"job {job.id} was cancelled; it has no plan")
    if job.status == "failed":
        raise ExportUnavailable(f"job {job.id} failed ({job.message[:200]}); it has no plan to export")
    if job.kind == "experiment":
        raise ExportUnavailable(f"job {job.id} is an experiment: its plans are among its artifacts (links.artifacts, e.g. plan.csv)")
    exported = export(plan_of_job(job.kind, stored.request, stored.result, label=job.id), format, robot)
    return Response(exported.content, media_type=exported.media_type,
                    headers={"Content-Disposition": f'attachment; filename="{exported.filename}"'})
