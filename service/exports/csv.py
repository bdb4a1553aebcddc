"""CSV of a plan: one row per robot per step, in the Hill frame, SI units.

The thrust of row k is the force held over [t_k, t_k+1); the last row of each robot (k = K) has none,
so its fx_n, fy_n, fz_n are empty. epoch_utc is empty when the scenario has no epoch. Numbers are
written with Python's shortest round-trip repr, so reading them back gives the same floats.
"""

from __future__ import annotations

import csv
import io

from core.frames import spatial_rows
from service.exports.plan import Plan

COLUMNS = ("robot_id", "t_s", "epoch_utc", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "fx_n", "fy_n", "fz_n")


def csv_table(plan: Plan) -> str:
    times = plan.result.times_s
    if plan.scenario.epoch_utc is not None:
        stamps = [stamp + "Z" for stamp in plan.epoch_stamps("CSV")]
    else:
        stamps = [""] * len(times)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for robot in plan.result.robots:
        positions, velocities, thrust = (spatial_rows(rows) for rows in (robot.positions_m, robot.velocities_m_s, robot.thrust_n))
        for k, t_s in enumerate(times):
            force = [repr(float(value)) for value in thrust[k]] if k < len(thrust) else ["", "", ""]
            writer.writerow([robot.id, repr(float(t_s)), stamps[k], *(repr(float(v)) for v in positions[k]),
                             *(repr(float(v)) for v in velocities[k]), *force])
    return buffer.getvalue()
