"""Plans in the formats mission-planning tools load: CCSDS OEM (RIC or EME2000), CZML and CSV.

``export(plan, format)`` is the one entry point, for the HTTP route and the CLI alike. An OEM holds one
object, so a plan's OEM is a zip of one file per robot (plus the chief's, when inertial), or one
robot's file when ``robot`` names it. The frames and their conversion are in docs/frames.md.
"""

from __future__ import annotations

import io
import re
import zipfile
from dataclasses import dataclass
from typing import Literal, get_args

from service.exports.csv import csv_table
from service.exports.czml import czml_document
from service.exports.oem import chief_oem, robot_oem
from service.exports.plan import ExportUnavailable, Plan, plan_from_files, plan_of_job

ExportFormat = Literal["oem", "oem-inertial", "czml", "csv"]
EXPORT_FORMATS: tuple[str, ...] = get_args(ExportFormat)
OEM_MEDIA_TYPE = "text/plain; charset=utf-8"  # KVN is plain text; IANA registers no OEM media type
MEDIA_TYPES = {"zip": "application/zip", "oem": OEM_MEDIA_TYPE, "czml": "application/json", "csv": "text/csv; charset=utf-8"}

__all__ = ["EXPORT_FORMATS", "ExportFile", "ExportFormat", "ExportUnavailable", "Plan", "export", "plan_from_files", "plan_of_job"]


@dataclass(frozen=True)
class ExportFile:
    content: bytes
    media_type: str
    filename: str


def _file_name(*parts: str) -> str:
    """A file name from ids: any character but letters, digits, '.', '_' and '-' becomes '_' (no '/', no quotes)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", "-".join(parts))


def export(plan: Plan, format: ExportFormat, robot: str | None = None) -> ExportFile:
    """The plan written in ``format``; ``robot`` picks one robot's OEM instead of the zip of all."""
    name = plan.label
    if robot is not None and format not in ("oem", "oem-inertial"):
        raise ExportUnavailable(f"robot picks one robot's OEM; {format} holds every robot in one file", field="robot")
    if format == "csv":
        return ExportFile(csv_table(plan).encode(), MEDIA_TYPES["csv"], _file_name(name) + ".csv")
    if format == "czml":
        return ExportFile(czml_document(plan).encode(), MEDIA_TYPES["czml"], _file_name(name) + ".czml")
    inertial = format == "oem-inertial"
    frame = "eme2000" if inertial else "ric"
    plan.require_epoch("an OEM")
    plan.require_kvn_names()
    if inertial:
        plan.chief_orbit("an inertial OEM")  # refused before any file is written
    if robot is not None:
        if robot not in {r.id for r in plan.scenario.robots}:
            raise ExportUnavailable(f"no robot has id {robot[:64]!r}; known ids: {sorted(r.id for r in plan.scenario.robots)}",
                                    field="robot")
        return ExportFile(robot_oem(plan, robot, inertial=inertial).encode(), MEDIA_TYPES["oem"],
                          _file_name(name, robot, frame) + ".oem")
    files = {_file_name(name, r.id, frame) + ".oem": robot_oem(plan, r.id, inertial=inertial) for r in plan.scenario.robots}
    if inertial:
        files[_file_name(name, plan.chief_name, frame) + ".oem"] = chief_oem(plan)
    buffer = io.BytesIO()
    # Level 1: KVN text still shrinks about fourfold, at a fraction of the default level's time.
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for filename, text in files.items():
            archive.writestr(filename, text)
    return ExportFile(buffer.getvalue(), MEDIA_TYPES["zip"], _file_name(name, frame, "oem") + ".zip")
