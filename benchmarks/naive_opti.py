"""The naive formulation: the game's joint QP written directly in CasADi Opti, solved by IPOPT defaults.

Written from docs/model.md without any of the fast path's choices (no goal shift, no stage ordering, no
parameter template, no PIQP), it serves as the independent second solver in the tests and as the
baseline in the benchmarks.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from core.model.dynamics import discrete_hcw, mean_motion_rad_s
from schemas import Scenario


def solve_with_opti(scenario: Scenario, *, ipopt_options: dict | None = None) -> tuple[float, np.ndarray, bool]:
    """Returns (objective, positions (N, K+1, dims), IPOPT success)."""
    opti = ca.Opti()
    d, steps, dt = scenario.dims, scenario.steps, scenario.dt_s
    n = mean_motion_rad_s(scenario.orbit.altitude_km)
    index = {r.id: i for i, r in enumerate(scenario.robots)}
    states, controls, objective = [], [], 0
    for robot in scenario.robots:
        a, b = discrete_hcw(n, dt, robot.mass_kg, d)
        x = opti.variable(2 * d, steps + 1)
        u = opti.variable(d, steps)
        opti.subject_to(x[:, 0] == np.array(robot.position_m + robot.velocity_m_s))
        for k in range(steps):
            opti.subject_to(x[:, k + 1] == a @ x[:, k] + b @ u[:, k])
        opti.subject_to(opti.bounded(-robot.max_thrust_n, ca.vec(u), robot.max_thrust_n))
        goal = np.array(robot.goal_m)
        w, xi = scenario.cost.goal_weight, robot.control_weight
        if scenario.cost.goal_cost == "terminal":
            objective += w * ca.sumsqr(x[:d, steps] - goal) + xi * ca.sumsqr(u)
        else:
            objective += (sum(w * ca.sumsqr(x[:d, k] - goal) for k in range(steps + 1)) + xi * ca.sumsqr(u)) / (steps + 1)
        states.append(x)
        controls.append(u)
    for plane in scenario.hyperplanes:
        i, j = index[plane.ego], index[plane.obstacle]
        start_i, start_j = scenario.robots[i].position_m, scenario.robots[j].position_m
        alpha = np.arctan2(start_i[1] - start_j[1], start_i[0] - start_j[0])
        for k in range(1, steps + 1):
            angle = alpha + plane.rotation_rate_rad_s * k * dt
            normal = np.array([np.cos(angle), np.sin(angle)])
            opti.subject_to(ca.dot(normal, states[i][:2, k] - states[j][:2, k]) >= plane.koz_radius_m)
    opti.minimize(objective)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", **(ipopt_options or {})})
    try:
        solution = opti.solve()
        success = True
    except RuntimeError:
        solution, success = opti.debug, False
    positions = np.stack([np.asarray(solution.value(x[:d, :])).reshape(d, steps + 1).T for x in states])
    return float(solution.value(objective)), positions, success
