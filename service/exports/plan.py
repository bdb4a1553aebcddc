"""The plan an export writes: a job's scenario and trajectory, with the epochs and chief orbit it may need.

A solve job's plan is its result; a learn job's is the learned equilibrium (``LearnResult.trajectory``)
of its first demonstration's scenario. What an export cannot be written without is refused with the
field it needs named (``ExportUnavailable``, a 422), never filled in with a made-up value.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from functools import cached_property

from astropy.time import Time, TimeDelta
from erfa import ErfaWarning

from core.frames import CircularChiefOrbit
from schemas import LearnRequest, LearnResult, Scenario, SolveResult
from schemas.scenario import ORIENTATION_FIELDS
from service.problems import ServiceError

# The chief's name when the scenario gives none: a label, not a physical quantity.
DEFAULT_CHIEF_NAME = "CHIEF"
# A name written into an OEM metadata line: printable ASCII without leading or trailing spaces.
_KVN_NAME = re.compile(r"[!-~]([ -~]*[!-~])?")
# Past the leap-second table ERFA calls a year "dubious" and assumes no new leap second: so do we. A
# filter set once (catch_warnings is not thread-safe, and exports run in the API's thread pool).
warnings.filterwarnings("ignore", message=r".*dubious year", category=ErfaWarning)


class ExportUnavailable(ServiceError):
    """This plan cannot be written in this format: ``field`` (a path in the job's request) says what is missing."""

    status, slug, title = 422, "export-unavailable", "The plan cannot be exported in this format"

    def __init__(self, detail: str, *, field: str | None = None) -> None:
        errors = [{"field": field, "in": "job", "detail": detail}] if field else None
        super().__init__(detail, errors=errors)
        self.field = field


@dataclass(frozen=True)
class Plan:
    scenario: Scenario
    result: SolveResult
    # Where the scenario sits in the job's request, for field paths ("" for a solve, "scenario." for a learn).
    prefix: str = ""
    label: str = "plan"

    @property
    def times_s(self) -> list[float]:
        return self.result.times_s

    @property
    def chief_name(self) -> str:
        return self.scenario.chief.name if self.scenario.chief else DEFAULT_CHIEF_NAME

    def epochs(self, format_name: str) -> Time:
        """The UTC instant of each t_k: epoch_utc plus t_k elapsed SI seconds (a leap second inside the plan counts)."""
        self.require_epoch(format_name)
        return self._epochs

    def epoch_stamps(self, format_name: str) -> list[str]:
        """The epochs as ISO 8601 UTC strings to the microsecond, without a zone letter (OEM's form)."""
        self.require_epoch(format_name)
        return self._stamps

    @cached_property
    def _epochs(self) -> Time:
        assert self.scenario.epoch_utc is not None
        start = Time(self.scenario.epoch_utc.replace(tzinfo=None), scale="utc", precision=6)
        return start + TimeDelta(self.times_s, format="sec")

    @cached_property
    def _stamps(self) -> list[str]:
        return [str(stamp) for stamp in self._epochs.isot]

    def inside_leap_second(self, format_name: str, *stamps: str) -> ExportUnavailable:
        """The refusal of a file whose library cannot write a second 60 where it needs an ordinary date."""
        return ExportUnavailable(
            f"{format_name} cannot start or end inside a leap second ({', '.join(stamps)}): shift epoch_utc",
            field=self.prefix + "epoch_utc")


    def require_epoch(self, format_name: str) -> None:
        if self.scenario.epoch_utc is None:
            raise ExportUnavailable(
                f"{format_name} dates every state: give the scenario an epoch_utc (the UTC instant of t = 0, "
                "e.g. 2026-03-01T12:00:00Z); no epoch is assumed", field=self.prefix + "epoch_utc")

    def chief_orbit(self, format_name: str) -> CircularChiefOrbit:
        chief = self.scenario.chief
        if chief is None:
            raise ExportUnavailable(
                f"{format_name} is inertial: give the scenario a chief with inclination_deg, raan_deg and "
                "arg_latitude_deg (its circular orbit's orientation in EME2000 at epoch_utc)", field=self.prefix + "chief")
        if not chief.has_orbit:
            raise ExportUnavailable(
                f"{format_name} is inertial: the chief {chief.name!r} needs {', '.join(ORIENTATION_FIELDS)}",
                field=self.prefix + "chief." + ORIENTATION_FIELDS[0])
        assert chief.inclination_deg is not None and chief.raan_deg is not None and chief.arg_latitude_deg is not None
        return CircularChiefOrbit(self.scenario.orbit.altitude_km, chief.inclination_deg, chief.raan_deg,
                                  chief.arg_latitude_deg)

    def require_kvn_names(self) -> None:
        """Robot ids become OBJECT_NAME lines: a newline or '=' there would forge other lines."""
        for index, robot in enumerate(self.scenario.robots):
            if not _KVN_NAME.fullmatch(robot.id):
                raise ExportUnavailable(
                    f"robot id {robot.id[:64]!r} cannot be an OEM OBJECT_NAME: use printable ASCII without "
                    "leading or trailing spaces", field=f"{self.prefix}robots.{index}.id")


def plan_of_job(kind: str, request_json: str, result_json: str | None, label: str = "plan") -> Plan:
    """The plan of a finished job, from its stored request and result (JSON)."""
    if result_json is None:
        raise ExportUnavailable("the job has no result to export")
    if kind == "learn":
        request = LearnRequest.model_validate_json(request_json)
        learned = LearnResult.model_validate_json(result_json)
        if learned.trajectory is None or not learned.trajectory.robots:
            raise ExportUnavailable(f"the learn job ended {learned.status!r} without a learned trajectory to export")
        return _checked(Plan(request.all_demonstrations()[0].scenario, learned.trajectory, "scenario.", label))
    return _checked(Plan(Scenario.model_validate_json(request_json), SolveResult.model_validate_json(result_json), "", label))


def plan_from_files(request: dict, result: dict, label: str = "plan") -> Plan:
    """The plan of a result file and the scenario (or learn request) it was computed from: the CLI's export."""
    if "loss_history" in result:  # a LearnResult; a SolveResult has no such field
        learned = LearnResult.model_validate(result)
        if learned.trajectory is None or not learned.trajectory.robots:
            raise ExportUnavailable(f"the learn result ended {learned.status!r} without a learned trajectory to export")
        scenario = LearnRequest.model_validate(request).all_demonstrations()[0].scenario
        return _checked(Plan(scenario, learned.trajectory, "scenario.", label))
    return _checked(Plan(Scenario.model_validate(request), SolveResult.model_validate(result), "", label))


def _checked(plan: Plan) -> Plan:
    result = plan.result
    if not result.robots:
        raise ExportUnavailable(f"the result is {result.status!r} and holds no trajectory to export ({result.message[:200]})")
    ids = [robot.id for robot in result.robots]
    if ids != [robot.id for robot in plan.scenario.robots] or len(result.times_s) != plan.scenario.steps + 1:
        raise ExportUnavailable("the result does not belong to this scenario (other robots or another time grid)")
    return plan
