"""CCSDS OEM (502.0-B-3, KVN) of a plan: one message per object, written by the ``oem`` package.

An OEM holds the ephemeris of one object (the package's own reader refuses a second OBJECT_NAME), so a
plan is one message per robot; ``inertial`` adds one for the chief. The relative messages use the chief's
Hill frame, REF_FRAME = RIC with CENTER_NAME = the chief: a SANA local orbital frame whose use an ICD must
define, which docs/frames.md is and the header's COMMENT names. The package writes no COMMENT lines,
so they are inserted into its text where the standard allows them: after CCSDS_OEM_VERS (header), after
META_START (metadata) and before the first state (data, where the planned thrust goes).
"""

from __future__ import annotations

import tempfile
from datetime import UTC, datetime
from pathlib import Path

from oem import OrbitEphemerisMessage
from oem.components import EphemerisSegment, HeaderSection, MetaDataSection

from core.frames import StateRows, chief_states_km, eme2000_states_km, ric_states_km, spatial_rows
from service.exports.plan import Plan
from service.version import package_version

ORIGINATOR = "KEEPOUT"
ICD = "Keepout docs/frames.md"


def robot_oem(plan: Plan, robot_id: str, *, inertial: bool) -> str:
    """The OEM of one robot: RIC relative to the chief, or (inertial) EME2000 about the Earth."""
    index = plan.scenario.robot_index(robot_id)
    trajectory = plan.result.robots[index]
    if inertial:
        orbit = plan.chief_orbit("an inertial OEM")
        positions_km, velocities_km_s = eme2000_states_km(orbit, plan.times_s, trajectory.positions_m, trajectory.velocities_m_s)
        frame, center = "EME2000", "EARTH"
    else:
        positions_km, velocities_km_s = ric_states_km(trajectory.positions_m, trajectory.velocities_m_s)
        frame, center = "RIC", plan.chief_name
    text = _kvn(robot_id, center, frame, plan, positions_km, velocities_km_s)
    return _with_comments(text, _header_comments(plan, frame), _thrust_comments(plan, index))


def chief_oem(plan: Plan) -> str:
    """The chief's own EME2000 ephemeris: the circular orbit the RIC frame rides on."""
    orbit = plan.chief_orbit("an inertial OEM")
    positions_km, velocities_km_s = chief_states_km(orbit, plan.times_s)
    text = _kvn(plan.chief_name, "EARTH", "EME2000", plan, positions_km, velocities_km_s)
    comments = [f"Chief {plan.chief_name}: circular orbit, altitude {orbit.altitude_km:g} km, inclination "
                f"{orbit.inclination_deg:g} deg, RAAN {orbit.raan_deg:g} deg, argument of latitude "
                f"{orbit.arg_latitude_deg:g} deg at the first epoch; the origin of the plan's RIC frame ({ICD})"]
    return _with_comments(text, comments, [])


def _kvn(name: str, center: str, frame: str, plan: Plan, positions_km: StateRows, velocities_km_s: StateRows) -> str:
    stamps = plan.epoch_stamps("an OEM")
    try:
        metadata = MetaDataSection({
            "OBJECT_NAME": name, "OBJECT_ID": name, "CENTER_NAME": center, "REF_FRAME": frame, "TIME_SYSTEM": "UTC",
            "START_TIME": stamps[0], "STOP_TIME": stamps[-1],
        })
    except ValueError as error:  # the package checks START_TIME <= STOP_TIME with datetime, which has no second 60
        raise plan.inside_leap_second("an OEM", stamps[0], stamps[-1]) from error
    columns = (*zip(*positions_km, strict=True), *zip(*velocities_km_s, strict=True))
    segment = EphemerisSegment(metadata, ([_Epoch(stamp) for stamp in stamps], *columns))
    header = HeaderSection({"CCSDS_OEM_VERS": "2.0", "CREATION_DATE": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S"),
                            "ORIGINATOR": ORIGINATOR})
    message = OrbitEphemerisMessage(header, [segment])
    with tempfile.TemporaryDirectory(prefix="keepout-oem-") as folder:
        path = Path(folder) / "plan.oem"
        message.save_as(path, file_format="kvn")
        return path.read_text()


def _printable(text: str, limit: int = 80) -> str:
    """Free text for a COMMENT line: a newline in a scenario's name must not start a line of its own."""
    cleaned = "".join(character if " " <= character <= "~" else " " for character in text).strip()
    return cleaned if len(cleaned) <= limit else cleaned[: limit - 3] + "..."


class _Epoch(str):
    """An epoch already written as OEM wants it: the package formats each epoch by calling its strftime.

    A string keeps UTC's second 60 (23:59:60.5 inside a leap second), which datetime cannot hold.
    """

    def strftime(self, _format: str) -> str:
        return str(self)


def _header_comments(plan: Plan, frame: str) -> list[str]:
    scenario, result = plan.scenario, plan.result
    named = f" ({_printable(scenario.name)})" if scenario.name else ""
    lines = [f"Keepout {package_version()} plan {_printable(plan.label)}{named}: status {result.status}"]
    if frame == "RIC":
        lines.append(f"REF_FRAME RIC: the Hill frame of the chief {plan.chief_name} (x radial, y along-track, "
                     f"z cross-track; circular orbit at {scenario.orbit.altitude_km:g} km), defined in {ICD}")
    else:
        lines.append(f"EME2000 states: the chief's circular orbit plus the rotated RIC plan, as {ICD} states")
    lines.append("Units: km and km/s; epochs are epoch_utc plus the plan's elapsed seconds")
    if scenario.dims == 2:
        lines.append("Planar plan (dims=2): the RIC z and vz are zero")
    if result.status == "infeasible":
        worst = max((v.violation_m for v in result.violations), default=0.0)
        lines.append(f"Least-violating plan: {len(result.violations)} keep-out row(s) violated, worst by {worst:.3f} m")
    return lines


def _thrust_comments(plan: Plan, index: int) -> list[str]:
    thrust = spatial_rows(plan.result.robots[index].thrust_n)
    stamps = plan.epoch_stamps("an OEM")[: len(thrust)]
    lines = ["Planned thrust, N, RIC axes, held from each epoch to the next (zero-order hold): EPOCH FX FY FZ"]
    lines += [f"{stamp} {fx:.9e} {fy:.9e} {fz:.9e}" for stamp, (fx, fy, fz) in zip(stamps, thrust, strict=True)]
    return lines


def _with_comments(text: str, header: list[str], data: list[str]) -> str:
    lines = text.splitlines()
    out: list[str] = []
    for number, line in enumerate(lines):
        out.append(line)
        if number == 0:  # CCSDS_OEM_VERS
            out += [f"COMMENT {comment}" for comment in header]
        if line.strip() == "META_STOP":
            out.append("")
            out += [f"COMMENT {comment}" for comment in data]
    return "\n".join(out) + "\n"

