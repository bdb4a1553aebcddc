"""The experiments' set-ups, built in code: the paper's scenario (Table I), the reference code's, and
observations of their equilibria. The experiments, the benchmarks and the tests all use these.
"""

from __future__ import annotations

import copy
import math

import numpy as np

PAPER_TRUTH = (0.015, 30.0)  # (omega rad/s, rho m) of Table I
PAPER_GUESS = (0.008, 10.0)  # the paper's initial guess


def paper_scenario() -> dict:
    """Table I (docs/model.md): two planar robots crossing, one couple (r1 ego, r2 obstacle), omega 0.015, rho 30."""
    robot = {"mass_kg": 100.0, "max_thrust_n": 1.0, "velocity_m_s": [0.0, 0.0], "control_weight": 1e-4}
    return {
        "name": "paper-2robot", "dims": 2, "orbit": {"altitude_km": 400.0}, "dt_s": 5.0, "steps": 44,
        "cost": {"goal_cost": "terminal", "goal_weight": 1.0},
        "robots": [
            {"id": "r1", **robot, "position_m": [0.0, 100.0], "goal_m": [0.0, -100.0]},
            {"id": "r2", **robot, "position_m": [-100.0, 0.0], "goal_m": [100.0, 0.0]},
        ],
        "hyperplanes": [{"ego": "r1", "obstacle": "r2", "rotation_rate_rad_s": PAPER_TRUTH[0], "koz_radius_m": PAPER_TRUTH[1]}],
    }


def reference_scenario(n_robots: int, *, rotation_rate: float = 0.015, koz_radius: float = 20.0) -> dict:
    """The reference code's set-up: robots on a half circle of radius 100 m, goals opposite, all pairs i<j."""
    robots = []
    for i in range(n_robots):
        c, s = math.cos(math.pi * i / n_robots), math.sin(math.pi * i / n_robots)
        robots.append({"id": f"r{i + 1}", "position_m": [-100 * c, -100 * s], "velocity_m_s": [0.0, 0.0], "goal_m": [100 * c, 100 * s]})
    planes = [
        {"ego": f"r{i + 1}", "obstacle": f"r{j + 1}", "rotation_rate_rad_s": rotation_rate, "koz_radius_m": koz_radius}
        for i in range(n_robots) for j in range(i + 1, n_robots)
    ]
    return {
        "name": f"reference-{n_robots}robot", "dims": 2, "dt_s": 10.0, "steps": 15,
        "cost": {"goal_cost": "running", "goal_weight": 10.0}, "robots": robots, "hyperplanes": planes,
    }


def observation_of(scenario: dict, *, noise_m: float = 0.0, seed: int = 0, velocities: bool = True,
                   missing_steps: tuple[int, ...] = ()) -> dict:
    """The equilibrium of ``scenario`` as an observation, with N(0, noise^2) on every state component
    (positions and velocities alike, as in the paper), optionally without velocities or with steps missing."""
    import core  # lazily: core imports nothing from here, but keeps this module importable on its own

    result = core.solve(scenario)
    assert result.status == "solved", result.message
    rng = np.random.default_rng(seed)
    robots = []
    for robot in result.robots:
        positions = np.array(robot.positions_m) + noise_m * rng.standard_normal(np.shape(robot.positions_m))
        speeds = np.array(robot.velocities_m_s) + noise_m * rng.standard_normal(np.shape(robot.velocities_m_s))
        rows = lambda values: [None if k in missing_steps else row for k, row in enumerate(values.tolist())]
        robots.append({"id": robot.id, "positions_m": rows(positions), "velocities_m_s": rows(speeds) if velocities else None})
    return {"times_s": result.times_s, "robots": robots}


def with_hyperplanes(scenario: dict, rotation_rate: float, koz_radius: float) -> dict:
    """A copy whose every couple has the given (omega, rho): e.g. the initial guess of a learn request."""
    result = copy.deepcopy(scenario)
    for plane in result["hyperplanes"]:
        plane["rotation_rate_rad_s"], plane["koz_radius_m"] = rotation_rate, koz_radius
    return result


def fleet_scenario(n_robots: int, setup: str) -> dict:
    """The reference layout (half circle, goals opposite, all pairs) with either set-up's values:
    'reference' as the reference code has it, 'paper' with Table I's (K 44, dt 5 s, terminal cost, rho 30 m)."""
    scenario = reference_scenario(n_robots)
    if setup == "paper":
        scenario.update(dt_s=5.0, steps=44, cost={"goal_cost": "terminal", "goal_weight": 1.0})
        scenario = with_hyperplanes(scenario, *PAPER_TRUTH)
    elif setup != "reference":
        raise ValueError(f"unknown set-up {setup!r}: expected 'paper' or 'reference'")
    scenario["name"] = f"{setup}-layout-{n_robots}robot"
    return scenario
