"""CZML (Cesium) of a plan, written by ``czml3``: the chief as a point and each robot with its path.

Positions are EME2000 in metres, given to Cesium as its ``INERTIAL`` frame (ICRF: the two differ by
under 0.1 arcsecond, well below what a viewer shows), sampled at the plan's epochs and interpolated
by Lagrange polynomials between them.
"""

from __future__ import annotations

from datetime import UTC, datetime

from czml3 import Document, Packet, Path, Point, Position
from czml3.properties import Clock, Color, Label
from czml3.types import IntervalValue, TimeInterval

from core.frames import StateRows, chief_states_km, eme2000_states_km
from service.exports.plan import Plan

_M_PER_KM = 1e3
# Lagrange degree between samples: cubic-or-better where the plan has the points for it.
_INTERPOLATION_DEGREE = 5
_ROBOT_COLOUR = Color(rgba=[0, 200, 255, 255])


def czml_document(plan: Plan) -> str:
    epochs = plan.epochs("CZML")
    orbit = plan.chief_orbit("CZML")
    times = plan.times_s
    try:
        start, stop = (epoch.to_datetime(timezone=UTC) for epoch in (epochs[0], epochs[-1]))
    except ValueError as error:  # czml3 dates are datetimes, which have no second 60
        raise plan.inside_leap_second("CZML", str(epochs[0].isot), str(epochs[-1].isot)) from error
    span = TimeInterval(start=start, end=stop)
    degree = min(_INTERPOLATION_DEGREE, len(times) - 1)
    document = Packet(id="document", name=plan.scenario.name or plan.label, version="1.0",
                      clock=IntervalValue(start=start, end=stop, value=Clock(currentTime=start, multiplier=10)))
    chief_km, _ = chief_states_km(orbit, times)
    packets = [document, Packet(
        id="chief", name=plan.chief_name, availability=span,
        position=_sampled(start, times, chief_km, degree),
        point=Point(pixelSize=8, color=Color(rgba=[255, 255, 255, 255])),
        label=Label(text=plan.chief_name, show=True))]
    for robot in plan.result.robots:
        positions_km, _ = eme2000_states_km(orbit, times, robot.positions_m, robot.velocities_m_s)
        packets.append(Packet(
            id=f"robot/{robot.id}", name=robot.id, availability=span,
            position=_sampled(start, times, positions_km, degree),
            point=Point(pixelSize=6, color=_ROBOT_COLOUR),
            path=Path(show=True, width=1, leadTime=0, trailTime=float(times[-1] - times[0]) + 1.0),
            label=Label(text=robot.id, show=True)))
    return Document(packets=packets).dumps()


def _sampled(start: datetime, times: list[float], positions_km: StateRows, degree: int) -> Position:
    # CZML's sampled cartesian: [t, x, y, z, t, x, y, z, ...], seconds after the epoch, metres.
    samples = [value for t, position in zip(times, positions_km, strict=True)
               for value in (t - times[0], *(_M_PER_KM * x for x in position))]
    # czml3 declares epoch and interpolation on a mixin that mypy's pydantic plugin does not see.
    return Position(epoch=start, referenceFrame="INERTIAL", interpolationAlgorithm="LAGRANGE",  # type: ignore[call-arg]
                    interpolationDegree=degree, cartesian=samples)
